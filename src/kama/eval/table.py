"""The paper's ablation table (method.md section 4) on synthetic test sets, with throughput.

For every test set (kama.eval.data) and noise level (kama.eval.noise; noise goes on both the 3D
and the 2D keypoints) each method in METHODS fits bodies to the (noisy) keypoints and is scored
against the ground truth:

    mpve      mean per-vertex error after root (pelvis, body joint 0) alignment, mm
    pa_mpjpe  similarity-Procrustes-aligned error over the 14 eval joints, mm
    mpjpe     root-aligned error over the 14 eval joints, mm (no rotation/scale alignment)
    reproj    2D error of the fitted kama26 keypoints against the *clean* projections, px
    per_keypoint  root-aligned error per kama26 keypoint, mm (mean over frames)

Throughput is bodies per second of the method's own work (articulation, plus the refinement
for refine rows, on the same batches of `batch_size` frames for every row), measured with
time.perf_counter in the same process; scoring and skinning for the metrics are not timed.
The rows sharing the articulation as their start reuse one articulation result, and its
measured time is added to their refinement time.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import pathlib
import time
import zlib
from dataclasses import dataclass, field

import torch

from kama.articulate import articulate
from kama.bodies import SkinnedBody, load_body
from kama.eval.data import TestSet, make_test_set
from kama.eval.metrics import mpjpe, mpve, pa_mpjpe, per_keypoint_error, reprojection_error
from kama.eval.noise import NOISE_LEVELS, apply_noise, project_points
from kama.eval.plots import save_plots
from kama.io import atomic_path
from kama.keypoints import EVAL14_INDICES, KAMA26_NAMES
from kama.refine import DEFAULT_SOLVER, default_weights, load_pose_prior, refine
from kama.runtime import machine_description

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Method:
    """One row of the table.

    key: short id; label: the row's text; paper: (MPVE, PA-MPJPE) mm of the paper's 3DPW row;
    twist: articulation variant ("hinge" = the default, "top-down", "local" or "keep" = no removal);
    torso: the articulation's torso mode (kama.articulate's `torso`; None: its default);
    refine: None (articulation only) or the refine() keyword arguments (losses, init, robust: the
        data terms are squares, the paper's, unless the row names a robust kernel).
    Every articulation estimates the shape from the keypoints (articulate(shape="estimate"), as
    kama fit does; BENCHMARKS.md "Shape estimation").
    """

    key: str
    label: str
    paper: tuple[float, float] | None
    twist: str = "hinge"
    refine: dict | None = None
    torso: str | None = None


FULL = ("2d", "3d", "pose", "shape")
METHODS: tuple[Method, ...] = (
    Method("art_keep", "articulation without twist removal", (124.8, 64.0), twist="keep"),
    Method("art_topdown", "articulation with twist removal (top-down)", (107.7, 54.5), twist="top-down"),
    Method("art_hinge", "articulation, twist removal + hinge twist (kama default)", None),
    Method("art_local", "articulation with twist removal (paper's literal local-frame order)", None, twist="local"),
    Method("art_bend", "articulation, hinge twist, torso 'bend' (no torso map)", None, torso="bend"),
    Method("art_rigid", "articulation, hinge twist, torso 'rigid' (even spine split, collars at rest)", None, torso="rigid"),
    Method("ref_2d", "refine: L2D only", (152.5, 87.8), refine={"losses": ("2d",), "init": "fit"}),
    Method("ref_2d3d", "refine: L2D + L3D", (115.8, 63.5), refine={"losses": ("2d", "3d"), "init": "fit"}),
    Method("ref_pose", "refine: + L_pose", (100.4, 53.0), refine={"losses": ("2d", "3d", "pose"), "init": "fit"}),
    Method("ref_full", "refine: + L_shape (full)", (97.0, 51.1), refine={"losses": FULL, "init": "fit"}),
    Method("ref_robust", "refine, full loss, robust (Geman-McClure) data terms", None,
           refine={"losses": FULL, "init": "fit", "robust": "gm"}),
    Method("ref_noinit", "refine without initialisation (full loss)", (106.6, 56.4), refine={"losses": FULL, "init": "none"}),
    Method("ref_twostarts", "refine from the articulation and from the prior's mean (lower objective per frame)",
           None, refine={"losses": FULL, "init": "fit+mean"}),
    Method("smplify3d", "SMPLify3D (mean-pose init, full loss)", (100.7, 55.8), refine={"losses": FULL, "init": "mean"}),
    Method("smplify2d", "SMPLify2D (mean-pose init, no L3D)", (115.0, 69.3), refine={"losses": ("2d", "pose", "shape"), "init": "mean"}),
)
METHOD_KEYS = tuple(m.key for m in METHODS)
# the paper's rows from ground-truth 3D keypoints (MPVE, PA-MPJPE mm)
PAPER_GT = {"art_topdown": (47.4, 18.0), "ref_full": (44.1, 17.0)}
METRICS = ("mpve", "pa_mpjpe", "mpjpe", "reproj")


def get_methods(keys=None) -> list[Method]:
    """METHODS, or those named in `keys` (in table order)."""
    if keys is None:
        return list(METHODS)
    keys = list(keys)
    unknown = [k for k in keys if k not in METHOD_KEYS]
    if unknown:
        raise KeyError(f"unknown method(s) {unknown}; available: {', '.join(METHOD_KEYS)}")
    return [m for m in METHODS if m.key in keys]


@dataclass
class NoisyInput:
    """Keypoints fed to the methods: (B, 26, 3) m, (B, 26, 2) px, confidence (B, 26)."""

    level: str
    keypoints3d: torch.Tensor
    keypoints2d: torch.Tensor
    confidence: torch.Tensor


def noisy_input(ts: TestSet, level: str, seed: int = 0) -> NoisyInput:
    """The test set's keypoints through noise `level`, deterministic in (set, level, seed)."""
    if level not in NOISE_LEVELS:
        raise KeyError(f"unknown noise level {level!r}; available: {', '.join(NOISE_LEVELS)}")
    g = torch.Generator().manual_seed(zlib.crc32(f"{ts.name}:{ts.seed}:{level}:{seed}".encode()))
    x3, x2, c = apply_noise(
        ts.keypoints3d, ts.keypoints2d, intrinsics=ts.cameras, level=level, generator=g,
        root_rotation=ts.root_rotation,
    )
    return NoisyInput(level, x3, x2, c)


def score(body: SkinnedBody, pose, shape, scale, translation, ts: TestSet, chunk_size: int = 64) -> dict:
    """Per-frame metrics of fitted bodies against a test set's ground truth.

    Args:
        pose (B, J, 3), shape (B, S), scale (B,), translation (B, 3): the fitted parameters.
    Returns:
        dict of (B,) tensors "mpve", "pa_mpjpe", "mpjpe" (mm), "reproj" (px) and "per_keypoint"
        (B, 26) root-aligned mm.
    """
    parts: dict[str, list] = {k: [] for k in (*METRICS, "per_keypoint")}
    ev = list(EVAL14_INDICES)
    with torch.no_grad():
        for start in range(0, pose.shape[0], chunk_size):
            sl = slice(start, start + chunk_size)
            out = body(pose=pose[sl], shape=shape[sl], scale=scale[sl], translation=translation[sl],
                       vertices=True, keypoint_set="kama26")
            v = out.vertices.to(torch.float64)
            root = out.joints[:, 0].to(torch.float64)
            kp = out.keypoints.to(torch.float64)
            gv = ts.vertices[sl].to(torch.float64)
            groot = ts.root[sl].to(torch.float64)
            gkp = ts.keypoints3d[sl].to(torch.float64)
            parts["mpve"].append(mpve(v, gv, root, groot))
            parts["pa_mpjpe"].append(pa_mpjpe(kp[:, ev], gkp[:, ev]))
            rel, grel = kp - root[:, None], gkp - groot[:, None]
            parts["mpjpe"].append(mpjpe(rel[:, ev], grel[:, ev]))
            parts["per_keypoint"].append(per_keypoint_error(rel, grel))
            cam = ts.camera[sl].to(torch.float64)
            K = torch.zeros(cam.shape[0], 3, 3, dtype=torch.float64)
            K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = cam[:, 0], cam[:, 1], cam[:, 2], cam[:, 3], 1.0
            parts["reproj"].append(reprojection_error(project_points(kp, K), ts.keypoints2d[sl].to(torch.float64)))
    return {k: torch.cat(v) for k, v in parts.items()}


def _summarise(per_frame: dict) -> dict:
    res = {}
    for k in METRICS:
        x = per_frame[k]
        x = x[torch.isfinite(x)]
        res[k] = float(x.mean()) if x.numel() else math.nan
        res[k + "_median"] = float(x.median()) if x.numel() else math.nan
    res["per_keypoint"] = [float(v) for v in per_frame["per_keypoint"].mean(0)]
    return res


def _input_summary(ts: TestSet, inp: NoisyInput) -> dict:
    """How far the noisy input itself is from the truth (no MPVE: it has no mesh)."""
    ev = list(EVAL14_INDICES)
    x = inp.keypoints3d.to(torch.float64)
    g = ts.keypoints3d.to(torch.float64)
    ok = inp.confidence[:, ev].gt(0).all(1)  # PA needs all 14; frames with a drop-out are skipped
    pa = pa_mpjpe(x[ok][:, ev], g[ok][:, ev]) if ok.any() else torch.full((1,), math.nan)
    conf = inp.confidence.to(torch.float64)
    err3 = per_keypoint_error(x, g)
    err2 = reprojection_error(inp.keypoints2d.to(torch.float64), ts.keypoints2d.to(torch.float64), conf.gt(0).to(torch.float64))
    return {
        "pa_mpjpe": float(pa.mean()),
        "abs_error_3d": float(err3[conf > 0].mean()),
        "reproj": float(err2[torch.isfinite(err2)].mean()),
    }


def run_methods(
    body: SkinnedBody,
    ts: TestSet,
    inp: NoisyInput,
    methods: list[Method],
    iterations: int | None,
    batch_size: int,
    pose_prior=None,
    weights=None,
    solver: str = DEFAULT_SOLVER,
) -> dict[str, dict]:
    """Fit every method to one noisy input and score it (every refine row with `solver`).

    Returns:
        {method key: summary dict (metrics, "seconds", "bodies_per_s", "frames")}.
    """
    B = len(ts)
    results: dict[str, dict] = {}
    params: dict[str, list] = {m.key: [] for m in methods}
    seconds: dict[str, float] = {m.key: 0.0 for m in methods}
    iters: dict[str, list] = {m.key: [] for m in methods}
    cam = ts.camera
    for start in range(0, B, batch_size):
        sl = slice(start, start + batch_size)
        x3, x2, c = inp.keypoints3d[sl], inp.keypoints2d[sl], inp.confidence[sl]
        arts: dict[tuple, tuple] = {}  # (twist mode, torso) -> (fit, seconds)

        def art(mode, torso):
            if (mode, torso) not in arts:
                t0 = time.perf_counter()
                fit = articulate(x3, c, body=body, remove_twist=mode != "keep",
                                 twist="top-down" if mode == "keep" else mode, shape="estimate",
                                 **({} if torso is None else {"torso": torso}))
                arts[(mode, torso)] = (fit, time.perf_counter() - t0)
            return arts[(mode, torso)]

        for m in methods:
            if m.refine is None:
                fit, dt = art(m.twist, m.torso)
            else:
                init = m.refine["init"]
                base, dt = art(m.twist, m.torso) if init.startswith("fit") else (None, 0.0)
                t0 = time.perf_counter()
                fit = refine(base, x3, c, keypoints2d=x2, camera=cam[sl], iterations=iterations,
                             body=body, losses=m.refine["losses"], init=init, pose_prior=pose_prior,
                             weights=weights, solver=solver, robust=m.refine.get("robust", False))
                dt += time.perf_counter() - t0
                if "iterations" in fit.extras:
                    iters[m.key].append(fit.extras["iterations"])
            seconds[m.key] += dt
            params[m.key].append((fit.pose, fit.shape, fit.scale, fit.translation))
    for m in methods:
        pose, shape, scale, trans = (torch.cat(t) for t in zip(*params[m.key]))
        res = _summarise(score(body, pose, shape, scale, trans, ts))
        res["seconds"] = seconds[m.key]
        res["bodies_per_s"] = B / seconds[m.key] if seconds[m.key] > 0 else math.inf
        res["frames"] = B
        if iters[m.key]:  # LM: iterations each frame used before it converged (or hit the cap)
            it = torch.cat(iters[m.key]).double()
            res["iterations_mean"], res["iterations_max"] = float(it.mean()), float(it.max())
        results[m.key] = res
    return results


def _warm_up(body: SkinnedBody, pose_prior, solver: str = DEFAULT_SOLVER) -> None:
    """One tiny call of each code path so that one-off setup (plans, caches) is not timed."""
    ts = make_test_set("random", 2, seed=12345, body=body)
    for mode in ("keep", "top-down", "local"):
        fit = articulate(ts.keypoints3d, body=body, remove_twist=mode != "keep", twist="top-down" if mode == "keep" else mode)
    refine(fit, ts.keypoints3d, keypoints2d=ts.keypoints2d, camera=ts.camera, iterations=2, body=body,
           pose_prior=pose_prior, solver=solver)


@dataclass
class EvalConfig:
    """What `run_table` runs. sets: test set names; noise: levels (gt is always first)."""

    sets: tuple[str, ...] = ("random",)
    noise: tuple[str, ...] = ("low", "medium", "high")
    size: int = 200
    seed: int = 0
    iterations: int | None = None  # None: the solver's default
    batch_size: int | None = None
    methods: tuple[str, ...] | None = None
    solver: str = DEFAULT_SOLVER
    extra: dict = field(default_factory=dict)

    def levels(self) -> list[str]:
        return ["gt"] + [n for n in self.noise if n != "gt"]


def run_table(config: EvalConfig, body: SkinnedBody | str | None = None, pose_prior="shipped", weights=None) -> dict:
    """Run the whole table.

    Args:
        config: EvalConfig.
        body: the body (default anny).
        pose_prior: "shipped" (the body's shipped GMM prior if any), None (joint limits only),
            a path, or a GMMPosePrior.
        weights: RefineWeights for every refine row (None: refine's defaults).
    Returns:
        JSON-ready dict: {"config", "prior", "machine", "methods", "results": [{set, noise,
        method, metrics...}], "inputs": [{set, noise, ...}]}.
    """
    body = load_body() if body is None else load_body(body) if isinstance(body, str) else body
    methods = get_methods(config.methods)
    for lvl in config.levels():
        if lvl not in NOISE_LEVELS:
            raise KeyError(f"unknown noise level {lvl!r}; available: {', '.join(NOISE_LEVELS)}")
    if config.iterations is not None and config.iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {config.iterations}")
    batch = config.batch_size or config.size
    if batch < 1:
        raise ValueError(f"batch size must be >= 1, got {batch}")
    prior_name = "none (joint-limit penalty only)"
    if pose_prior == "shipped":
        prior = load_pose_prior(body)
        if prior is not None:
            prior_name = f"shipped: {pathlib.Path(body.parts.pose_prior).name}"
    elif pose_prior is None:
        prior = False  # refine's switch for the joint-limit penalty alone
    elif isinstance(pose_prior, str):
        prior = load_pose_prior(body, pose_prior)
        prior_name = pose_prior
    else:
        prior = pose_prior
        prior_name = "given"
    if prior is None:
        prior = False  # refine's switch for the joint-limit penalty alone
    if prior is False and any(m.refine and m.refine["init"] == "mean" for m in methods):
        log.warning("no pose prior: the SMPLify rows start from the zero pose (same start as 'without initialisation')")

    t_start = time.perf_counter()
    _warm_up(body, prior, config.solver)
    results, inputs = [], []
    for set_name in config.sets:
        ts = make_test_set(set_name, config.size, seed=config.seed, body=body)
        for level in config.levels():
            inp = noisy_input(ts, level, config.seed)
            inputs.append({"set": set_name, "noise": level, **_input_summary(ts, inp)})
            log.info("eval: %s / %s: %d frames, %d methods", set_name, level, len(ts), len(methods))
            rows = run_methods(body, ts, inp, methods, config.iterations, batch, prior, weights, config.solver)
            for m in methods:
                results.append({"set": set_name, "noise": level, "method": m.key, **rows[m.key]})
    return {
        "config": {
            "sets": list(config.sets), "noise": config.levels(), "size": config.size, "seed": config.seed,
            "iterations": config.iterations, "solver": config.solver, "batch_size": batch, "body": body.name,
            "torch_threads": torch.get_num_threads(), **config.extra,
            "refine_weights": dataclasses.asdict(weights or default_weights(config.solver)),
        },
        "prior": prior_name,
        "machine": machine_description(),
        "wall_seconds": time.perf_counter() - t_start,
        "methods": [{"key": m.key, "label": m.label, "paper": m.paper, "paper_gt": PAPER_GT.get(m.key)} for m in methods],
        "keypoints": list(KAMA26_NAMES),
        "results": results,
        "inputs": inputs,
    }


def _fmt(x: float, digits: int = 1) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}"


