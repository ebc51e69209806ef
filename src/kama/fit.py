"""The result of fitting a body to keypoints: parameters, fitted keypoints, meshes on demand."""

from __future__ import annotations

import logging
import os
import pathlib
from dataclasses import dataclass, field

import numpy as np
import torch

from kama.bodies import BODIES, SkinnedBody, load_body
from kama.bodies.smpl import SMPLBody
from kama.errors import InputError
from kama.io import save_mesh
from kama.io.params import ARRAYS, camera_intrinsics, fit_record, load_params, save_fit

log = logging.getLogger(__name__)


@dataclass
class Fit:
    """A fitted body in camera space (metres; x right, y down, z forward).

    pose: (B, J, 3) parent-relative axis-angle of the body's bones (radians).
    shape: (B, S); scale: (B,); translation: (B, 3).
    keypoints: (B, K, 3) the fitted body's keypoints; target: (B, K, 3) the input (NaN missing).
    residuals: (B, K) distance fitted-to-input (metres; NaN where the input was missing).
    confidence: (B, K) the confidences used.
    status: per frame "ok" or "failed: <reason>" (None: all ok). camera: the input's intrinsics
    (kama.io.CameraIntrinsics or anything with fx, fy, cx, cy, width, height), frame_ids: the
    input's frame ids, twist: "hinge", "top-down", "local" or "keep" (all optional).
    """

    body: object
    keypoint_set: str
    pose: torch.Tensor
    shape: torch.Tensor
    scale: torch.Tensor
    translation: torch.Tensor
    keypoints: torch.Tensor
    residuals: torch.Tensor
    target: torch.Tensor
    confidence: torch.Tensor
    method: str = "articulation"
    extras: dict = field(default_factory=dict)
    status: list[str] | None = None  # per frame: "ok" or "failed: <reason>"; None means all ok
    camera: object = None  # intrinsics of the input (fx, fy, cx, cy, width, height), if known
    frame_ids: list | None = None  # the input's frame ids (ints or strings), if known
    twist: str | None = None  # articulation twist variant; None: the one `method` names, if any

    def __len__(self) -> int:
        return self.pose.shape[0]

    @property
    def ok(self) -> np.ndarray:
        """(B,) bool: the frames whose status is "ok" (every frame when `status` is None)."""
        if self.status is None:
            return np.ones(len(self), dtype=bool)
        return np.array([s == "ok" for s in self.status], dtype=bool)

    def vertices(self, frames=None, chunk_size: int = 256) -> torch.Tensor:
        """(B, V, 3) the fitted meshes (computed on demand, chunk by chunk)."""
        idx = torch.arange(len(self)) if frames is None else torch.as_tensor(frames).reshape(-1)
        out = []
        with torch.no_grad():
            for start in range(0, len(idx), chunk_size):
                sel = idx[start : start + chunk_size]
                res = self.body(
                    pose=self.pose[sel],
                    shape=self.shape[sel],
                    scale=self.scale[sel],
                    translation=self.translation[sel],
                    vertices=True,
                    keypoint_set=None,
                )
                out.append(res.vertices)
        return torch.cat(out)

    def joints(self) -> torch.Tensor:
        """(B, J, 3) posed joints in camera space."""
        with torch.no_grad():
            return self.body(
                pose=self.pose, shape=self.shape, scale=self.scale, translation=self.translation,
                vertices=False, keypoint_set=None,
            ).joints

    def mean_residual_mm(self) -> torch.Tensor:
        """(B,) mean residual over the valid keypoints, mm."""
        r = self.residuals
        return torch.nanmean(r, dim=1) * 1000.0

    # -------------------------------------------------------------- outputs
    def parameters(self) -> dict:
        """The record a parameter file holds: header fields and per-frame numpy arrays (see
        kama.io.params and docs/params-format.md)."""

        return fit_record(self)

    def save(self, path: str | os.PathLike, meta: dict | None = None) -> pathlib.Path:
        """Write the parameters as .npz or .json (format "kama-fit", atomically); `load_fit`
        reads them back. meta: extra JSON-able information stored beside `extras`."""

        return save_fit(path, self, meta)

    @classmethod
    def load(cls, path: str | os.PathLike, body=None, device=None) -> "Fit":
        """Read a parameter file written by `save`, `kama fit` or `kama image` (see load_fit)."""
        return load_fit(path, body=body, device=device)

    def export_mesh(self, path: str | os.PathLike, frame: int = 0, axes: str = "gl") -> pathlib.Path:
        """Write one frame's mesh (.obj, .ply or .glb, with vertex normals) in camera space.

        axes: "gl" (default: the OpenGL/glTF camera frame, x right, y up, z toward the viewer, as
        glTF viewers and Blender expect) or "cv" (OpenCV's, x right, y down, z forward, like the
        parameter and keypoint files). A .glb also holds the fit's camera when it has the image size.
        """
        if not 0 <= frame < len(self):
            raise InputError(f"frame {frame} out of range for a fit of {len(self)} frame(s)")
        v = self.vertices([frame])[0]
        cam = self.camera if self.camera is not None and self.camera.height is not None else None
        return save_mesh(path, v, self.body.faces, frame=axes, camera=cam)


