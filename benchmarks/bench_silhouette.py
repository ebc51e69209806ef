"""The silhouette stage (kama.refine.silhouette) on real photos: IoU, reprojection, body size, time.

    .venv/bin/python benchmarks/bench_silhouette.py [--configs default,pose+translation,...]
        [--overlays DIR]

Per photo (messi5 through fit_image; basketball1/2, messi5, darknet's person.jpg when
installed, messi5 beside its mirror image and messi5 cut at the waist through fit_people) the
keypoint fit runs once (silhouette off); then each configuration of the stage runs from that fit
with the same targets. Per person: silhouette IoU against MediaPipe's mask (> 0.5) of the
rendered mesh, reprojection mean / median (px, keypoints with confidence >= 0.5), the rest
mesh's volume at the fitted shape and scale (litres) and its waist width (m, the rest mesh's
left-right extent in a band around the hips' height), and the stage's milliseconds per person.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from bench_image import MESSI, _people_photos  # noqa: E402
from common import machine  # noqa: E402

CONFIGS = {
    "default": {},
    "+ scale": {"free": ("pose", "translation", "scale")},
    "+ scale + shape": {"free": ("pose", "translation", "scale", "shape")},
    "inside only": {"weights": {"coverage": 0.0}},
    "coverage 1": {"weights": {"coverage": 1.0}},
    "8 it": {"steps": 8},
}


def body_size(fit, i):
    """(rest volume litres, waist width metres) of person i's shape and scale."""
    import trimesh

    b = fit.body
    with torch.no_grad():
        v = b(shape=fit.shape[i:i + 1], scale=fit.scale[i:i + 1]).vertices[0].double().cpu().numpy()
        kp = b(shape=fit.shape[i:i + 1], scale=fit.scale[i:i + 1], vertices=False).keypoints[0].double().cpu().numpy()
    vol = trimesh.Trimesh(v, np.asarray(b.faces.cpu()), process=False).volume * 1000
    names = b.keypoint_names("kama26")
    hips = kp[[names.index(n) for n in names if "hip" in n]]
    y = hips[:, 1].mean()
    band = np.abs(v[:, 1] - y) < 0.02
    # the torso only: within the hips' half-width x 2 of the body's centre line
    centre = hips[:, 0].mean()
    half = np.abs(hips[:, 0] - centre).max() * 2.0
    sel = band & (np.abs(v[:, 0] - centre) < half)
    return vol, float(np.ptp(v[sel, 0])) if sel.any() else float("nan")


def evaluate(results, fit, masks_fn):
    from kama.image_pipeline import alignment_metrics, slice_fit

    rows = []
    for i, r in enumerate(results):
        ri = dataclasses.replace(r, fit=slice_fit(fit, i))
        m = alignment_metrics(ri, mask=masks_fn(ri))
        vol, waist = body_size(fit, i)
        rows.append((m["silhouette_iou"], m["reprojection_px_mean"], m["reprojection_px_median"], vol, waist))
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated names of CONFIGS")
    ap.add_argument("--overlays", default=None, help="write before/after overlays into this folder")
    args = ap.parse_args()
    from PIL import Image

    from kama.camera import project
    from kama.image_pipeline import fit_image, fit_people, render_scene, render_views, slice_fit
    from kama.render import render_mask
    from kama.refine.silhouette import SilhouetteWeights, person_targets, refine_silhouette

    print(machine())
    configs = [c for c in args.configs.split(",") if c]
    with tempfile.TemporaryDirectory() as d:
        photos = {"messi5 (fit_image)": MESSI}
        photos.update(_people_photos(d))
        fit_people(MESSI, iterations=2, silhouette=False)  # warm-up
        print("\n| photo | person | config | IoU | reprojection mean / median px | rest volume L | waist m "
              "| ms per person |")
        print("|---|---|---|---|---|---|---|---|")
        for name, path in photos.items():
            if name.startswith("messi5 (fit_image)"):
                r = fit_image(path, silhouette=False)
                results, fit, masks = [r], r.fit, [r.detection.mask]
            else:
                scene = fit_people(path, silhouette=False)
                results, fit, masks = scene.people, scene.fit, [p.detection.mask for p in scene.people]
            K = results[0].intrinsics
            faces = fit.body.faces

            def mask_of(res):
                return render_mask(res.fit.vertices()[0].detach().cpu().numpy(), faces, K)

            P3 = np.stack([r.keypoints3d for r in results])
            X = torch.as_tensor(np.nan_to_num(P3), dtype=fit.body.dtype)
            c = torch.as_tensor(np.where(np.isfinite(P3).all(-1), np.stack([r.confidence for r in results]), 0.0),
                                dtype=fit.body.dtype)
            u = torch.as_tensor(np.nan_to_num(np.stack([r.keypoints2d for r in results])), dtype=fit.body.dtype)
            t0 = time.perf_counter()
            with torch.no_grad():
                uv = project(fit.vertices().detach().double(), K).numpy()
            targets = person_targets(masks, list(uv), fit.translation[:, 2].tolist())
            t_targets = (time.perf_counter() - t0) * 1000
            base = evaluate(results, fit, mask_of)
            for i, row in enumerate(base):
                print(f"| {name} | {i} | off | {row[0]:.3f} | {row[1]:.2f} / {row[2]:.2f} | {row[3]:.1f} "
                      f"| {row[4]:.3f} | - |")
            fits = {}
            for cfg in configs:
                spec = dict(CONFIGS[cfg])
                w = SilhouetteWeights(**spec.pop("weights", {}))
                torch.set_num_threads(1)
                t0, c0 = time.perf_counter(), time.process_time()
                new = refine_silhouette(fit, X, c, u, K, targets, weights=w, **spec)
                ms = ((time.perf_counter() - t0) * 1000 + t_targets) / len(results)
                cpu = (time.process_time() - c0) * 1000 / len(results)
                fits[cfg] = new
                for i, row in enumerate(evaluate(results, new, mask_of)):
                    b = base[i]
                    print(f"| {name} | {i} | {cfg} | {row[0]:.3f} ({row[0] - b[0]:+.3f}) | {row[1]:.2f} / {row[2]:.2f} "
                          f"| {row[3]:.1f} ({100 * (row[3] / b[3] - 1):+.1f} %) | {row[4]:.3f} ({row[4] - b[4]:+.3f}) "
                          f"| {ms:.0f} ({cpu:.0f} CPU) |")
            if args.overlays:
                out = pathlib.Path(args.overlays)
                out.mkdir(parents=True, exist_ok=True)
                stem = name.split(" (")[0].replace(" ", "_").replace("+", "_").rsplit(".", 1)[0]
                pics = []
                for label, f in [("off", fit)] + list(fits.items())[:1]:
                    if len(results) == 1:
                        pics.append(render_views(dataclasses.replace(results[0], fit=f), parts=("overlay",))["overlay"])
                    else:
                        sc = dataclasses.replace(scene, fit=f, people=[dataclasses.replace(r, fit=slice_fit(f, i))
                                                                       for i, r in enumerate(results)])
                        pics.append(render_scene(sc)["overlay"])
                seg = np.zeros(results[0].image.shape[:2], bool)
                for m in masks:
                    if m is not None:
                        seg |= m > 0.5
                tint = results[0].image.copy()
                tint[seg] = (0.5 * tint[seg] + [0, 0, 127]).astype(np.uint8)
                Image.fromarray(np.concatenate([tint] + pics, 1)).save(out / f"{stem}_silhouette.png")


if __name__ == "__main__":
    main()
