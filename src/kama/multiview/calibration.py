"""Calibrated cameras: one representation and the readers for the files users have.

Every camera is held in OpenCV's convention: a world point X (metres) maps to the camera frame
as x = R X + t (x right, y down, z forward), then to pixels with K and the distortion
coefficients (k1, k2, p1, p2[, k3]) of OpenCV's pinhole model. Readers:

- Qualisys ``.qca.txt`` (XML; what Pose2Sim's demos ship). Pixel quantities (focal lengths,
  principal point) are stored in 1/64 px; the principal point is relative to the sensor, the
  image being the ``fov_video`` window, so its left/top corner is subtracted. Pose2Sim also
  divides the distortion coefficients by 64; the same is done here so that both tools undistort
  alike. The ``transform`` holds the camera centre in mm and a rotation whose rows are the camera
  axes in world coordinates, for a camera frame with y up and z backwards: negating its y and z
  rows gives OpenCV's frame.
- Pose2Sim's calibration TOML: one table per camera with ``size``, ``matrix``, ``distortions``,
  ``rotation`` (a Rodrigues vector, world to camera) and ``translation`` (metres), plus an
  optional ``[metadata]`` table.
- kama's own JSON (or YAML when PyYAML is installed): ``{"cameras": [{"name", "size": [w, h],
  "K": 3x3, "dist": [..], "R": 3x3 or "rvec": [3], "t": [3]}], "units": "m" | "mm"}``
  (docs/multiview.md).

Every reader checks what it reads (shapes, finite numbers, a proper rotation, a positive focal
length, distinct names) and names the file and camera in its error.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from kama.errors import InputError

#: a rotation whose R^T R is further than this from the identity is refused
ROTATION_TOLERANCE = 1e-4


@dataclass(frozen=True)
class Camera:
    """A calibrated pinhole camera in OpenCV's convention (see the module docstring)."""

    name: str
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (4,) or (5,): k1, k2, p1, p2[, k3]
    R: np.ndarray  # (3, 3) world -> camera
    t: np.ndarray  # (3,) metres
    size: tuple[int, int]  # (width, height) pixels

    @property
    def center(self) -> np.ndarray:
        """The camera centre in world coordinates (metres)."""
        return -self.R.T @ self.t

    @property
    def projection(self) -> np.ndarray:
        """(3, 4) P = K [R | t], for undistorted pixels."""
        return self.K @ np.concatenate([self.R, self.t[:, None]], axis=1)

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> this camera's frame (..., 3)."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def project(self, points: np.ndarray, distort: bool = True) -> np.ndarray:
        """World points (..., 3) -> pixels (..., 2); with `distort` through the lens model."""
        x = self.to_camera(points)
        z = x[..., 2:3]
        xy = x[..., :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)
        if distort:
            xy = _distort(xy, self.dist)
        x_, y_ = xy[..., 0], xy[..., 1]
        K = self.K
        return np.stack([K[0, 0] * x_ + K[0, 1] * y_ + K[0, 2], K[1, 1] * y_ + K[1, 2]], axis=-1)

    def undistort(self, pixels: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Distorted pixels (..., 2) -> the pixels an ideal pinhole camera with the same K sees."""
        uv = np.asarray(pixels, dtype=np.float64)
        if not np.any(self.dist):
            return uv.copy()
        fx, fy, cx, cy, s = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2], self.K[0, 1]
        yn = (uv[..., 1] - cy) / fy
        xn = (uv[..., 0] - cx - s * yn) / fx
        target = np.stack([xn, yn], axis=-1)
        xy = target.copy()
        for _ in range(iterations):  # fixed point: xy = target - (distort(xy) - xy)
            xy = target - (_distort(xy, self.dist) - xy)
        return np.stack([xy[..., 0] * fx + s * xy[..., 1] + cx, xy[..., 1] * fy + cy], axis=-1)

    def as_dict(self) -> dict:
        """kama's JSON form of this camera (metres)."""
        return {"name": self.name, "size": list(self.size), "K": self.K.tolist(),
                "dist": self.dist.tolist(), "R": self.R.tolist(), "t": self.t.tolist()}


def _distort(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    d = np.zeros(5)
    d[: len(dist)] = dist
    k1, k2, p1, p2, k3 = d
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def rodrigues(rvec) -> np.ndarray:
    """Rotation vector (3,) -> rotation matrix (3, 3)."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.eye(3)
    k = r / angle
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def make_camera(name, K, dist, R, t, size, where: str = "calibration") -> Camera:
    """A checked Camera; `where` names the file in error messages."""
    label = f"{where}: camera {name!r}"

    def array(value, shape, what):
        try:
            a = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise InputError(f"{label}: {what} is not numeric ({e})") from None
        if shape is not None and a.shape != shape:
            raise InputError(f"{label}: {what} must have shape {shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"{label}: {what} has non-finite values")
        return a

    K = array(K, (3, 3), "K")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or np.any(K[1:, 0]) or np.any(K[2, :2]):
        raise InputError(f"{label}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    dist = array(dist, None, "distortion").reshape(-1)
    if len(dist) not in (0, 4, 5):
        raise InputError(f"{label}: distortion needs 4 or 5 coefficients (k1, k2, p1, p2[, k3]), got {len(dist)}")
    if len(dist) == 0:
        dist = np.zeros(4)
    R = array(R, (3, 3), "R")
    if np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(R) < 0:
        raise InputError(f"{label}: R is not a rotation matrix (orthonormal with determinant +1)")
    t = array(t, (3,), "t")
    sz = array(size, (2,), "size")
    if np.any(sz < 1) or np.any(sz != np.round(sz)):
        raise InputError(f"{label}: size must be two positive integers (width, height), got {sz.tolist()}")
    return Camera(str(name), K, dist, R, t, (int(sz[0]), int(sz[1])))


def _checked_set(cameras: list[Camera], where: str) -> list[Camera]:
    if not cameras:
        raise InputError(f"{where}: no cameras in the calibration")
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise InputError(f"{where}: camera names are not unique: {names}")
    return cameras


def read_qca(path) -> list[Camera]:
    """Cameras of a Qualisys ``.qca.txt`` calibration (see the module docstring for its units)."""
    path = pathlib.Path(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise InputError(f"{path}: calibration file not found") from None
    except ET.ParseError as e:
        raise InputError(f"{path}: not a Qualisys calibration (XML parse error: {e})") from None
    cams = []
    for i, node in enumerate(root.findall("cameras/camera")):
        name = node.get("serial") or f"cam{i + 1:02d}"
        fov, tr, intr = node.find("fov_video"), node.find("transform"), node.find("intrinsic")
        if fov is None or tr is None or intr is None:
            raise InputError(f"{path}: camera {name!r} lacks fov_video, transform or intrinsic")
        try:
            left, top = float(fov.get("left")), float(fov.get("top"))
            w = float(fov.get("right")) - left + 1
            h = float(fov.get("bottom")) - top + 1
            f = {k: float(intr.get(k)) for k in ("focalLengthU", "focalLengthV", "centerPointU", "centerPointV",
                                                  "radialDistortion1", "radialDistortion2",
                                                  "tangentalDistortion1", "tangentalDistortion2")}
            skew = float(intr.get("skew", 0.0))
            M = np.array([[float(tr.get(f"r{a}{b}")) for b in (1, 2, 3)] for a in (1, 2, 3)])
            centre = np.array([float(tr.get(k)) for k in ("x", "y", "z")]) / 1000.0
        except (TypeError, ValueError) as e:
            raise InputError(f"{path}: camera {name!r} has a missing or non-numeric value ({e})") from None
        K = np.array([[f["focalLengthU"] / 64, skew / 64, f["centerPointU"] / 64 - left],
                      [0.0, f["focalLengthV"] / 64, f["centerPointV"] / 64 - top],
                      [0.0, 0.0, 1.0]])
        dist = np.array([f["radialDistortion1"], f["radialDistortion2"],
                         f["tangentalDistortion1"], f["tangentalDistortion2"]]) / 64
        R = np.diag([1.0, -1.0, -1.0]) @ M  # rows: camera axes (y up, z back) -> OpenCV (y down, z forward)
        cams.append(make_camera(name, K, dist, R, -R @ centre, (w, h), str(path)))
    return _checked_set(cams, str(path))


def read_pose2sim_toml(path) -> list[Camera]:
    """Cameras of a Pose2Sim calibration TOML (Rodrigues rotation and translation, metres)."""
    path = pathlib.Path(path)
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        raise InputError(f"{path}: reading TOML calibrations needs Python 3.11 or newer (tomllib)") from None
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: calibration file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not a TOML calibration ({e})") from None
    cams = []
    for key, table in data.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        missing = [k for k in ("size", "matrix", "distortions", "rotation", "translation") if k not in table]
        if missing:
            raise InputError(f"{path}: camera {key!r} lacks {', '.join(missing)}")
        if table.get("fisheye", False):
            raise InputError(f"{path}: camera {key!r} is a fisheye camera, which kama does not model")
        rvec = np.asarray(table["rotation"], dtype=np.float64)
        if rvec.shape != (3,):
            raise InputError(f"{path}: camera {key!r}: rotation must be a Rodrigues vector of 3 numbers")
        cams.append(make_camera(table.get("name", key), table["matrix"], table["distortions"], rodrigues(rvec),
                                table["translation"], table["size"], str(path)))
    return _checked_set(cams, str(path))


def read_json(path) -> list[Camera]:
    """Cameras of kama's JSON (or YAML) calibration (docs/multiview.md)."""
    path = pathlib.Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: calibration file not found") from None
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not a text file ({e})") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ModuleNotFoundError:
            raise InputError(f"{path}: reading YAML needs PyYAML (pip install pyyaml); or use JSON") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise InputError(f"{path}: not valid YAML ({e})") from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), list):
        raise InputError(f"{path}: expected an object with a list 'cameras'")
    units = data.get("units", "m")
    if units not in ("m", "mm"):
        raise InputError(f"{path}: units must be 'm' or 'mm', got {units!r}")
    to_m = 1.0 if units == "m" else 1e-3
    cams = []
    for i, c in enumerate(data["cameras"]):
        if not isinstance(c, dict):
            raise InputError(f"{path}: camera {i} is not an object")
        name = c.get("name", f"cam{i + 1:02d}")
        if ("R" in c) == ("rvec" in c):
            raise InputError(f"{path}: camera {name!r} needs exactly one of 'R' (3x3) or 'rvec' (3)")
        missing = [k for k in ("K", "t", "size") if k not in c]
        if missing:
            raise InputError(f"{path}: camera {name!r} lacks {', '.join(missing)}")
        R = c["R"] if "R" in c else rodrigues(c["rvec"])
        t = np.asarray(c["t"], dtype=np.float64) * to_m if _numeric(c["t"]) else c["t"]
        cams.append(make_camera(name, c["K"], c.get("dist", []), R, t, c["size"], str(path)))
    return _checked_set(cams, str(path))


