"""`kama image photo.jpg -o out/`: every person in a photo -> camera-space meshes, parameters, pictures.

Finds every person (kama.detect.people: BlazePose's person detector, the landmark model on each
person's crop), refuses bodies fused from two people, and fits the others together in the
photo's camera space (kama.image_pipeline.fit_people). People are numbered by size, largest
first (person0 is the most prominent); `--max-people N` fits the N largest, `--person I` only
person I of that order.

Writes, per person I (file names prefixed `personI_`): mesh.obj, mesh.glb (camera coordinates,
metres, with vertex normals; axes per --frame, default gl: y up, z toward the viewer; with the
photo's perspective camera), params.json (the fit in the "kama-fit" format of
docs/params-format.md; under "meta" the intrinsics' source, the image, the keypoint correction,
timings, notes, the keypoints not seen and the alignment metrics), keypoints.json (kama26 with
2D and camera) and side.png; for the photo: scene.glb (every person and the photo's camera in
one file), overlay.png (everyone over the photo, nearer people drawn over farther ones, parts
not seen in grey), keypoints.png, scene.json (people found, fitted and refused with reasons,
per-person alignment) and manifest.json. Everything is computed and written into a temporary
folder first and moved into place only when all of it succeeded (kama.io.staging), so an error
leaves the output folder as it was. Bad input (missing, empty, corrupt or huge file, nobody in
the photo, --person out of range) is a one-line error and exit code 2 (kama.cli).
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from kama.commands import args as A
from kama.image_pipeline import (
    PERSON_COLOURS,
    SILHOUETTE_DEFAULT,
    alignment_metrics,
    fit_people,
    render_scene,
    render_views,
)
from kama.io import CameraIntrinsics, KeypointData, save_keypoints, save_mesh
from kama.io.atomic import atomic_path
from kama.io.gltf import _CV_CAMERA_ROTATION, perspective_camera, scene_glb_bytes, vertex_normals
from kama.io.mesh import to_frame
from kama.io.params import fit_twist
from kama.io.staging import check_output_folder, staged_folder

PERSON_FILES = ("mesh.obj", "mesh.glb", "params.json", "keypoints.json", "side.png")
SCENE_FILES = ("scene.glb", "scene.json", "overlay.png", "keypoints.png", "manifest.json")


def output_files(people: int) -> list[str]:
    """The files a run with this many fitted people writes."""
    return [f"person{i}_{n}" for i in range(people) for n in PERSON_FILES] + list(SCENE_FILES)


def add_parser(sub):
    p = sub.add_parser("image", help="fit a body mesh to every person in a photo (BlazePose + KAMA)")
    p.add_argument("image", help="photo (JPEG, PNG, ...)")
    A.add_out(p, "out/image")
    p.add_argument("--focal", type=float, default=None, help="focal length in pixels (fx = fy)")
    for k, what in (("fx", "focal length x"), ("fy", "focal length y"), ("cx", "principal point x"),
                    ("cy", "principal point y")):
        p.add_argument(f"--{k}", type=float, default=None, help=f"{what} in pixels")
    p.add_argument("--max-people", type=A.positive_int, default=None,
                   help="fit at most this many people, the largest first (default: everyone found)")
    p.add_argument("--person", type=A.non_negative_int, default=None,
                   help="fit only this person: index in the largest-first order (0 = the most prominent)")
    A.add_refine(p)
    p.add_argument("--silhouette", action=argparse.BooleanOptionalAction, default=None,
                   help="after the refinement, also fit the mesh's outline to MediaPipe's person segmentation "
                        f"(pose and placement; default: {'on' if SILHOUETTE_DEFAULT else 'off'})")
    A.add_robust(p)
    p.add_argument("--no-hands", action="store_true",
                   help="fit kama26 only (the hands stay at rest) instead of kama26+hands")
    p.add_argument("--no-correction", action="store_true",
                   help="copy BlazePose landmarks onto kama26 without the learned correction")
    p.add_argument("--body", default="anny", help="body model (see `kama bodies`)")
    p.add_argument("--model-path", default=None, help="model file for SMPL-family bodies")
    A.add_device(p)
    A.add_frame(p)
    p.add_argument("--report", action="store_true", help="print alignment metrics (reprojection px, silhouette IoU)")
    A.add_html(p)
    p.set_defaults(func=run)


def _png(path: pathlib.Path, array: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(array).save(path)


def write_outputs(result, views: dict, folder: pathlib.Path, metrics: dict | None = None,
                  frame: str = "gl", prefix: str = "") -> None:
    """Write one person's files into `folder` (which must exist), names prefixed by `prefix`;
    views: render_views' pictures ("side" is written; "overlay" and "keypoints" too when given
    without a prefix, the one-person layout); frame: the meshes' axes."""

    fit = result.fit
    K = result.intrinsics
    verts = fit.vertices()[0]
    fit.camera = CameraIntrinsics(K.fx, K.fy, K.cx, K.cy, K.width, K.height)
    save_mesh(folder / f"{prefix}mesh.obj", verts, fit.body.faces, frame=frame)
    save_mesh(folder / f"{prefix}mesh.glb", verts, fit.body.faces, frame=frame, camera=fit.camera)
    fit.frame_ids = [pathlib.Path(result.path).name]
    fit.twist = fit_twist(fit) or fit_twist(result.articulated)
    meta = {
        "intrinsics_source": result.intrinsics_source,
        "image": str(result.path),
        "keypoint_correction": "learned (kama.detect.correction)" if result.corrected else "none",
        "timings_ms": {k: round(v, 1) for k, v in result.timings_ms.items()},
        "notes": list(result.notes),
        "not_seen": dict(result.unseen),
    }
    if metrics is not None:
        meta["alignment"] = metrics
    fit.save(folder / f"{prefix}params.json", meta=meta)
    data = KeypointData(
        keypoints=np.asarray(result.keypoints3d)[None],
        confidence=np.where(np.isfinite(result.keypoints3d).all(-1), result.confidence, 0.0)[None],
        keypoint_set=result.articulated.keypoint_set,
        keypoints2d=np.asarray(result.keypoints2d)[None],
        camera=CameraIntrinsics(K.fx, K.fy, K.cx, K.cy, K.width, K.height),
        frame_ids=[pathlib.Path(result.path).name],
        metadata={"source": "BlazePose GHUM 3D via kama image", "image": str(result.path),
                  "intrinsics_source": result.intrinsics_source},
    )
    save_keypoints(folder / f"{prefix}keypoints.json", data)
    _png(folder / f"{prefix}side.png", views["side"])
    if not prefix:
        for name in ("overlay", "keypoints"):
            if name in views:
                _png(folder / f"{name}.png", views[name])