def load_fit(path: str | os.PathLike, body=None, device=None) -> Fit:
    """Read a parameter file (format "kama-fit", docs/params-format.md) back into a Fit whose
    meshes equal the saved fit's.

    Args:
        path: .json or .npz written by Fit.save, `kama fit` or `kama image`.
        body: None (load the body the file names: possible for anny; an SMPL-family body needs
            its licensed model file), a loaded body, a body name, or the path of the SMPL-family
            model file (kind and number of betas come from the parameter file).
        device: torch device of a body loaded here (a given body keeps its own device).
    Raises:
        InputError: the file is not a readable kama-fit file, or the body does not match it.
    """

    path = pathlib.Path(path)
    rec = load_params(path)
    body = _body_for(rec, body, device, path)
    _check_body(rec, body, path)
    cast = dict(device=body.device, dtype=body.dtype)
    return Fit(
        body=body, keypoint_set=rec["keypoint_set"], method=rec["method"], extras=dict(rec["meta"]),
        status=rec["status"], camera=camera_intrinsics(rec["camera"]), frame_ids=rec["frame_ids"],
        twist=rec["twist"], **{k: torch.as_tensor(rec[k]).to(**cast) for k in ARRAYS},
    )


def _body_for(rec: dict, body, device, path):
    """The body to rebuild the fit of record `rec` with (see load_fit's `body`)."""

    dtype = getattr(torch, rec["dtype"])
    kind, model = rec["body"], rec["body_model"]
    if isinstance(body, SkinnedBody):  # a given body keeps its device and dtype
        return body
    if body is None or (isinstance(body, str) and body in BODIES):
        if body is not None and body != kind:
            raise InputError(f"{path} was fitted with body {kind!r}, not {body!r}")
        if model.get("model_file") is not None:
            raise InputError(
                f"{path} was fitted with the {kind} body ({model['model_file']}, {model.get('num_betas')} betas), "
                f"whose licensed model file kama cannot ship: pass body=kama.load_body({kind!r}, path=...) "
                "or body=<path of the model file>"
            )
        if kind != "anny":
            raise InputError(f"{path}: body {kind!r} cannot be loaded by name; pass the loaded body as body=")
        from importlib import metadata

        saved, current = model.get("version"), metadata.version("anny")
        if saved and saved != current:
            log.warning("%s was fitted with anny %s; anny %s is installed (meshes may differ)", path, saved, current)
        return load_body("anny", device=device, dtype=dtype)
    if isinstance(body, (str, os.PathLike)):
        if model.get("model_file") is None:
            raise InputError(f"{path} was fitted with body {kind!r}, which takes no model file")

        if pathlib.Path(body).name != model["model_file"]:
            log.warning("%s was fitted with model file %s; loading %s", path, model["model_file"], body)
        return SMPLBody(body, kind=kind, num_betas=model.get("num_betas"), dtype=dtype, device=device)
    raise InputError(f"body must be None, a loaded body, a body name or a model file path, got {type(body).__name__}")


def _check_body(rec: dict, body, path) -> None:
    if body.name != rec["body"]:
        raise InputError(f"{path} was fitted with body {rec['body']!r}, not {body.name!r}")
    for k, have in (("joint_names", list(body.joint_names)), ("shape_names", list(body.shape_names))):
        if rec[k] != have:
            raise InputError(f"{path}: the file's {k} ({len(rec[k])}) do not match the body's ({len(have)})")
    try:
        kp = list(body.keypoint_names(rec["keypoint_set"]))
    except (KeyError, ValueError):
        raise InputError(f"{path}: body {body.name!r} has no keypoint set {rec['keypoint_set']!r}") from None
    if kp != rec["keypoint_names"]:
        raise InputError(f"{path}: the file's keypoint names do not match {body.name}'s {rec['keypoint_set']}")
