"""The files of a multi-view capture (kama.multiview.pipeline.MultiviewResult).

- animation.glb: the skinned, animated body (kama.io.gltf.skinned_glb_bytes) in glTF's axes of
  the fit frame (+Y the calibration's up, the reference camera at the origin), plus one glTF
  perspective camera node per calibrated camera at its calibrated pose, named after it (glTF
  cameras have no principal point or distortion: the view is centred on the optical axis).
- animation.bvh: the same motion (kama.io.bvh), in the same axes.
- params.npz: the fit ("kama-fit" format) with, under "meta", the calibration, the fit frame
  (R_fit, centre: x_fit = R_fit (X_world - centre)), the videos, frame indices and metrics.
- triangulation.npz / triangulation.json: the triangulated kama26 keypoints in the
  calibration's world (metres), their confidence, per view the points used and the
  reprojection residuals (undistorted pixels), the 2D detections, the swapped labels.
- overlay_<camera>.mp4: the mesh over each view's undistorted frames (render_overlays).
"""

from __future__ import annotations

import json
import pathlib
import struct

import numpy as np

from kama.io.bvh import save_bvh
from kama.io.gltf import perspective_camera, skinned_glb_bytes
from kama.io.params import fit_twist
from kama.multiview.pipeline import MultiviewResult, render_overlays

_FLIP = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes <-> OpenGL (glTF) axes: a half turn about x


def _quat_xyzw(R: np.ndarray) -> list[float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method)."""
    m = R
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, (m[k, j] - m[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q)
    return (q / np.linalg.norm(q)).tolist()


def camera_nodes(result: MultiviewResult) -> list[dict]:
    """glTF nodes (name, rotation, translation) of the calibrated cameras in the GLB's frame.

    A point x_c in camera c's OpenCV frame is X = R_c^T x_c + centre_c in the world and
    F R_fit (X - centre) in the GLB (F: OpenCV -> glTF axes); the node's local frame is the
    glTF camera's (x_c = F x_node), so the node's rotation is F R_fit R_c^T F and its
    translation F R_fit (centre_c - centre)."""
    nodes = []
    for cam in result.cameras:
        rot = _FLIP @ result.R_fit @ cam.R.T @ _FLIP
        pos = _FLIP @ result.R_fit @ (cam.center - result.centre)
        nodes.append({"name": cam.name, "rotation": _quat_xyzw(rot), "translation": pos.tolist()})
    return nodes


def _split_glb(data: bytes) -> tuple[dict, bytes]:
    magic, version, length = struct.unpack_from("<III", data, 0)
    n, kind = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20:20 + n].decode("utf-8"))
    rest = data[20 + n:]
    binary = b""
    if rest:
        m, _ = struct.unpack_from("<II", rest, 0)
        binary = rest[8:8 + m]
    return doc, binary


def _join_glb(doc: dict, binary: bytes) -> bytes:
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js
    if binary:
        body += struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body


def glb_with_cameras(result: MultiviewResult, frames=None) -> bytes:
    """animation.glb's bytes: the skinned GLB of the fit plus one camera node per view."""
    doc, binary = _split_glb(skinned_glb_bytes(result.fit, frames=frames, fps=result.fps, camera=None))
    doc["cameras"] = []
    for v, (cam, node) in enumerate(zip(result.cameras, camera_nodes(result))):
        w, h = cam.size
        doc["cameras"].append({**perspective_camera(float(cam.K[1, 1]), w, h), "name": cam.name})
        node["camera"] = v
        doc["nodes"].append(node)
        doc["scenes"][0]["nodes"].append(len(doc["nodes"]) - 1)
    return _join_glb(doc, binary)


def _listed(a: np.ndarray, digits: int = 4):
    return [None if not np.isfinite(x) else round(float(x), digits) for x in np.asarray(a).reshape(-1)]


def triangulation_arrays(result: MultiviewResult) -> dict:
    tri = result.triangulation
    return {
        "points": tri.points, "confidence": tri.confidence, "views_used": tri.views_used,
        "reprojection_px": tri.reprojection_px, "points2d": result.points2d, "confidence2d": result.confidence2d,
        "swapped": result.swapped, "detected": result.detected, "frame_indices": result.frame_indices,
        "camera_names": np.array([c.name for c in result.cameras]),
    }


def triangulation_json(result: MultiviewResult) -> dict:
    """The triangulation in JSON: world points per frame (metres, null where missing), and per
    view the mean residual and the number of points it took part in."""
    tri = result.triangulation
    F, K, _ = tri.points.shape
    per_view = {}
    for v, cam in enumerate(result.cameras):
        used = tri.views_used[v]
        e = tri.reprojection_px[v][used]
        per_view[cam.name] = {"points_used": int(used.sum()), "mean_residual_px": float(e.mean()) if e.size else None,
                              "frames_detected": int(result.detected[v].sum()),
                              "swapped_frames": int(result.swapped[v].sum())}
    return {
        "format": "kama-triangulation", "units": "m", "keypoint_set": "kama26", "world": "the calibration's",
        "cameras": [c.name for c in result.cameras], "frame_indices": result.frame_indices.tolist(),
        "fps": result.fps, "views": per_view,
        "frames": [{"frame": int(result.frame_indices[k]),
                    "points": [_listed(tri.points[k, j]) if np.isfinite(tri.points[k, j]).all() else None for j in range(K)],
                    "views_used": tri.views_used[:, k].sum(0).tolist()} for k in range(F)],
    }


def write_outputs(result: MultiviewResult, folder: pathlib.Path, overlays: bool = True) -> list[str]:
    """Write a MultiviewResult's files into `folder` (which must exist); returns their names."""
    folder = pathlib.Path(folder)
    fit = result.fit
    ok_idx = np.flatnonzero(result.ok)
    names = []
    if overlays:
        paths = {c.name: folder / f"overlay_{_safe(c.name)}.mp4" for c in result.cameras}
        render_overlays(result, paths)
        names += [p.name for p in paths.values()]
    (folder / "animation.glb").write_bytes(glb_with_cameras(result, frames=ok_idx))
    save_bvh(folder / "animation.bvh", fit, frames=ok_idx, fps=result.fps)
    np.savez_compressed(folder / "triangulation.npz", **triangulation_arrays(result))
    (folder / "triangulation.json").write_text(json.dumps(triangulation_json(result)))
    fit.twist = fit_twist(fit)
    meta = {
        "calibration": [c.as_dict() for c in result.cameras], "videos": list(result.videos),
        "fit_frame": {"R_fit": result.R_fit.tolist(), "centre": result.centre.tolist(), "up": result.up.tolist(),
                      "reference_view": result.cameras[result.reference].name,
                      "definition": "x_fit = R_fit (X_world - centre); y down, z the reference view's level heading"},
        "fps": result.fps, "every": result.every, "frame_indices": result.frame_indices.tolist(),
        "smoothing": result.smoothing, "timings_ms": {k: round(v, 1) for k, v in result.timings_ms.items()},
        "notes": list(result.notes), "metrics": result.metrics,
    }
    fit.save(folder / "params.npz", meta=meta)
    (folder / "report.json").write_text(json.dumps(result.metrics, indent=1))
    return names + ["animation.glb", "animation.bvh", "params.npz", "triangulation.npz", "triangulation.json",
                    "report.json"]


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name) or "camera"


__all__ = ["camera_nodes", "glb_with_cameras", "triangulation_arrays", "triangulation_json", "write_outputs"]
