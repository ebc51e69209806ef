"""Shared timing helpers for the benchmark scripts (they print figures; BENCHMARKS.md records them)."""

from __future__ import annotations

import pathlib
import resource
import subprocess
import sys
import time
import types

import torch

from kama.runtime import machine_description


def machine() -> str:
    """The machine line printed next to every figure (kama.runtime.machine_description)."""
    return machine_description()


def timeit(fn, min_time: float = 1.0, warmup: int = 2) -> float:
    """Median seconds per call over repeated runs lasting at least min_time."""
    for _ in range(warmup):
        fn()
    times = []
    start = time.perf_counter()
    while time.perf_counter() - start < min_time or len(times) < 3:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def interleaved(fns: dict, min_time: float, device: str = "cpu") -> dict:
    """Median wall and CPU seconds per call of each function, calls interleaved round-robin so
    that a changing machine load hits them alike (a CUDA device synchronised around each)."""
    if torch.device(device).type == "cuda":
        fns = {k: (lambda f=f: (f(), torch.cuda.synchronize())) for k, f in fns.items()}
    for f in fns.values():
        f()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    start = time.perf_counter()
    while time.perf_counter() - start < min_time or min(len(v) for v in wall.values()) < 5:
        for k, f in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            f()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    med = lambda v: sorted(v)[len(v) // 2]  # noqa: E731
    return {k: (med(wall[k]), med(cpu[k])) for k in fns}


def module_at(rev: str, path: str, name: str, missing_ok: bool = False):
    """The module at `path` (relative to the repository) as of git revision `rev`, loaded beside
    the current one under `name`; when git or the revision is not there: None with missing_ok
    (a note printed), else SystemExit."""
    root = pathlib.Path(__file__).resolve().parent.parent
    res = subprocess.run(["git", "-C", str(root), "show", f"{rev}:{path}"], capture_output=True, text=True)
    if res.returncode != 0:
        if missing_ok:
            print(f"(no baseline: git show {rev}:{path} failed: {res.stderr.strip()})")
            return None
        raise SystemExit(f"git show {rev}:{path} failed: {res.stderr.strip()}")
    mod = types.ModuleType(name)
    sys.modules[name] = mod
    exec(compile(res.stdout, f"{path}@{rev}", "exec"), mod.__dict__)
    return mod