def _numeric(value) -> bool:
    try:
        np.asarray(value, dtype=np.float64)
        return True
    except (TypeError, ValueError):
        return False


def write_json(path, cameras: list[Camera]) -> pathlib.Path:
    """Write cameras as kama's JSON calibration (metres)."""
    path = pathlib.Path(path)
    path.write_text(json.dumps({"units": "m", "cameras": [c.as_dict() for c in cameras]}, indent=1))
    return path


def read_calibration(path: str | os.PathLike) -> list[Camera]:
    """Cameras from a calibration file, its format chosen by the name: ``*.qca.txt`` (Qualisys),
    ``*.toml`` (Pose2Sim), ``*.json`` / ``*.yaml`` / ``*.yml`` (kama)."""
    path = pathlib.Path(path)
    name = path.name.lower()
    if not path.exists():
        raise InputError(f"{path}: calibration file not found")
    if name.endswith(".qca.txt") or name.endswith(".qca"):
        return read_qca(path)
    if name.endswith(".toml"):
        return read_pose2sim_toml(path)
    if name.endswith((".json", ".yaml", ".yml")):
        return read_json(path)
    raise InputError(f"{path}: unknown calibration format (expected .qca.txt, .toml, .json or .yaml)")


__all__ = ["Camera", "make_camera", "read_calibration", "read_qca", "read_pose2sim_toml", "read_json",
           "write_json", "rodrigues"]
