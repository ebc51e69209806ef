"""Argument types shared by the sub-commands: each checks its value when the command line is
parsed, so a bad value is reported before any work starts."""

from __future__ import annotations

import argparse

from kama.io.mesh import DEFAULT_FRAME, MESH_FORMATS, MESH_FRAMES
from kama.refine import ROBUST_KERNELS
from kama.view.report import write_report

TWISTS = ("hinge", "top-down", "local", "keep")
TWIST_HELP = (
    "twist about the limbs, which keypoints do not fix: hinge (default: elbows and knees bend "
    "about their hinge axes), top-down (no twist, the paper's removal against final parents), "
    "local (the paper's literal order), keep (no twist removal)"
)


def positive_int(text: str) -> int:
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


def mesh_count(text: str) -> int | None:
    """--meshes: 'all' (None), 'none' (0) or a non-negative integer N (the first N frames)."""
    t = text.strip().lower()
    if t == "all":
        return None
    if t == "none":
        return 0
    try:
        value = int(t)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 'all', 'none' or a non-negative integer, got {text!r}")
    return value


def mesh_formats(text: str) -> list[str]:
    """--format: comma-separated mesh formats (obj, ply, glb), at least one, no repeats."""
    formats = [f.strip().lower().lstrip(".") for f in text.split(",") if f.strip()]
    known = [f.lstrip(".") for f in MESH_FORMATS]
    bad = [f for f in formats if f not in known]
    if bad or not formats:
        raise argparse.ArgumentTypeError(f"unknown mesh format(s) {bad or [text]}; use {', '.join(known)} "
                                         "(comma separated)")
    return list(dict.fromkeys(formats))


def add_frame(p) -> None:
    """--frame: the axes of every mesh file written (JSON keypoints and parameters stay in OpenCV axes)."""
    p.add_argument("--frame", default=DEFAULT_FRAME, choices=MESH_FRAMES,
                   help="axes of the mesh files: gl (default: the OpenGL/glTF camera frame, x right, y up, "
                        "z toward the viewer, as glTF viewers and Blender expect) or cv (OpenCV camera "
                        "frame, x right, y down, z forward, like the JSON files)")


def device(text: str) -> str:
    """--device: a torch device that exists here (cpu, cuda, cuda:1, mps, ...)."""
    import torch

    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"unknown device {text!r}; use cpu, cuda, cuda:N or mps") from None
    if dev.type == "cpu":
        return text
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise argparse.ArgumentTypeError(f"device {text!r}: CUDA is not available on this machine "
                                             "(no GPU or a CPU-only torch build); use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise argparse.ArgumentTypeError(f"device {text!r}: this machine has {torch.cuda.device_count()} "
                                             "CUDA device(s)")
        return text
    backend = getattr(torch.backends, dev.type, None) if dev.type == "mps" else getattr(torch, dev.type, None)
    available = getattr(backend, "is_available", None)
    if available is None:
        raise argparse.ArgumentTypeError(f"unsupported device {text!r}; use cpu, cuda, cuda:N or mps")
    if not available():
        raise argparse.ArgumentTypeError(f"device {text!r} is not available on this machine")
    return text


def add_device(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="cpu", type=device, help="torch device: cpu (default), cuda, cuda:N, mps")


def add_out(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument("-o", "--out", default=default,
                   help=f"output folder (default {default}); created if missing, files of kama's previous "
                        "run there are replaced, other files are left alone")


def add_refine(p: argparse.ArgumentParser) -> None:
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="refine the articulation against the keypoints with the pose/shape priors (default: on; "
                        "--no-refine gives the closed-form articulation alone)")
    p.add_argument("--iterations", type=non_negative_int, default=None, help="refinement iterations (default: the solver's, kama.refine.DEFAULT_ITERATIONS)")


def add_robust(p: argparse.ArgumentParser) -> None:
    """--robust: the refinement's robust data terms (kama.refine.robust)."""
    p.add_argument("--robust", default=None, choices=(*ROBUST_KERNELS, "none"),
                   help="robust 3D/2D keypoint terms in the refinement, so that a few wild keypoints do not drag "
                        "the body: gm (Geman-McClure), huber, or none (plain squares, the paper's); default: the "
                        "solver's (gm with LM, anny's; none with Adam, the SMPL family's; BENCHMARKS.md, "
                        "\"Robust data terms\")")


def add_html(p: argparse.ArgumentParser) -> None:
    """--html: also write report.html (see write_html)."""
    p.add_argument("--html", action="store_true",
                   help="also write report.html: the figures and a 3D view of the fit in one self-contained "
                        "page that opens offline (see also `kama view`)")


def write_html(args, folder, **kw) -> None:
    """report.html into `folder` (the staged output folder, so it lands with the other files)
    when --html was given; kw: write_report's fits / body / model_path."""
    if getattr(args, "html", False):
        write_report(folder, where=str(args.out), **kw)
