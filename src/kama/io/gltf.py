"""A static glTF 2.0 binary (GLB) writer: one triangle mesh with smooth vertex normals, a plain
PBR material and, optionally, the perspective camera of the photo.

glTF fixes its axes: +Y up, +Z toward the viewer, a camera looking down its local -Z (the OpenGL
camera frame). kama's camera space is OpenCV's (x right, y down, z forward); the two differ by a
half turn about x (y and z negated), a rotation, so triangle winding and normals carry over.
"""

from __future__ import annotations

import json
import math
import pathlib
import struct

import numpy as np
import roma
import torch

from kama.errors import InputError
from kama.io.atomic import atomic_path

# glTF constants (the specification's numeric enums).
_FLOAT, _UINT16, _UINT32 = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TRIANGLES = 4
_GLB_MAGIC, _CHUNK_JSON, _CHUNK_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942

# The camera node's rotation (x, y, z, w) when the mesh stays in OpenCV axes: a half turn about
# x makes the node's -Z (glTF's viewing direction) the mesh's +z and its +Y the mesh's -y.
_CV_CAMERA_ROTATION = [1.0, 0.0, 0.0, 0.0]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit smooth normals: the area-weighted sum of the adjacent faces' normals (the face
    normal follows counter-clockwise winding). Vertices on no face, or only on degenerate faces,
    get +z so every normal is unit length."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = np.zeros_like(v)
    if f.size:
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        fn = np.cross(b - a, c - a)  # length = twice the area: area weighting for free
        for k in range(3):
            np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    good = length[:, 0] > 1e-20
    n[good] /= length[good]
    n[~good] = (0.0, 0.0, 1.0)
    return n


def perspective_camera(fy: float, width: int, height: int, znear: float = 0.01) -> dict:
    """glTF perspective camera of a pinhole with focal length fy (pixels) and an image of
    width x height: yfov = 2 atan(height / (2 fy)), aspectRatio = width / height, no far plane.
    glTF cameras have no principal point: the view is centred on the optical axis."""
    if not (fy > 0 and width > 0 and height > 0):
        raise ValueError(f"camera needs fy > 0 and a positive image size, got fy={fy}, {width}x{height}")
    return {
        "type": "perspective",
        "perspective": {
            "yfov": 2.0 * math.atan(height / (2.0 * fy)),
            "aspectRatio": width / height,
            "znear": znear,
        },
    }


def glb_bytes(vertices, faces, normals, camera: dict | None = None, camera_rotation=None,
              name: str = "body") -> bytes:
    """The GLB file of one mesh (vertices and normals already in the file's axes).

    camera: a glTF camera object (see perspective_camera) placed at the origin, or None;
    camera_rotation: its node's quaternion (x, y, z, w), None for glTF's own looking down -Z.
    """
    v = np.ascontiguousarray(vertices, dtype="<f4")
    nrm = np.ascontiguousarray(normals, dtype="<f4")
    f = np.asarray(faces)
    index_type = _UINT16 if len(v) <= 65535 else _UINT32
    idx = np.ascontiguousarray(f.reshape(-1), dtype="<u2" if index_type == _UINT16 else "<u4")

    blobs, views = [], []
    offset = 0
    for data, target in ((v, _ARRAY_BUFFER), (nrm, _ARRAY_BUFFER), (idx, _ELEMENT_ARRAY_BUFFER)):
        raw = data.tobytes()
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(raw), "target": target})
        pad = (-len(raw)) % 4
        blobs.append(raw + b"\0" * pad)
        offset += len(raw) + pad
    binary = b"".join(blobs)

    accessors = [
        {"bufferView": 0, "componentType": _FLOAT, "count": len(v), "type": "VEC3",
         "min": v.min(axis=0).tolist() if len(v) else [0.0] * 3,
         "max": v.max(axis=0).tolist() if len(v) else [0.0] * 3},
        {"bufferView": 1, "componentType": _FLOAT, "count": len(nrm), "type": "VEC3"},
        {"bufferView": 2, "componentType": index_type, "count": int(idx.size), "type": "SCALAR"},
    ]
    nodes = [{"name": name, "mesh": 0}]
    doc = {
        "asset": {"version": "2.0", "generator": "kama"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": nodes,
        "meshes": [{"name": name, "primitives": [{
            "attributes": {"POSITION": 0, "NORMAL": 1}, "indices": 2, "material": 0, "mode": _TRIANGLES}]}],
        "materials": [{"name": "skin", "pbrMetallicRoughness": {
            "baseColorFactor": [0.8, 0.72, 0.66, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.7}}],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(binary)}],
    }
    if camera is not None:
        node = {"name": "camera", "camera": 0}
        if camera_rotation is not None:
            node["rotation"] = [float(c) for c in camera_rotation]
        nodes.append(node)
        doc["scenes"][0]["nodes"].append(1)
        doc["cameras"] = [camera]
    return _pack_glb(doc, binary)



