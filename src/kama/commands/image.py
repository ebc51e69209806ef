"""`kama image photo.jpg -o out/`: one photo -> camera-space mesh, parameters, pictures.

Writes mesh.obj, mesh.glb (camera coordinates, metres, with vertex normals; axes per --frame,
default gl: y up, z toward the viewer; mesh.glb also holds the photo's perspective camera, so a
glTF viewer opens on the photo's view), params.json (the fit in the "kama-fit"
format of docs/params-format.md: parameters, the camera, and under "meta" the intrinsics'
source, the image, the keypoint correction, timings, notes and alignment metrics),
keypoints.json (kama26, with 2D and camera; the project's keypoint file format), overlay.png,
side.png, keypoints.png and manifest.json. Everything is computed and written into a temporary
folder first and moved into place only when all of it succeeded (kama.io.staging), so an error
leaves the output folder as it was. Bad input (missing, empty, corrupt or huge file, no person)
is a one-line error and exit code 2 (kama.cli).
"""

from __future__ import annotations

import pathlib

import numpy as np

from kama.commands import args as A
from kama.image_pipeline import alignment_metrics, fit_image, render_views
from kama.io import CameraIntrinsics, KeypointData, save_keypoints, save_mesh
from kama.io.params import fit_twist
from kama.io.staging import check_output_folder, staged_folder

OUTPUT_FILES = ("mesh.obj", "mesh.glb", "params.json", "keypoints.json", "overlay.png", "side.png", "keypoints.png",
                "manifest.json")


def add_parser(sub):
    p = sub.add_parser("image", help="fit a body mesh to the person in a photo (BlazePose + KAMA)")
    p.add_argument("image", help="photo (JPEG, PNG, ...)")
    A.add_out(p, "out/image")
    p.add_argument("--focal", type=float, default=None, help="focal length in pixels (fx = fy)")
    for k, what in (("fx", "focal length x"), ("fy", "focal length y"), ("cx", "principal point x"),
                    ("cy", "principal point y")):
        p.add_argument(f"--{k}", type=float, default=None, help=f"{what} in pixels")
    A.add_refine(p)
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
                  frame: str = "gl") -> None:
    """Write all output files of a fit into `folder` (which must exist); frame: the meshes' axes."""

    fit = result.fit
    K = result.intrinsics
    verts = fit.vertices()[0]
    fit.camera = CameraIntrinsics(K.fx, K.fy, K.cx, K.cy, K.width, K.height)
    save_mesh(folder / "mesh.obj", verts, fit.body.faces, frame=frame)
    save_mesh(folder / "mesh.glb", verts, fit.body.faces, frame=frame, camera=fit.camera)
    fit.frame_ids = [pathlib.Path(result.path).name]
    fit.twist = fit_twist(fit) or fit_twist(result.articulated)
    meta = {
        "intrinsics_source": result.intrinsics_source,
        "image": str(result.path),
        "keypoint_correction": "learned (kama.detect.correction)" if result.corrected else "none",
        "timings_ms": {k: round(v, 1) for k, v in result.timings_ms.items()},
        "notes": list(result.notes),
    }
    if metrics is not None:
        meta["alignment"] = metrics
    fit.save(folder / "params.json", meta=meta)
    data = KeypointData(
        keypoints=np.asarray(result.keypoints3d)[None],
        confidence=np.where(np.isfinite(result.keypoints3d).all(-1), result.confidence, 0.0)[None],
        keypoint_set="kama26",
        keypoints2d=np.asarray(result.keypoints2d)[None],
        camera=CameraIntrinsics(K.fx, K.fy, K.cx, K.cy, K.width, K.height),
        frame_ids=[pathlib.Path(result.path).name],
        metadata={"source": "BlazePose GHUM 3D via kama image", "image": str(result.path),
                  "intrinsics_source": result.intrinsics_source},
    )
    save_keypoints(folder / "keypoints.json", data)
    _png(folder / "overlay.png", views["overlay"])
    _png(folder / "side.png", views["side"])
    _png(folder / "keypoints.png", views["keypoints"])


def run(args) -> int:

    out = check_output_folder(args.out)
    camera = {k: getattr(args, k) for k in ("fx", "fy", "cx", "cy") if getattr(args, k) is not None}
    result = fit_image(
        args.image, focal=args.focal, camera=camera or None, refine=args.refine,
        iterations=args.iterations, body=args.body, device=args.device, model_path=args.model_path,
        correction=None if args.no_correction else "default",
    )
    views = render_views(result)
    metrics = alignment_metrics(result, mask=views["mask"])
    with staged_folder(out, command="kama image") as tmp:
        write_outputs(result, views, tmp, metrics, frame=args.frame)
        A.write_html(args, tmp, fits={"articulation": result.articulated}, body=result.fit.body)
    K = result.intrinsics
    t = result.timings_ms
    total = sum(t.values())
    print(f"fitted {result.fit.body.name} to {args.image} ({K.width}x{K.height}, f = {K.fx:.0f} px from "
          f"{result.intrinsics_source}); body at {float(result.fit.translation[0, 2]):.2f} m depth")
    print("time: " + ", ".join(f"{k} {v:.0f} ms" for k, v in t.items()) + f" (total {total:.0f} ms)")
    for note in result.notes:
        print(f"note: {note}")
    if args.report:
        m = metrics
        print(f"reprojection of the mesh's keypoints vs the detected 2D keypoints ({m['confident_keypoints']} "
              f"keypoints with confidence >= 0.5): mean {m['reprojection_px_mean']:.1f} px, "
              f"median {m['reprojection_px_median']:.1f} px (articulation alone: mean "
              f"{m['articulated_reprojection_px_mean']:.1f} px)")
        iou = m["silhouette_iou"]
        print("silhouette IoU (mesh vs MediaPipe segmentation > 0.5): " + ("n/a" if iou is None else f"{iou:.3f}"))
    print(f"wrote {', '.join(OUTPUT_FILES)} to {out}")
    return 0
