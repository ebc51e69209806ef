"""`kama batch INPUTS -o OUT_DIR`: `kama fit`, `kama image` or `kama video` over many inputs, resumable.

Every item runs through the single-input command's own `run` (kama.commands.fit, .image, .video) into
OUT_DIR/<item>/, so an item's folder holds exactly what that command writes, staged the same
way. OUT_DIR/manifest.jsonl gets one line per finished item (kama.batch); a second run skips the
items already done and retries the failed ones with --retry-failed. --options gives every item's
command its options (`kama batch clips/ -o out --options '--no-refine --meshes none'`); a CSV
manifest's columns after `path` are per-item options (`path,focal`).

Keypoint files of few frames (up to 64, same keypoint set, camera and options) are fitted
together: one articulation and refinement over their stacked frames, whose slices `kama fit`
then writes per file as usual. The refinement's loss is a sum over frames, so each frame's
result is its own; the figures agree with a file's own `kama fit` to float rounding
(BENCHMARKS.md, "Batches"). --no-group runs every file on its own.

Exit codes: 0 every item ok (this run or before), 2 bad arguments or no inputs, 3 some items
failed (listed, and in manifest.jsonl with their errors).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import pathlib
import shlex
import time

import numpy as np
import torch

from kama.batch import KINDS, MANIFEST_LOG, Runner, discover, get_runner, register_runner, run_batch
from kama.bodies import load_body
from kama.commands import args as A
from kama.commands import fit as fit_command
from kama.commands import image as image_command
from kama.commands import video as video_command
from kama.errors import InputError
from kama.io.keypoint_chunks import open_keypoints

SHOW_FAILED = 5
EXIT_SOME_FAILED = 3


def add_parser(sub):
    p = sub.add_parser(
        "batch", help="run kama fit or kama image over many inputs (resumable; processes or Ray)",
        description="Run the single-input command of the inputs' kind (keypoints: kama fit, image: kama image) "
                    "on every input, each into its own folder OUT_DIR/<name>/, with a log OUT_DIR/manifest.jsonl "
                    "that lets a second run skip what is done. --options gives every item's command its options.",
        epilog="exit codes: 0 all ok, 2 bad input, 3 some items failed (see OUT_DIR/manifest.jsonl)")
    p.add_argument("inputs", help="a folder (its files), a quoted glob pattern ('data/**/*.json'), or a manifest: "
                                  ".txt/.lst with one path a line, or .csv with a header path[,option,...] "
                                  "giving per-item options of the command (e.g. path,focal)")
    p.add_argument("--options", dest="command_options", type=shlex.split, default=[], metavar="'OPTIONS'",
                   help="options for every item's command, in one quoted string (--options '--no-refine "
                        "--meshes none'; a single option needs '=': --options=--no-refine)")
    p.add_argument("-o", "--out", default="out/batch",
                   help="output folder (default out/batch): OUT_DIR/<name>/ per input, each replaced as a whole "
                        "when its item runs again, and the log OUT_DIR/manifest.jsonl")
    p.add_argument("--kind", choices=KINDS, default=None,
                   help="input kind (default: from the extensions: .json/.npz/.npy/.csv keypoints, "
                        ".jpg/.png/... image, .mp4/.mov/... video)")
    p.add_argument("--workers", type=A.non_negative_int, default=None,
                   help="worker processes (default: one per core; 0: in this process), or Ray actors with "
                        "--ray (default: one per CPU of the cluster)")
    p.add_argument("--ray", default=None, metavar="auto|local|ADDRESS",
                   help="run on Ray: auto (the running cluster, else a local one), local (a new local instance) "
                        "or a cluster address; needs pip install 'kama-mesh[ray]'")
    p.add_argument("--retry-failed", action="store_true", help="run again the items that failed before")
    p.add_argument("--no-group", dest="group", action="store_false",
                   help="fit every keypoint file on its own (default: files of few frames are fitted together)")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress bar (default: when stderr is a terminal)")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------------------------
# an item's command line, parsed by the single-input command's own parser


class _ItemParser(argparse.ArgumentParser):
    def error(self, message):
        raise InputError(f"{self.prog}: {message}")


def _parse(command, name: str, path, out, options) -> argparse.Namespace:
    root = _ItemParser(prog="kama", add_help=False)
    sub = root.add_subparsers(dest="command", parser_class=_ItemParser)
    command.add_parser(sub)
    return root.parse_args([name, str(path), "-o", str(out), *options])


_COMMANDS = {"fit": fit_command, "image": image_command, "video": video_command}


def _check(name: str, options) -> None:
    """The pass-through options parse for command `name` and leave the output folder alone."""
    for o in options:
        if o in ("-o", "--out") or o.startswith("--out=") or (o.startswith("-o") and not o.startswith("--")):
            raise InputError("--options: the output folder is the batch's -o/--out; leave it out of the "
                             "command's options")
    _parse(_COMMANDS[name], name, "input", "out", options)


def _setup(name: str, options) -> None:
    """Load the body model the options name, once per worker process (load_body caches it)."""
    a = _parse(_COMMANDS[name], name, "input", "out", options)
    load_body(a.body, path=a.model_path, device=a.device)


def _options(item, options) -> list[str]:
    return list(options) + [x for pair in item.options for x in pair]


# ---------------------------------------------------------------------------------------------
# keypoint files: kama fit


def _fit_one(item, out_dir: pathlib.Path, options) -> dict:
    args = _parse(fit_command, "fit", item.path, out_dir, _options(item, options))
    code = fit_command.run(args)
    return _fit_result(out_dir, code)


def _fit_result(out_dir: pathlib.Path, code: int) -> dict:
    summary = json.loads((out_dir / "summary.json").read_text())
    if code == 3:
        raise InputError(f"every frame failed ({summary['failed'][0]['status'] if summary['failed'] else '?'}); "
                         f"see {out_dir / 'summary.json'}")
    return {"frames": summary["frames"], "frames_ok": summary["frames_ok"]}


def _fit_group_key(item, options):
    """Files that can be fitted in one call: a kama keypoint file of at most a chunk's frames;
    the key holds what the fit depends on besides the frames (options, set, 2D and camera)."""
    opts = _options(item, options)
    args = _parse(fit_command, "fit", item.path, "out", opts)
    if args.input_format != "kama":
        return None
    src = open_keypoints(item.path, chunk_size=args.chunk_size)
    if not 0 < src.num_frames <= args.chunk_size:
        return None
    camera = src.camera.to_dict() if (src.has_2d and src.camera is not None) else None
    return (tuple(opts), src.keypoint_set, src.has_2d, json.dumps(camera, sort_keys=True)), src.num_frames


def _fit_group(items, out_dirs, options) -> list:
    """One articulation + refinement over the stacked frames of `items` (which share a group
    key), then each file written by `kama fit` from its slice of that fit."""
    all_args = [_parse(fit_command, "fit", it.path, d, _options(it, options)) for it, d in zip(items, out_dirs)]
    a0 = all_args[0]
    body = load_body(a0.body, path=a0.model_path, device=a0.device)
    sources = [open_keypoints(a.keypoints, chunk_size=a.chunk_size) for a in all_args]
    parts = [next(iter(s.chunks()))[1] for s in sources]
    kset = sources[0].keypoint_set if body.can_articulate(sources[0].keypoint_set) else "kama26"
    k2 = [p.keypoints2d for p in parts]
    stacked = dataclasses.replace(
        parts[0], keypoints=np.concatenate([p.keypoints for p in parts]),
        confidence=np.concatenate([p.confidence for p in parts]),
        keypoints2d=None if any(k is None for k in k2) else np.concatenate(k2), frame_ids=None)
    fit = fit_command.fit_chunk(a0, stacked, body, kset, sources[0].camera)
    results, start = [], 0
    for a, d, p in zip(all_args, out_dirs, parts):
        n = p.num_frames
        own = frames_of(fit, start, start + n)
        start += n
        t0 = time.perf_counter()
        try:
            code = fit_command.run(a, fitter=_HandOut(own))
            result = _fit_result(d, code)
            result["write_seconds"] = round(time.perf_counter() - t0, 4)
        except Exception as exc:  # noqa: BLE001 - recorded as this item's failure
            result = exc
        results.append(result)
    return results


class _HandOut:
    """A `kama fit` fitter that returns frames of a fit already computed."""

    def __init__(self, fit):
        self.fit = fit

    def __call__(self, args, data, body, kset, camera, start=0):
        if start + data.num_frames > len(self.fit):
            raise RuntimeError(f"frames {start}..{start + data.num_frames} asked of a fit of {len(self.fit)}")
        part = frames_of(self.fit, start, start + data.num_frames)
        part.camera = camera
        return part


def frames_of(fit, start: int, stop: int):
    """Frames start..stop of a Fit (its per-frame tensors, status and extras sliced)."""
    B = len(fit)

    def cut(v):
        if isinstance(v, torch.Tensor) and v.ndim and v.shape[0] == B:
            return v[start:stop]
        if isinstance(v, list) and len(v) == B:
            return v[start:stop]
        return v

    changes = {f.name: cut(getattr(fit, f.name)) for f in dataclasses.fields(fit)
               if f.name not in ("body", "camera", "extras", "method", "keypoint_set", "twist")}
    changes["extras"] = {k: cut(v) for k, v in fit.extras.items()}
    return dataclasses.replace(fit, **changes)


# ---------------------------------------------------------------------------------------------
# photos: kama image


def _image_one(item, out_dir: pathlib.Path, options) -> dict:
    args = _parse(image_command, "image", item.path, out_dir, _options(item, options))
    image_command.run(args)
    scene = json.loads((out_dir / "scene.json").read_text())
    return {"people": scene["fitted"], **scene.get("timings_ms", {})}


# ---------------------------------------------------------------------------------------------
# videos: kama video


def _video_one(item, out_dir: pathlib.Path, options) -> dict:
    args = _parse(video_command, "video", item.path, out_dir, _options(item, options))
    video_command.run(args)
    return {"outputs": sorted(p.name for p in out_dir.iterdir() if p.is_file())}


# the functions travel to the worker processes by reference (pickled by name), hence partials
register_runner(Runner("keypoints", run_one=_fit_one, setup=functools.partial(_setup, "fit"),
                       group_key=_fit_group_key, run_group=_fit_group, check=functools.partial(_check, "fit")))
register_runner(Runner("image", run_one=_image_one, setup=functools.partial(_setup, "image"),
                       check=functools.partial(_check, "image")))
register_runner(Runner("video", run_one=_video_one, setup=functools.partial(_setup, "video"),
                       check=functools.partial(_check, "video")))


# ---------------------------------------------------------------------------------------------


def run(args) -> int:
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"output path {out} exists and is not a folder (-o/--out names a folder)")
    if args.kind is not None:
        get_runner(args.kind)  # an unavailable kind is reported before the inputs are looked at
    items, kind = discover(args.inputs, args.kind, exclude=out)
    runner = get_runner(kind)
    options = list(args.command_options)
    if runner.check is not None:
        runner.check(options)
    summary = run_batch(items, out, runner, options, workers=args.workers, ray=args.ray,
                        retry_failed=args.retry_failed, group=args.group, progress=args.progress)
    rate = (summary.ok + summary.failed) / summary.seconds if summary.seconds > 0 else 0.0
    print(f"batch of {summary.total} {kind} item(s) into {out}: {summary.ok} ok, {summary.failed} failed, "
          f"{summary.skipped} done before" + (f", {summary.previously_failed} failed before (not retried: "
                                              "--retry-failed)" if summary.previously_failed else "")
          + f"; {summary.seconds:.1f} s ({rate:.2f} items/s)")
    failed = [r for r in summary.records if r["status"] != "ok"]
    for r in failed[:SHOW_FAILED]:
        print(f"  failed: {r['input']}: {r['error']}")
    if len(failed) > SHOW_FAILED:
        print(f"  ... and {len(failed) - SHOW_FAILED} more")
    if failed or summary.previously_failed:
        print(f"details in {out / MANIFEST_LOG}" + ("" if args.retry_failed else
                                                    f"; rerun with --retry-failed: kama batch "
                                                    f"{shlex.quote(args.inputs)} -o {shlex.quote(str(out))} "
                                                    "--retry-failed"))
    return 0 if summary.all_ok else EXIT_SOME_FAILED
