"""Single-view fits of real photos against a 4-view triangulation (Pose2Sim's Demo_Batch, Trial_2).

Every frame of every calibrated camera is fitted alone, as `kama image` fits a photo: BlazePose
(single-image mode), the keypoints placed in the camera with the calibration's true focal
length (kama.image_pipeline.place_keypoints), the keypoints not seen given confidence 0
(unseen_keypoints), the articulation and the refinement (kama.image_pipeline's photo path,
batched over the frames of one camera). The reference is the triangulated kama26 keypoints of
a `kama multiview` run on the same frames (triangulation.npz), mapped into that camera.

Frames are undistorted with the calibrated lens model first (so the pinhole camera of the fit
is exact), and BlazePose runs on a crop around where the triangulation puts the person (the
room holds several people; the crop's offset is added back, so the fit is in the full frame's
camera). A view-frame whose detection is still someone else (its keypoints a median more than
max(30 px, 15 % of the person's height) from the triangulation's projection) is left out.

Compared, on the keypoints the triangulation has (mm, camera frame, x right, y down, z forward):
- PA-MPJPE (similarity Procrustes onto the reference),
- root-relative MPJPE (both translated to their mid-hip),
- root depth error |z_root - z_root_ref| and relative depth error mean_k |dz_k - dz_k_ref|,
  dz_k = z_k - z_root (the depth ordering the lifter decides),
- reprojection px (mean over the keypoints with confidence >= 0.5, against the detection),
for (a) BlazePose's lifted keypoints as placed (place_keypoints; "_turned": turned onto the ray
through the person, the default), (b) the articulation, (c) the refinement as the photo path ran
it before it had its own weights and the turn (LM's defaults), (d) the photo path's defaults
(kama.image_pipeline.PHOTO_WEIGHTS and the turn), and any --try variants of (d). The same rows
against the 4-view fit's keypoints (params.npz: the body fitted to the triangulation), whose
keypoint definitions are the body's, like the single-view fits', where the triangulation's are
BlazePose's (a body fitted to the triangulated points themselves is 27 mm PA-MPJPE from them).

    python -m kama.cli multiview --calib Demo_Batch/calibration/Calib.qca.txt Demo_Batch/Trial_2/videos \\
        -o out/mv --every 2 --no-overlays
    python benchmarks/bench_single_view.py --multiview out/mv --data Demo_Batch/Trial_2/videos \\
        --calib Demo_Batch/calibration/Calib.qca.txt --cache out/sv_detections.npz

The detections are cached (--cache): the fits can be re-run with other weights in seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import numpy as np
import torch

from kama.camera import Intrinsics
from kama.detect import detect
from kama.image_pipeline import PHOTO_WEIGHTS, place_keypoints, unseen_keypoints
from kama.image_pipeline import _fit_body
from kama.io.params import load_params
from kama.keypoints import get_keypoint_set
from kama.multiview.calibration import read_calibration
from kama.multiview.pipeline import find_videos, match_views
from kama.refine import default_weights
from kama.video import read_frames

NAMES = get_keypoint_set("kama26").names
ROOT = NAMES.index("mid_hip")


def _box(uv: np.ndarray, width: int, height: int, margin: float = 0.35):
    (x0, y0), (x1, y1) = uv.min(0), uv.max(0)
    w, h = x1 - x0, y1 - y0
    size = max(w, h, 32.0)
    w, h = max(w, size / 2) * (1 + 2 * margin), max(h, size / 2) * (1 + 2 * margin)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return (int(max(0, cx - w / 2)), int(max(0, cy - h / 2)), int(min(width, cx + w / 2)), int(min(height, cy + h / 2)))


def detect_all(mv: pathlib.Path, videos, calib) -> dict:
    """BlazePose on every view-frame of the triangulation, undistorted, on a crop around the
    triangulated person. Returns arrays (V, F, ...) with NaN where nothing was found."""
    import cv2

    tri = np.load(mv / "triangulation.npz")
    X, frames, names = tri["points"], tri["frame_indices"], [str(n) for n in tri["camera_names"]]
    cams = read_calibration(calib)
    cams = [next(c for c in cams if c.name == n) for n in names]
    paths = match_views(find_videos([str(videos)]), cams)
    V, F = len(cams), len(frames)
    out = {k: np.full((V, F) + s, np.nan) for k, s in
           (("l3", (33, 3)), ("l2", (33, 2)), ("vis", (33,)), ("box", (4,)))}
    out["K"] = np.stack([c.K for c in cams])
    out["size"] = np.array([c.size for c in cams])
    want = {int(i): k for k, i in enumerate(frames)}
    t0 = time.perf_counter()
    for v, (cam, path) in enumerate(zip(cams, paths)):
        W, H = cam.size
        for i, rgb in read_frames(path, 0, int(frames.max()) + 1, 1):
            k = want.get(i)
            if k is None:
                continue
            ok = np.isfinite(X[k]).all(-1)
            if ok.sum() < 6:
                continue
            und = cv2.undistort(rgb, cam.K, cam.dist)
            uv = cam.project(X[k][ok], distort=False)
            x0, y0, x1, y1 = _box(uv, und.shape[1], und.shape[0])
            det = detect(np.ascontiguousarray(und[y0:y1, x0:x1]), segmentation=False)
            if det is None:
                continue
            out["l3"][v, k] = det.landmarks3d
            out["l2"][v, k] = np.asarray(det.landmarks2d, dtype=np.float64) + [x0, y0]
            out["vis"][v, k] = det.visibility
            out["box"][v, k] = (x0, y0, x1, y1)
        print(f"detected {cam.name}: {np.isfinite(out['vis'][v, :, 0]).sum()} of {F} frames "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    out["R"] = np.stack([c.R for c in cams])
    out["t"] = np.stack([c.t for c in cams])
    out["reference"] = X
    out["frames"] = frames
    out["cameras"] = np.array(names)
    return out


def _procrustes(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """p (n, 3) similarity-aligned onto q (n, 3)."""
    mp, mq = p.mean(0), q.mean(0)
    a, b = p - mp, q - mq
    U, S, Vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, 1.0, d])
    R = U @ D @ Vt
    s = (S * np.diag(D)).sum() / (a * a).sum()
    return s * a @ R + mq


def metrics(pred: np.ndarray, ref: np.ndarray) -> dict:
    """pred, ref (N, 26, 3) camera-frame metres -> means over the view-frames, mm."""
    out = {"pa_mpjpe": [], "mpjpe_rr": [], "root_depth": [], "rel_depth": []}
    for p, q in zip(pred, ref):
        ok = np.isfinite(q).all(-1) & np.isfinite(p).all(-1)
        if ok.sum() < 6 or not ok[ROOT]:
            continue
        out["pa_mpjpe"].append(np.linalg.norm(_procrustes(p[ok], q[ok]) - q[ok], axis=-1).mean())
        pr, qr = p - p[ROOT], q - q[ROOT]
        out["mpjpe_rr"].append(np.linalg.norm(pr[ok] - qr[ok], axis=-1).mean())
        out["root_depth"].append(abs(p[ROOT, 2] - q[ROOT, 2]))
        out["rel_depth"].append(np.abs(pr[ok, 2] - qr[ok, 2]).mean())
    res = {k: 1000 * float(np.mean(v)) for k, v in out.items()}
    res["n"] = len(out["pa_mpjpe"])
    return res


def _reprojection(pred: np.ndarray, p2: np.ndarray, conf: np.ndarray, K: np.ndarray) -> float:
    z = pred[..., 2:3]
    uv = pred[..., :2] / z * K[[0, 1], [0, 1]] + K[:2, 2]
    ok = conf >= 0.5
    return float(np.linalg.norm(uv - p2, axis=-1)[ok].mean())


def parse_weights(text: str) -> tuple[str, dict]:
    """'w2d=4,ray=0.1' -> (label, RefineWeights field overrides)."""
    fields = {}
    for part in text.split(","):
        k, v = part.split("=")
        fields[k.strip()] = float(v)
    return text, fields


def multiview_fit_keypoints(mv: pathlib.Path, frames: np.ndarray) -> np.ndarray | None:
    """(F, 26, 3) world metres: the keypoints of the 4-view fit (params.npz, the body fitted to
    the triangulation over the clip), on `frames`; None without a params.npz. The same body and
    keypoint definitions as a single-view fit, where the triangulation has BlazePose's."""
    path = mv / "params.npz"
    if not path.is_file():
        return None
    d = load_params(path)
    ff = d["meta"]["fit_frame"]
    R, centre = np.asarray(ff["R_fit"]), np.asarray(ff["centre"])
    ids = list(np.asarray(d["frame_ids"]))
    x = np.asarray(d["keypoints"], dtype=np.float64)[[ids.index(int(i)) for i in frames]]
    return x @ R + centre  # X = R^T x + centre