def scene_glb_bytes(meshes, camera: dict | None = None, camera_rotation=None) -> bytes:
    """The GLB file of several meshes in one scene (one node each, no transforms: they share
    the file's axes), e.g. every person of a photo in its camera's space.

    meshes: (name, vertices (V, 3), faces (F, 3), normals (V, 3), colour RGBA or None) per mesh,
    already in the file's axes. camera / camera_rotation: as in `glb_bytes`.
    """
    if not meshes:
        raise ValueError("a scene needs at least one mesh")
    ch = _Chunks()
    nodes, gl_meshes, materials = [], [], []
    for k, (name, vertices, faces, normals, colour) in enumerate(meshes):
        v = np.ascontiguousarray(vertices, dtype="<f4")
        f = np.asarray(faces).reshape(-1)
        wide = len(v) > 65535
        pos = ch.add(v, _FLOAT, "VEC3", _ARRAY_BUFFER, bounds=True)
        nrm = ch.add(np.ascontiguousarray(normals, dtype="<f4"), _FLOAT, "VEC3", _ARRAY_BUFFER)
        ind = ch.add(f.astype("<u4" if wide else "<u2"), _UINT32 if wide else _UINT16, "SCALAR", _ELEMENT_ARRAY_BUFFER)
        materials.append({"name": f"{name} skin", "pbrMetallicRoughness": {
            "baseColorFactor": [float(c) for c in (colour if colour is not None else (0.8, 0.72, 0.66, 1.0))],
            "metallicFactor": 0.0, "roughnessFactor": 0.7}})
        gl_meshes.append({"name": name, "primitives": [{
            "attributes": {"POSITION": pos, "NORMAL": nrm}, "indices": ind, "material": k, "mode": _TRIANGLES}]})
        nodes.append({"name": name, "mesh": k})
    doc = {
        "asset": {"version": "2.0", "generator": "kama"},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(nodes)))}],
        "nodes": nodes,
        "meshes": gl_meshes,
        "materials": materials,
        "accessors": ch.accessors,
        "bufferViews": ch.views,
    }
    if camera is not None:
        node = {"name": "camera", "camera": 0}
        if camera_rotation is not None:
            node["rotation"] = [float(c) for c in camera_rotation]
        nodes.append(node)
        doc["scenes"][0]["nodes"].append(len(nodes) - 1)
        doc["cameras"] = [camera]
    return _pack_glb(doc, ch.binary())


# ---------------------------------------------------------------------------------- skinned
# A skinned GLB reproduces kama's linear blend skinning with glTF's own: per joint,
# jointMatrix = global(node) @ inverseBindMatrix applied to the shaped rest mesh.
#
# kama skins rest vertex v by T_c = [G_c A_c | p_c - G_c A_c h_c] and places the result at
# s x + t in OpenCV camera space; glTF's frame is that with y and z negated (F = diag(1, -1, -1),
# a half turn about x). The rig: a root node W = [s F | F t] (the placement), under it one node
# per bone whose global transform is W [G_c | p_c]. Because kama's rotations are parent-relative
# in world-aligned axes, a node's local rotation is G_p^-1 G_c = R_c (the pose itself) and its
# local translation G_p^-1 (p_c - p_p) = A_p (h_c - h_p) is the same in every pose (h_c - h_0 for
# the root's children on bodies that offset them by the root's rotation alone). The mesh holds
# the rest vertices placed by the first frame, W0 v, and inverseBindMatrix_c = [A_c | -A_c h_c] W0^-1,
# so global_c @ inverseBindMatrix_c = W [G_c A_c | p_c - G_c A_c h_c] W0^-1: kama's skinning,
# placed. glTF allows 4 joints per vertex (one JOINTS_0/WEIGHTS_0 pair, as every reader
# supports): the 4 largest weights are kept and renormalised.

