"""Process-level settings that figures depend on: torch's CPU thread count and the machine.

Floating-point reductions depend on the thread count (the fitted pose prior differs by ~1e-8
between one and two threads), and on a busy 2-core machine one torch thread is several times
faster than two for the small batches of the photo path and the prior build (BENCHMARKS.md).
"""

from __future__ import annotations

import contextlib
import platform

import torch


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run the block with torch on `n` CPU threads, restored afterwards (None: leave as is)."""
    if n is None:
        yield
        return
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"thread count must be an int >= 1, got {n!r}")
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def kept_tables(build):
    """A builder of tables kept between calls (a body's plans, a prior, joint limits), run
    outside inference mode: tables made on a first call from inside it (kama.refine's
    least-squares solver runs there) then serve autograd later too (Adam, the silhouette stage:
    tensors made in inference mode cannot be saved for backward)."""
    return torch.inference_mode(False)(build)


def machine_description() -> str:
    """CPU model, torch threads and versions, printed next to every throughput figure."""
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {torch.get_num_threads()} torch threads, torch {torch.__version__}, Python {platform.python_version()}"


__all__ = ["kept_tables", "machine_description", "torch_threads"]