def _speed(x: float) -> str:
    if not math.isfinite(x):
        return "-"
    return f"{x:,.0f}" if x >= 100 else f"{x:.1f}"


def to_markdown(res: dict) -> str:
    """The results as markdown: per test set a summary (MPVE / PA-MPJPE per noise level, the
    paper's 3DPW figures, throughput), then the full metrics per noise level."""
    cfg = res["config"]
    methods = res["methods"]
    by = {(r["set"], r["noise"], r["method"]): r for r in res["results"]}
    inp = {(r["set"], r["noise"]): r for r in res["inputs"]}
    lines = [
        f"Body {cfg['body']}, {cfg['size']} frames per set, seed {cfg['seed']}, solver {cfg.get('solver', 'adam')}, "
        f"{cfg['iterations'] if cfg['iterations'] is not None else 'default'} refinement iterations (LM: at most, joint stage), batch {cfg['batch_size']} frames for every row, pose prior: {res['prior']}. "
        f"Throughput on {res['machine']}.",
        "",
    ]
    for s in cfg["sets"]:
        levels = cfg["noise"]
        lines.append(f"**Test set `{s}`**: MPVE / PA-MPJPE (mm) per noise level; paper: 3DPW (and ground-truth keypoints)")
        lines.append("")
        head = "| method | " + " | ".join(levels) + " | paper 3DPW | paper gt kp | bodies/s (gt) |"
        lines.append(head)
        lines.append("|" + "---|" * (len(levels) + 4))
        for m in methods:
            cells = []
            for lvl in levels:
                r = by.get((s, lvl, m["key"]))
                cells.append("-" if r is None else f"{_fmt(r['mpve'])} / {_fmt(r['pa_mpjpe'])}")
            paper = "-" if m["paper"] is None else f"{m['paper'][0]} / {m['paper'][1]}"
            pgt = "-" if m["paper_gt"] is None else f"{m['paper_gt'][0]} / {m['paper_gt'][1]}"
            r = by.get((s, "gt", m["key"]))
            lines.append(f"| {m['label']} | " + " | ".join(cells) + f" | {paper} | {pgt} | {_speed(r['bodies_per_s']) if r else '-'} |")
        cells = [("-" if (s, lvl) not in inp else f"- / {_fmt(inp[(s, lvl)]['pa_mpjpe'])}") for lvl in levels]
        lines.append("| (the noisy input keypoints themselves) | " + " | ".join(cells) + " | - | - | - |")
        lines.append("")
        for lvl in levels:
            i = inp.get((s, lvl))
            note = "" if i is None else (
                f" (input: {_fmt(i['abs_error_3d'])} mm mean 3D error per keypoint, {_fmt(i['reproj'])} px 2D)"
            )
            lines.append(f"`{s}`, noise `{lvl}`{note}:")
            lines.append("")
            lines.append("| method | MPVE mm | PA-MPJPE mm | MPJPE mm | 2D px | bodies/s | LM iterations (mean / max) |")
            lines.append("|---|---|---|---|---|---|---|")
            for m in methods:
                r = by.get((s, lvl, m["key"]))
                if r is None:
                    continue
                its = f"{r['iterations_mean']:.1f} / {r['iterations_max']:.0f}" if "iterations_mean" in r else "-"
                lines.append(
                    f"| {m['label']} | {_fmt(r['mpve'])} | {_fmt(r['pa_mpjpe'])} | {_fmt(r['mpjpe'])} | "
                    f"{_fmt(r['reproj'])} | {_speed(r['bodies_per_s'])} | {its} |"
                )
            lines.append("")
    return "\n".join(lines)


def save(res: dict, out_dir, plots: bool = True) -> dict[str, str]:
    """Write results.json, table.md and (with plots) the PNGs into out_dir; returns the paths."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    with atomic_path(out / "results.json") as p:
        pathlib.Path(p).write_text(json.dumps(res, indent=1, allow_nan=True))
    paths["json"] = str(out / "results.json")
    with atomic_path(out / "table.md") as p:
        pathlib.Path(p).write_text(to_markdown(res) + "\n")
    paths["markdown"] = str(out / "table.md")
    if plots:

        paths.update(save_plots(res, out))
    return paths


__all__ = [
    "EvalConfig",
    "FULL",
    "METHODS",
    "METHOD_KEYS",
    "METRICS",
    "Method",
    "NoisyInput",
    "PAPER_GT",
    "get_methods",
    "noisy_input",
    "run_methods",
    "run_table",
    "save",
    "score",
    "to_markdown",
]
