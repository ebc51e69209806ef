"""The tests that compare floating-point results tightly (marked `numerics`) pass under every
vector unit torch can use on this CPU, not only the one it picks: machines differ in their
vector units (an AMD EPYC with AVX-512, an older Xeon with AVX2 only), and torch's kernels and
BLAS round differently on each (ATEN_CPU_CAPABILITY picks one; "default" is the scalar one).

The suite itself runs on the native capability; each other one the CPU has reruns the
`numerics` tests in a child process. Where the CPU has AVX-512 that covers AVX2 too.
"""

import os
import pathlib
import subprocess
import sys

import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _cpu_flags() -> set[str]:
    try:
        text = pathlib.Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return set(line.split(":", 1)[-1].split())


def supported_capabilities() -> list[str]:
    """The ATEN_CPU_CAPABILITY values this CPU runs: "default" always, "avx2" and "avx512" as
    its flags allow (torch's AVX-512 kernels need the F, BW, VL and DQ subsets)."""
    flags = _cpu_flags()
    caps = ["default"]
    if {"avx2", "fma"} <= flags:
        caps.append("avx2")
    if {"avx512f", "avx512bw", "avx512vl", "avx512dq"} <= flags:
        caps.append("avx512")
    return caps


NATIVE = torch.backends.cpu.get_cpu_capability().lower()
OTHERS = [c for c in supported_capabilities() if c != NATIVE]


def _run(cap: str, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, ATEN_CPU_CAPABILITY=cap, PYTHONHASHSEED="0")
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)


@pytest.mark.parametrize("cap", OTHERS or [pytest.param("none", marks=pytest.mark.skip("no other capability on this CPU"))])
def test_numerics_tests_pass_under(cap):
    probe = _run(cap, "-c", "import torch; print(torch.backends.cpu.get_cpu_capability())")
    assert probe.returncode == 0, probe.stderr[-2000:]
    assert probe.stdout.strip().lower() == cap, f"torch did not switch to {cap}: {probe.stdout}"
    res = _run(cap, "-m", "pytest", "-q", "-m", "numerics", "-p", "no:cacheprovider", "tests")
    tail = (res.stdout[-6000:] + res.stderr[-2000:])
    assert res.returncode == 0, f"the numerics tests failed under ATEN_CPU_CAPABILITY={cap}:\n{tail}"
    assert " passed" in res.stdout and " failed" not in res.stdout, tail


def test_this_cpu_is_read():
    """The capability list is read from this CPU, and torch runs on one of them."""
    caps = supported_capabilities()
    assert caps[0] == "default" and NATIVE in caps