def scene_glb(scene, path: pathlib.Path, frame: str = "gl") -> None:
    """Every person's mesh and the photo's camera in one GLB (the file's axes per `frame`)."""
    meshes = []
    for i, r in enumerate(scene.people):
        v = to_frame(r.fit.vertices()[0].detach().cpu().double().numpy(), frame)
        f = np.asarray(r.fit.body.faces.cpu())
        colour = (*PERSON_COLOURS[i % len(PERSON_COLOURS)], 1.0)
        meshes.append((f"person{i}", v, f, vertex_normals(v, f), colour))
    K = scene.intrinsics
    data = scene_glb_bytes(meshes, camera=perspective_camera(K.fy, K.width, K.height),
                           camera_rotation=None if frame == "gl" else _CV_CAMERA_ROTATION)
    with atomic_path(path) as tmp:
        pathlib.Path(tmp).write_bytes(data)


def run(args) -> int:

    out = check_output_folder(args.out)
    camera = {k: getattr(args, k) for k in ("fx", "fy", "cx", "cy") if getattr(args, k) is not None}
    scene = fit_people(
        args.image, focal=args.focal, camera=camera or None, refine=args.refine,
        iterations=args.iterations, body=args.body, device=args.device, model_path=args.model_path,
        correction=None if args.no_correction else "default", max_people=args.max_people, person=args.person,
        silhouette=args.silhouette,
        robust=args.robust,
        hands=not args.no_hands,
    )
    pictures = render_scene(scene)
    metrics = [alignment_metrics(r, mask=pictures["masks"][i]) for i, r in enumerate(scene.people)]
    with staged_folder(out, command="kama image") as tmp:
        for i, r in enumerate(scene.people):
            side = render_views(r, parts=("side",))
            write_outputs(r, side, tmp, metrics[i], frame=args.frame, prefix=f"person{i}_")
        scene_glb(scene, tmp / "scene.glb", frame=args.frame)
        _png(tmp / "overlay.png", pictures["overlay"])
        _png(tmp / "keypoints.png", pictures["keypoints"])
        summary = {
            "image": str(scene.path),
            "intrinsics_source": scene.intrinsics_source,
            "found": scene.found,
            "fitted": len(scene.people),
            "people": [{"index": i, "box": [round(float(v), 1) for v in r.detection.box],
                        "detector_score": round(float(r.detection.score), 3),
                        "depth_m": round(float(r.fit.translation[0, 2]), 3), "not_seen": dict(r.unseen),
                        "notes": list(r.notes), "alignment": metrics[i]} for i, r in enumerate(scene.people)],
            "refused": [{"box": [round(float(v), 1) for v in box], "reason": why} for box, why in scene.refused],
            "depth_order_far_to_near": scene.depth_order(),
            "notes": list(scene.notes),
            "timings_ms": {k: round(v, 1) for k, v in scene.timings_ms.items()},
        }
        (tmp / "scene.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
        # the articulation layer rides along in memory when there is one person (the files hold the refined fit)
        extra = {"articulation": scene.people[0].articulated} if len(scene.people) == 1 else None
        A.write_html(args, tmp, fits=extra, body=scene.people[0].fit.body if scene.people else None)
    K = scene.intrinsics
    t = scene.timings_ms
    total = sum(t.values())
    print(f"fitted {len(scene.people)} of {scene.found} people found in {args.image} ({K.width}x{K.height}, "
          f"f = {K.fx:.0f} px from {scene.intrinsics_source})")
    print("time: " + ", ".join(f"{k} {v:.0f} ms" for k, v in t.items()) + f" (total {total:.0f} ms)")
    for note in scene.notes:
        print(f"note: {note}")
    for i, r in enumerate(scene.people):
        box = ", ".join(f"{v:.0f}" for v in r.detection.box)
        print(f"person{i}: box ({box}), body at {float(r.fit.translation[0, 2]):.2f} m depth")
        for note in r.notes:
            print(f"  note: {note}")
        if args.report:
            m = metrics[i]
            mean = m["reprojection_px_mean"]
            if mean is None:
                print("  reprojection: no keypoint with confidence >= 0.5")
            else:
                print(f"  reprojection of the mesh's keypoints vs the detected 2D keypoints ({m['confident_keypoints']} "
                      f"keypoints with confidence >= 0.5): mean {mean:.1f} px, median {m['reprojection_px_median']:.1f} "
                      f"px (articulation alone: mean {m['articulated_reprojection_px_mean']:.1f} px)")
            iou = m["silhouette_iou"]
            print("  silhouette IoU (mesh vs MediaPipe segmentation > 0.5): " + ("n/a" if iou is None else f"{iou:.3f}"))
    print(f"wrote {len(output_files(len(scene.people)))} files to {out} (person0_* ... person{len(scene.people) - 1}_*, "
          "scene.glb, overlay.png)")
    return 0
