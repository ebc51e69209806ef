"""Test and benchmark data shipped inside wheels on PyPI, fetched once with pip and cached.

    path = sports2d_demo()           # Sports2D/Demo/demo.mp4, 230 frames, 1768x994, 30 fps

The wheel is downloaded with `pip download --no-deps` (the ordinary client, no index scraping)
into KAMA_PYPI_CACHE (default ~/.cache/kama/pypi); the wanted member is extracted next to it and
reused while it exists. Nothing lands in the repository. Under pytest, `require(...)` turns a
failed download into a skip naming the reason; scripts get DataUnavailable.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import zipfile

SPORTS2D = ("sports2d", "0.8.34", "Sports2D/Demo/demo.mp4")
POSE2SIM = ("pose2sim", "0.10.49", "Pose2Sim/Demo_Batch/")


class DataUnavailable(RuntimeError):
    """The wheel could not be downloaded (no registry access) or lacks the file."""


def cache_dir() -> pathlib.Path:
    return pathlib.Path(os.environ.get("KAMA_PYPI_CACHE", pathlib.Path.home() / ".cache" / "kama" / "pypi"))


def _wheel(package: str, version: str) -> pathlib.Path:
    """The wheel package==version: from the cache (its own folder or the cache's top), else
    downloaded with pip into the package's folder."""
    root = cache_dir() / f"{package}-{version}"
    wheels = sorted(root.glob("*.whl")) + sorted(cache_dir().glob(f"{package}-{version}-*.whl"))
    if wheels:
        return wheels[0]
    root.mkdir(parents=True, exist_ok=True)
    _download(package, version, root)
    return sorted(root.glob("*.whl"))[0]


def wheel_folder(package: str, version: str, prefix: str) -> pathlib.Path:
    """Every file of the wheel package==version under `prefix` (a folder inside it, ending in
    "/"), extracted into the cache's folder `package`; returns that folder's path. Reused while
    its files are there (a ".complete" marker is written after the last one)."""
    dest = cache_dir() / package
    target = dest / prefix
    if (target / ".complete").is_file():
        return target
    wheel = _wheel(package, version)
    with zipfile.ZipFile(wheel) as zf:
        names = [n for n in zf.namelist() if n.startswith(prefix) and not n.endswith("/")]
        if not names:
            raise DataUnavailable(f"{wheel.name} has no {prefix}")
        for n in names:
            out = dest / n
            if out.is_file() and out.stat().st_size == zf.getinfo(n).file_size:
                continue
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_name(out.name + ".part")
            tmp.write_bytes(zf.read(n))
            os.replace(tmp, out)
    (target / ".complete").write_text("")
    return target


def _download(package: str, version: str, root: pathlib.Path) -> None:
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary", ":all:",
           f"{package}=={version}", "-d", str(root), "--quiet"]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise DataUnavailable(f"pip download {package}=={version} failed: {exc}") from None
    if r.returncode != 0 or not sorted(root.glob("*.whl")):
        tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["no output"]
        raise DataUnavailable(f"pip could not download {package}=={version}: {tail[0][:200]}")


def wheel_member(package: str, version: str, member: str) -> pathlib.Path:
    """The file `member` of the wheel package==version, extracted into the cache."""
    root = cache_dir() / f"{package}-{version}"
    target = root / member
    if target.is_file() and target.stat().st_size > 0:
        return target
    root.mkdir(parents=True, exist_ok=True)
    wheels = sorted(root.glob("*.whl"))
    if not wheels:
        _download(package, version, root)
        wheels = sorted(root.glob("*.whl"))
    with zipfile.ZipFile(wheels[0]) as zf:
        try:
            data = zf.read(member)
        except KeyError:
            raise DataUnavailable(f"{wheels[0].name} has no {member}") from None
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + ".part")
    tmp.write_bytes(data)
    os.replace(tmp, target)
    return target


def sports2d_demo() -> pathlib.Path:
    """Sports2D's demo clip (a walker, and a person standing on a box; 1768x994, 30 fps)."""
    return wheel_member(*SPORTS2D)


def pose2sim_demo() -> pathlib.Path:
    """Pose2Sim's Demo_Batch folder: calibration/Calib.qca.txt (Qualisys, four cameras) and
    Trial_1, Trial_2 with videos/cam01-04.mp4 (1088x1920, 60 fps, 100 frames; several people
    in Trial_2)."""
    return wheel_folder(*POSE2SIM)


def require(fetch=sports2d_demo) -> pathlib.Path:
    """`fetch()` under pytest: skips the calling test with the reason when the data is unavailable."""
    import pytest

    try:
        return fetch()
    except DataUnavailable as exc:
        pytest.skip(str(exc))


if __name__ == "__main__":  # pragma: no cover - a helper for benchmarks: prints the path
    print(sports2d_demo())