def run(cache: dict, variants: dict, body: str = "anny", views=None, reference=None) -> dict:
    """Fit every view-frame with every variant {label: (turn, weights)} (turn: place_keypoints'
    turn onto the ray; weights: RefineWeights, None for the photo path's PHOTO_WEIGHTS);
    returns {label: metrics} against the triangulation (or `reference`, (F, 26, 3) world
    metres, when given), with rows "a_lifted[_turned]" and "b_articulation[_turned]" too."""
    V, F = cache["vis"].shape[:2]
    ref_world = cache["reference"] if reference is None else reference
    turns = sorted({turn for turn, _ in variants.values()})
    tag = {False: "", True: "_turned"}
    rows = [f"{x}{tag[t]}" for x in ("a_lifted", "b_articulation") for t in turns]
    preds: dict = {k: [] for k in (*rows, *variants)}
    p2s: dict = {k: [] for k in preds}
    refs, confs, Ks, skipped = [], [], [], 0
    t_fit = {k: 0.0 for k in variants}
    for v in range(V) if views is None else views:
        K = cache["K"][v]
        W, H = (int(x) for x in cache["size"][v])
        intr = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), W, H)
        ref_cam = ref_world @ cache["R"][v].T + cache["t"][v]
        inputs: dict = {t: ([], [], []) for t in turns}
        idx = []
        for k in range(F):
            if not np.isfinite(cache["vis"][v, k]).all():
                continue
            placed = {}
            for t in turns:
                p3, p2, conf, _ = place_keypoints(cache["l3"][v, k], cache["l2"][v, k], cache["vis"][v, k], intr, turn=t)
                conf = conf.copy()
                for j in unseen_keypoints(p2, conf, W, H):
                    conf[j] = 0.0
                placed[t] = (p3, p2, conf)
            # the same person as the triangulation? (the crop may still hold someone else)
            _, p2, conf = placed[turns[0]]
            q = ref_cam[k]
            have = np.isfinite(q).all(-1) & (conf >= 0.5)
            if have.sum() < 3:
                skipped += 1
                continue
            uvq = q[have, :2] / q[have, 2:3] * K[[0, 1], [0, 1]] + K[:2, 2]
            err = np.median(np.linalg.norm(uvq - p2[have], axis=-1))
            if err > max(30.0, 0.15 * np.ptp(p2[have, 1])):
                skipped += 1
                continue
            for t in turns:
                for a, x in zip(inputs[t], placed[t]):
                    a.append(x)
            idx.append(k)
        if not idx:
            continue
        inputs = {t: tuple(np.stack(a) for a in x) for t, x in inputs.items()}
        refs.append(ref_cam[idx])
        confs.append(inputs[turns[0]][2])
        Ks.append(np.repeat(K[None], len(idx), 0))
        articulated = {}
        for label, (t, weights) in variants.items():
            P3, P2, C = inputs[t]
            t0 = time.perf_counter()
            art, final = _fit_body(body, None, "cpu", P3, P2, C, intr, True, None, {}, weights=weights)
            t_fit[label] += time.perf_counter() - t0
            articulated.setdefault(t, art.keypoints.detach().double().numpy())
            preds[label].append(final.keypoints.detach().double().numpy())
            p2s[label].append(P2)
        for t in turns:
            preds[f"a_lifted{tag[t]}"].append(inputs[t][0])
            preds[f"b_articulation{tag[t]}"].append(articulated[t])
            p2s[f"a_lifted{tag[t]}"].append(inputs[t][1])
            p2s[f"b_articulation{tag[t]}"].append(inputs[t][1])
    ref, conf, Ks = np.concatenate(refs), np.concatenate(confs), np.concatenate(Ks)
    table: dict = {}
    for label, ps in preds.items():
        pred, p2 = np.concatenate(ps), np.concatenate(p2s[label])
        m = metrics(pred, ref)
        m["reprojection_px"] = float(np.mean([_reprojection(pred[i], p2[i], conf[i], Ks[i]) for i in range(len(pred))]))
        if label in t_fit:
            m["fit_s"] = t_fit[label]
        table[label] = m
    table["_skipped_view_frames"] = skipped
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--multiview", required=True, help="a `kama multiview` output folder (triangulation.npz)")
    ap.add_argument("--data", help="the videos (folder), for the detections")
    ap.add_argument("--calib", help="the calibration file")
    ap.add_argument("--cache", help="detections .npz: read when present, else written")
    ap.add_argument("--try", dest="tries", action="append", default=[],
                    help="a variant of the photo path's weights, e.g. 'w2d=4,ray=0.05' (RefineWeights fields; "
                         "turn=0: without the turn onto the ray)")
    ap.add_argument("--views", type=int, nargs="*", default=None, help="camera indices (default all)")
    ap.add_argument("--json", help="write the table here")
    args = ap.parse_args()
    mv = pathlib.Path(args.multiview)
    if args.cache and pathlib.Path(args.cache).is_file():
        cache = dict(np.load(args.cache))
    else:
        if not (args.data and args.calib):
            raise SystemExit("need --data and --calib to detect (or an existing --cache)")
        cache = detect_all(mv, args.data, args.calib)
        if args.cache:
            np.savez(args.cache, **cache)
    # (c): what the photo path did before it had its own weights and the turn; (d): its defaults
    variants = {"c_refined_before": (False, default_weights("lm")), "d_photo_defaults": (True, None)}
    for text in args.tries:
        label, fields = parse_weights(text)
        turn = bool(fields.pop("turn", 1.0))
        variants[label] = (turn, dataclasses.replace(PHOTO_WEIGHTS.get("lm", default_weights("lm")), **fields))
    torch.set_num_threads(1)
    tables = {"triangulation": run(cache, variants, views=args.views)}
    fitted = multiview_fit_keypoints(mv, cache["frames"])
    if fitted is not None:
        tables["4-view fit"] = run(cache, variants, views=args.views, reference=fitted)
    for ref, table in tables.items():
        print(f"against the {ref}:")
        print(f"{'variant':28s} {'PA-MPJPE':>9s} {'MPJPE-rr':>9s} {'root dz':>8s} {'rel dz':>7s} {'reproj px':>9s} {'n':>4s}")
        for label, m in table.items():
            if label.startswith("_"):
                continue
            print(f"{label:28s} {m['pa_mpjpe']:9.1f} {m['mpjpe_rr']:9.1f} {m['root_depth']:8.1f} {m['rel_depth']:7.1f} "
                  f"{m['reprojection_px']:9.1f} {m['n']:4d}")
        print(f"view-frames left out (someone else / too few keypoints): {table['_skipped_view_frames']}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(tables, indent=1))


if __name__ == "__main__":
    main()