_UBYTE = 5121
_FLIP = np.array([1.0, -1.0, -1.0])
MAX_INFLUENCES = 4


def reduce_weights(weights, indices, n: int = MAX_INFLUENCES) -> tuple[np.ndarray, np.ndarray]:
    """Sparse skin weights (V, I) with their joint indices -> the n largest per vertex, rows
    renormalised to sum to 1 in float32 (the largest weight absorbs the rounding); padding
    slots get weight 0 and joint 0. Returns (weights (V, n) float32, joints (V, n) int)."""
    w = np.asarray(weights, dtype=np.float64)
    j = np.asarray(indices, dtype=np.int64)
    if w.shape[1] < n:
        w = np.pad(w, ((0, 0), (0, n - w.shape[1])))
        j = np.pad(j, ((0, 0), (0, n - j.shape[1])))
    order = np.argsort(-w, axis=1, kind="stable")[:, :n]
    w = np.take_along_axis(w, order, 1)
    j = np.take_along_axis(j, order, 1)
    w = np.where(w > 0, w, 0.0)
    total = w.sum(1, keepdims=True)
    if (total <= 0).any():
        raise ValueError("a vertex has no positive skin weight")
    w32 = (w / total).astype(np.float32)
    w32[:, 0] = np.float32(1.0) - w32[:, 1:].sum(1, dtype=np.float32)
    j = np.where(w32 > 0, j, 0)
    return w32, j


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (x, y, z, w), w >= 0."""
    q = roma.rotmat_to_unitquat(torch.as_tensor(R, dtype=torch.float64)).numpy()
    return q * np.where(q[..., 3:] < 0, -1.0, 1.0)


class _Chunks:
    """The binary chunk and the bufferViews/accessors that index it."""

    def __init__(self):
        self.blobs, self.views, self.accessors, self.offset = [], [], [], 0

    def add(self, array: np.ndarray, component: int, kind: str, target: int | None = None,
            bounds: bool = False) -> int:
        raw = np.ascontiguousarray(array).tobytes()
        view = {"buffer": 0, "byteOffset": self.offset, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        pad = (-len(raw)) % 4
        self.blobs.append(raw + b"\0" * pad)
        self.offset += len(raw) + pad
        acc = {"bufferView": len(self.views) - 1, "componentType": component, "count": int(len(array)), "type": kind}
        if bounds:
            flat = np.asarray(array, dtype=np.float64).reshape(len(array), -1)
            acc["min"], acc["max"] = flat.min(0).tolist(), flat.max(0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def binary(self) -> bytes:
        return b"".join(self.blobs)


def _pack_glb(doc: dict, binary: bytes) -> bytes:
    doc["buffers"] = [{"byteLength": len(binary)}]
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * ((-len(text)) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join([
        struct.pack("<III", _GLB_MAGIC, 2, total),
        struct.pack("<II", len(text), _CHUNK_JSON), text,
        struct.pack("<II", len(binary), _CHUNK_BIN), binary,
    ])


def skin_rig(body, shape) -> dict:
    """The rig of a body at one shape (S,), float64 numpy, in kama's body frame:
    rest (V, 3) shaped rest vertices, h (J, 3) rest joints, A (J, 3, 3) bone alignments,
    offsets (J, 3) the nodes' local translations (offsets[0] = h_0), inverse_bind (J, 4, 4)
    [A_c | -A_c h_c], weights (V, 4) and joints (V, 4) the reduced skin."""
    with torch.no_grad():
        s = torch.as_tensor(shape, dtype=body.dtype, device=body.device).reshape(1, -1)
        coeffs, h, A = body.shape_state(s)
        rest = body.template_vertices + torch.einsum("bc,cvd->bvd", coeffs, body.shape_dirs)
    h = h[0].double().cpu().numpy()
    rest = rest[0].double().cpu().numpy()
    J = len(body.parents)
    A = np.broadcast_to(np.eye(3), (J, 3, 3)).copy() if A is None else A[0].double().cpu().numpy()
    parents = np.array([max(p, 0) for p in body.parents])
    offsets = np.einsum("jab,jb->ja", A[parents], h - h[parents])
    if body.root_offsets_unaligned:
        root_children = parents == 0
        offsets[root_children] = (h - h[0])[root_children]
    offsets[0] = h[0]
    ibm = np.zeros((J, 4, 4))
    ibm[:, :3, :3] = A
    ibm[:, :3, 3] = -np.einsum("jab,jb->ja", A, h)
    ibm[:, 3, 3] = 1.0
    w, j = reduce_weights(body.skin_weights.double().cpu().numpy(), body.skin_indices.cpu().numpy())
    return {"rest": rest, "h": h, "A": A, "offsets": offsets, "inverse_bind": ibm, "weights": w, "joints": j}


def _placement(scale: float, translation: np.ndarray) -> np.ndarray:
    """4x4 W = [s F | F t]: kama body frame -> glTF (OpenGL camera) axes."""
    W = np.eye(4)
    W[:3, :3] = np.diag(_FLIP) * scale
    W[:3, 3] = _FLIP * translation
    return W


def frame_list(fit, frames, what: str = "animation") -> list[int]:
    """The frames of `fit` an animation exports: all (None) or the given indices, checked to be
    in range and increasing (`what` names the animation in the error)."""
    n = len(fit)
    idx = list(range(n)) if frames is None else [int(k) for k in np.asarray(frames).reshape(-1)]
    if not idx:
        raise InputError("no frames to export")
    bad = [k for k in idx if not 0 <= k < n]
    if bad:
        raise InputError(f"frame {bad[0]} out of range for a fit of {n} frame(s)")
    if any(b <= a for a, b in zip(idx, idx[1:])):
        raise InputError(f"{what} frames must be increasing")
    return idx


def _add_skinned_body(ch: "_Chunks", doc: dict, fit, idx: list[int], fps: float, first_node: int, names: tuple,
                      span: tuple[int, int] | None = None) -> list[int]:
    """Append one skinned body to `doc` (nodes, mesh, skin, material; animation samplers and
    channels in doc["_samplers"] / doc["_channels"]): the shape of fit frame idx[0] baked in,
    node poses of that frame, frame k's key at time k / fps. Its nodes start at `first_node`:
    the mesh, the root placement, then one node per bone. Returns the scene's root nodes.

    span: the (first, last) fit frame of the whole animation when it is longer than this body's
    frames: the body is hidden (its root scaled to zero, a STEP channel) at the animation's
    times before its first frame and from one frame after its last, and its nodes' static TRS
    are the animation's at the start (so a body that enters later is hidden in a still view)."""
    mesh_name, root_name = names
    body = fit.body
    pose = fit.pose[idx].detach().double().cpu()
    scale = fit.scale[idx].detach().double().cpu().numpy().reshape(-1)
    trans = fit.translation[idx].detach().double().cpu().numpy().reshape(-1, 3)
    if not (torch.isfinite(pose).all() and np.isfinite(scale).all() and np.isfinite(trans).all()):
        raise ValueError("refusing to export: a selected frame has non-finite parameters (a failed frame?)")
    rig = skin_rig(body, fit.shape[idx[0]].detach())
    quats = _quat_xyzw(roma.rotvec_to_rotmat(pose).numpy())  # (F, J, 4): the nodes' local rotations
    for k in range(1, len(idx)):  # neighbouring keys in one hemisphere: the shortest slerp
        flip = (quats[k] * quats[k - 1]).sum(-1) < 0
        quats[k][flip] *= -1
    J = len(body.parents)
    W0 = _placement(scale[0], trans[0])
    verts = rig["rest"] @ W0[:3, :3].T + W0[:3, 3]
    faces = body.faces.cpu().numpy()
    normals = vertex_normals(verts, faces)
    ibm = rig["inverse_bind"] @ np.linalg.inv(W0)

    pos = ch.add(verts.astype("<f4"), _FLOAT, "VEC3", _ARRAY_BUFFER, bounds=True)
    nrm = ch.add(normals.astype("<f4"), _FLOAT, "VEC3", _ARRAY_BUFFER)
    jdt = "<u1" if J <= 256 else "<u2"
    jnt = ch.add(rig["joints"].astype(jdt), _UBYTE if J <= 256 else _UINT16, "VEC4", _ARRAY_BUFFER)
    wgt = ch.add(rig["weights"].astype("<f4"), _FLOAT, "VEC4", _ARRAY_BUFFER)
    index_type = _UINT16 if len(verts) <= 65535 else _UINT32
    ind = ch.add(faces.reshape(-1).astype("<u2" if index_type == _UINT16 else "<u4"), index_type, "SCALAR",
                 _ELEMENT_ARRAY_BUFFER)
    ibm_acc = ch.add(np.transpose(ibm, (0, 2, 1)).reshape(J, 16).astype("<f4"), _FLOAT, "MAT4")  # column-major

    before = span is not None and span[0] < idx[0]
    after = span is not None and idx[-1] < span[1]
    mesh_node, root_node, bones = first_node, first_node + 1, first_node + 2
    children = [[] for _ in range(J)]
    for c, p in enumerate(body.parents):
        if p >= 0:
            children[p].append(bones + c)
    nodes = doc["nodes"]
    nodes.append({"name": mesh_name, "mesh": len(doc["meshes"]), "skin": len(doc["skins"])})
    nodes.append({"name": root_name, "rotation": [1.0, 0.0, 0.0, 0.0],
                  "scale": [0.0 if before else float(scale[0])] * 3,
                  "translation": (_FLIP * trans[0]).tolist(), "children": [bones]})
    for c, name in enumerate(body.joint_names):
        node = {"name": str(name), "translation": rig["offsets"][c].tolist(), "rotation": quats[0, c].tolist()}
        if children[c]:
            node["children"] = children[c]
        nodes.append(node)
    material = len(doc["materials"])
    doc["meshes"].append({"name": mesh_name, "primitives": [{
        "attributes": {"POSITION": pos, "NORMAL": nrm, "JOINTS_0": jnt, "WEIGHTS_0": wgt},
        "indices": ind, "material": material, "mode": _TRIANGLES}]})
    doc["skins"].append({"name": "skeleton" if mesh_name == "body" else f"{mesh_name} skeleton",
                         "inverseBindMatrices": ibm_acc, "skeleton": root_node,
                         "joints": list(range(bones, bones + J))})
    doc["materials"].append({"name": "skin" if mesh_name == "body" else f"{mesh_name} skin", "pbrMetallicRoughness": {
        "baseColorFactor": [0.8, 0.72, 0.66, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.7}})

    if len(idx) > 1 or before or after:
        samplers, channels = doc["_samplers"], doc["_channels"]
        times = ch.add((np.asarray(idx, dtype=np.float64) / fps).astype("<f4"), _FLOAT, "SCALAR", bounds=True)

        def channel(node: int, path: str, values: np.ndarray, kind: str, at: int = times,
                    interpolation: str = "LINEAR") -> None:
            samplers.append({"input": at, "output": ch.add(values.astype("<f4"), _FLOAT, kind),
                             "interpolation": interpolation})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": path}})

        channel(root_node, "translation", trans * _FLIP, "VEC3")
        scales = np.repeat(scale[:, None], 3, 1)
        if before or after:
            # visibility: zero scale outside the body's own frames, switched without blending
            keys = np.asarray(idx, dtype=np.float64)
            if before:
                keys, scales = np.r_[span[0], keys], np.r_[np.zeros((1, 3)), scales]
            if after:
                keys, scales = np.r_[keys, idx[-1] + 1], np.r_[scales, np.zeros((1, 3))]
            at = ch.add((keys / fps).astype("<f4"), _FLOAT, "SCALAR", bounds=True)
            channel(root_node, "scale", scales, "VEC3", at=at, interpolation="STEP")
        else:
            channel(root_node, "scale", scales, "VEC3")
        for c in range(J):
            channel(bones + c, "rotation", np.ascontiguousarray(quats[:, c]), "VEC4")
    return [mesh_node, root_node]


def _skinned_doc(fit, tracks: list[list[int]], fps: float, camera: dict | None, names) -> bytes:
    if not (fps > 0 and math.isfinite(fps)):
        raise ValueError(f"fps must be positive, got {fps}")
    ch = _Chunks()
    doc = {"asset": {"version": "2.0", "generator": "kama"}, "scene": 0, "scenes": [{"nodes": []}], "nodes": [],
           "meshes": [], "skins": [], "materials": [], "_samplers": [], "_channels": []}
    span = (min(t[0] for t in tracks), max(t[-1] for t in tracks)) if len(tracks) > 1 else None
    for t, idx in enumerate(tracks):
        doc["scenes"][0]["nodes"] += _add_skinned_body(ch, doc, fit, idx, fps, len(doc["nodes"]), names[t], span)
    samplers, channels = doc.pop("_samplers"), doc.pop("_channels")
    if channels:
        doc["animations"] = [{"name": "fit", "samplers": samplers, "channels": channels}]
    if camera is not None:
        doc["nodes"].append({"name": "camera", "camera": 0})
        doc["scenes"][0]["nodes"].append(len(doc["nodes"]) - 1)
        doc["cameras"] = [camera]
    doc["accessors"], doc["bufferViews"] = ch.accessors, ch.views
    return _pack_glb(doc, ch.binary())


def skinned_glb_bytes(fit, frames=None, fps: float = 30.0, camera: dict | None = None) -> bytes:
    """The skinned GLB of a fit (see the section comment): the first selected frame's shape baked
    in, node poses of the first selected frame, and with more than one frame an animation with
    one rotation channel per bone and the root's translation and scale, frame k's key at time
    k / fps (k: the frame's index in the fit, so skipped frames leave a gap)."""
    return _skinned_doc(fit, [frame_list(fit, frames)], fps, camera, [("body", "root")])


def skinned_tracks_glb_bytes(fit, tracks, fps: float = 30.0, camera: dict | None = None) -> bytes:
    """One GLB with one skinned body per track, e.g. the people a video's tracks follow.

    tracks: a sequence of increasing fit-frame lists, one per body. Track t's body has the shape
    of its own first frame and its own skin, root ("root{t}") and bone nodes (named as the body's
    joints), animated over its own frames at times k / fps, all in one animation; with several
    tracks each body is hidden (root scaled to zero) outside its first to last frame, so a
    viewer plays each person only while they are tracked. One track gives the same file as
    `skinned_glb_bytes`.
    """
    lists = [frame_list(fit, t) for t in tracks]
    if not lists:
        raise ValueError("no tracks to export")
    if len(lists) == 1:
        return _skinned_doc(fit, lists, fps, camera, [("body", "root")])
    return _skinned_doc(fit, lists, fps, camera, [(f"body{t}", f"root{t}") for t in range(len(lists))])


def _camera_of(fit) -> dict | None:
    cam = fit.camera
    return perspective_camera(cam.fy, cam.width, cam.height) if cam is not None and cam.height is not None \
        and cam.width is not None else None


def save_skinned_glb(path, fit, frames=None, fps: float = 30.0):
    """Write a fit as one skinned (and, for several frames, animated) GLB in glTF's axes, with
    the fit's camera when it has the image size; see `skinned_glb_bytes`. Written atomically."""
    path = pathlib.Path(path)
    data = skinned_glb_bytes(fit, frames=frames, fps=fps, camera=_camera_of(fit))
    with atomic_path(path) as tmp:
        pathlib.Path(tmp).write_bytes(data)
    return path


def save_skinned_tracks_glb(path, fit, tracks, fps: float = 30.0):
    """Write one skinned, animated body per track into one GLB (see `skinned_tracks_glb_bytes`),
    with the fit's camera when it has the image size. Written atomically."""
    path = pathlib.Path(path)
    data = skinned_tracks_glb_bytes(fit, tracks, fps=fps, camera=_camera_of(fit))
    with atomic_path(path) as tmp:
        pathlib.Path(tmp).write_bytes(data)
    return path
