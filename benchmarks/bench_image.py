"""`kama image` end to end on one photo: per-stage times, alignment, refinement threads.

    .venv/bin/python benchmarks/bench_image.py [photo] [--repeats 5] [--skip-throughput]
        [--alignment] [--refine-threads 1,2]

1. Throughput (default on): the library path the CLI runs (fit_image, render_views,
   alignment_metrics, write_outputs into a temporary folder) after one warm-up run (graph and
   cache start-up are reported separately), with and without the 100-iteration refinement;
   median milliseconds per stage.
2. --alignment: reprojection error and silhouette IoU of the articulation alone and refined
   for --steps (default 30 and 100), with the learned BlazePose -> kama26 correction and
   without it (the plain landmark mapping; the 2D targets are then the plain ones too).
3. --refine-threads: milliseconds per refinement step (100 steps) with torch on each of the
   given thread counts (fit_image's `threads`).
4. --people: every-person throughput (fit_people + render_scene, 100-iteration refinement
   batched over the people) on the multi-person photos (basketball1/2, messi5, darknet's
   person.jpg when installed, two photos side by side, messi5 cropped at the waist): people
   found, milliseconds per photo and per person, per-person reprojection and IoU; with
   --overlays DIR the overlays are written there to look at.
5. --detectors: how reliably each way of finding everyone counts the people on photos with a
   known head count (the real photos, compositions of them, crops at the waist) and how many
   "people" it finds on OpenCV's sample photos without anyone (colour and greyscale):
   MediaPipe's legacy graph (one person), the legacy graph repeated with each found person
   painted over, the detector + per-person landmark graph on the whole photo only, and with
   one or two levels of tiles (kama.detect.people), and the legacy graph on each detector crop.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import machine  # noqa: E402

MESSI = "/usr/share/doc/opencv-doc/examples/data/messi5.jpg"


def one(photo, refine, iterations):
    from kama.commands.image import write_outputs
    from kama.image_pipeline import alignment_metrics, fit_image, render_views

    t0 = time.perf_counter()
    r = fit_image(photo, refine=refine, iterations=iterations)
    views = render_views(r)
    m = alignment_metrics(r, views["mask"])
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        write_outputs(r, views, pathlib.Path(d), m)
    t = dict(r.timings_ms)
    t["write"] = (time.perf_counter() - t1) * 1000
    t["total"] = (time.perf_counter() - t0) * 1000
    return t, m


def alignment_table(photo, steps):
    from kama.image_pipeline import alignment_metrics, fit_image

    print("\n| fit | reprojection mean / median (px) | keypoints | silhouette IoU |")
    print("|---|---|---|---|")
    for correction, label in (("default", ""), (None, "no correction, ")):
        for its in (0, *steps):
            r = fit_image(photo, refine=its > 0, iterations=its, correction=correction)
            m = alignment_metrics(r)
            fit = f"refined, {its} steps" if its else "articulation only"
            print(f"| {label}{fit} | {m['reprojection_px_mean']:.2f} / {m['reprojection_px_median']:.2f} "
                  f"| {m['confident_keypoints']} | {m['silhouette_iou']:.3f} |")


def refine_threads(photo, threads, iterations=100):
    from kama.image_pipeline import fit_image

    fit_image(photo, refine=True, iterations=5)  # warm-up
    print(f"\n| torch threads | ms per refinement step ({iterations} steps) |")
    print("|---|---|")
    for n in threads:
        r = fit_image(photo, refine=True, iterations=iterations, threads=n)
        print(f"| {n} | {r.timings_ms['refine'] / iterations:.1f} |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("photo", nargs="?", default=MESSI)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--alignment", action="store_true", help="print the alignment table")
    ap.add_argument("--steps", default="30,100", help="refinement steps for the alignment table")
    ap.add_argument("--people", action="store_true", help="every-person throughput on the multi-person photos")
    ap.add_argument("--detectors", action="store_true", help="people-count reliability of the detection methods")
    ap.add_argument("--overlays", default=None, help="with --people: write each photo's overlay into this folder")
    ap.add_argument("--refine-threads", default="", help="comma-separated torch thread counts to time the refinement on")
    args = ap.parse_args()
    print(machine())
    if not args.skip_throughput:
        throughput(args.photo, args.repeats)
    if args.alignment:
        alignment_table(args.photo, [int(s) for s in args.steps.split(",")])
    if args.refine_threads:
        refine_threads(args.photo, [int(n) for n in args.refine_threads.split(",")])
    if args.people:
        people_throughput(args.repeats, args.overlays)
    if args.detectors:
        detector_table()


def _counted_photos():
    from PIL import Image

    data = pathlib.Path("/usr/share/doc/opencv-doc/examples/data")
    rgb = {n: np.asarray(Image.open(data / n).convert("RGB")) for n in ("basketball1.png", "basketball2.png", "messi5.jpg")}
    b1, b2, me = rgb["basketball1.png"], rgb["basketball2.png"], rgb["messi5.jpg"]

    def side(a, b):
        H = max(len(a), len(b))
        out = np.full((H, a.shape[1] + b.shape[1], 3), 128, np.uint8)
        out[:len(a), :a.shape[1]] = a
        out[:len(b), a.shape[1]:] = b
        return out

    photos = {"basketball1": (b1, 2), "basketball2": (b2, 2), "messi5": (me, 1),
              "messi5 + mirrored": (side(me, me[:, ::-1]), 2), "basketball1 + messi5": (side(b1, me), 3),
              "basketball1 + basketball2": (side(b1, b2), 4), "basketball1 waist crop": (b1[:300], 2),
              "messi5 waist crop": (me[:215], 1)}
    person = pathlib.Path("/usr/share/darknet/data/person.jpg")
    if person.exists():
        photos["darknet person.jpg (and a dog, a horse)"] = (np.asarray(Image.open(person).convert("RGB")), 1)
    return {k: (np.ascontiguousarray(a), n) for k, (a, n) in photos.items()}


def _nobody_photos():
    from PIL import Image

    data = pathlib.Path("/usr/share/doc/opencv-doc/examples/data")
    people = {"messi5.jpg", "basketball1.png", "basketball2.png"}
    out = []
    for f in sorted(list(data.glob("*.jpg")) + list(data.glob("*.png"))):
        if f.name in people or f.name.startswith(("left", "right")):  # calibration shots: a person holds the board
            continue
        im = Image.open(f)
        if im.width * im.height > 4e6 or min(im.size) < 32:
            continue
        out.append(np.ascontiguousarray(np.asarray(im.convert("RGB"))))
    return out


def _legacy_repeated(rgb, most=8):
    from kama.detect import detect

    img = rgb.copy()
    n = 0
    for _ in range(most):
        d = detect(img, segmentation=False)
        if d is None:
            break
        n += 1
        lo, hi = d.landmarks2d.min(0), d.landmarks2d.max(0)
        pad = 0.1 * (hi - lo)
        x0, y0 = np.clip(np.floor(lo - pad), 0, None).astype(int)
        x1, y1 = np.ceil(hi + pad).astype(int)
        img[y0:y1, x0:x1] = img.reshape(-1, 3).mean(0).astype(np.uint8)
    return n


def _legacy_on_crops(rgb):
    from kama.detect import detect
    from kama.detect import people as P

    H, W = rgb.shape[:2]
    grey = P._is_grey(rgb)
    cands = P.suppress(P._candidates(rgb, P._GREY_THRESHOLDS[0] if grey else P._THRESHOLDS[0], 1))
    found = []
    for score, box, kp, _, _ in cands:
        side = P.roi_side(kp)
        if side < P.MIN_PERSON_PX:
            continue
        c = kp[0]
        x0, y0 = np.clip(np.floor(c - side / 2), 0, [W, H]).astype(int)
        x1, y1 = np.clip(np.ceil(c + side / 2), 0, [W, H]).astype(int)
        d = detect(np.ascontiguousarray(rgb[y0:y1, x0:x1]), segmentation=False)
        if d is None:
            continue
        lm = d.landmarks2d + [x0, y0]
        found.append(P.Person(landmarks3d=d.landmarks3d, landmarks2d=lm, visibility=d.visibility, mask=None,
                              image_size=(W, H), score=score, box=(*lm.min(0), *lm.max(0))))
    return len(P._merge_duplicates(found))


def detector_table():
    from kama.detect.people import detect_people

    methods = {
        "legacy graph (one person)": lambda a: int(__import__("kama.detect", fromlist=["detect"]).detect(
            a, segmentation=False) is not None),
        "legacy graph, found people painted over, repeated": _legacy_repeated,
        "detector + landmark graph per person, whole photo only": lambda a: len(detect_people(a, segmentation=False, levels=0)),
        "... + tiles of the short side (default)": lambda a: len(detect_people(a, segmentation=False, levels=1)),
        "... + tiles of half of it too": lambda a: len(detect_people(a, segmentation=False, levels=2)),
        "legacy graph on each detector crop": _legacy_on_crops,
    }
    counted = _counted_photos()
    nobody = _nobody_photos()
    grey = [np.repeat(np.asarray(a.mean(-1), np.uint8)[..., None], 3, -1) for a in nobody]
    names = list(counted)
    print("\n| method | " + " | ".join(f"{k} ({n})" for k, (_, n) in counted.items())
          + f" | exact counts | people found | false people on {len(nobody)} photos without anyone (colour / grey) | ms per photo |")
    print("|---|" + "---|" * (len(names) + 4))
    total = sum(n for _, n in counted.values())
    for label, fn in methods.items():
        t0 = time.perf_counter()
        got = [fn(counted[k][0]) for k in names]
        ms = (time.perf_counter() - t0) * 1000 / len(names)
        fp_c = sum(fn(a) for a in nobody)
        fp_g = sum(fn(a) for a in grey)
        exact = sum(g == counted[k][1] for g, k in zip(got, names))
        right = sum(min(g, counted[k][1]) for g, k in zip(got, names))
        print(f"| {label} | " + " | ".join(str(g) for g in got) + f" | {exact}/{len(names)} | {right}/{total} "
              f"| {fp_c} / {fp_g} | {ms:.0f} |")


def _people_photos(folder):
    from PIL import Image

    data = pathlib.Path("/usr/share/doc/opencv-doc/examples/data")
    rgb = {n: np.asarray(Image.open(data / n).convert("RGB")) for n in ("basketball1.png", "basketball2.png", "messi5.jpg")}
    photos = {n: str(data / n) for n in rgb}
    person = pathlib.Path("/usr/share/darknet/data/person.jpg")
    if person.exists():
        photos["person.jpg"] = str(person)
    made = {"messi5+mirrored": np.concatenate([rgb["messi5.jpg"], rgb["messi5.jpg"][:, ::-1]], axis=1),
            "messi5 waist crop": rgb["messi5.jpg"][:215]}
    for name, a in made.items():
        p = pathlib.Path(folder) / (name.replace(" ", "_").replace("+", "_") + ".png")
        Image.fromarray(np.ascontiguousarray(a)).save(p)
        photos[name] = str(p)
    return photos


def people_throughput(repeats, overlays=None):
    from PIL import Image

    from kama.image_pipeline import alignment_metrics, fit_people, render_scene

    with tempfile.TemporaryDirectory() as d:
        photos = _people_photos(d)
        fit_people(photos["messi5.jpg"], iterations=5)  # warm-up: graphs, body cache, OpenGL
        print("\n| photo | people | ms per photo | ms per person | detect ms | articulate ms | refine ms | render ms "
              "| reprojection median px | IoU |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for name, path in photos.items():
            runs = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                scene = fit_people(path, iterations=100)
                views = render_scene(scene)
                t = scene.timings_ms
                runs.append(((time.perf_counter() - t0) * 1000, t["detect"], t["articulate"], t["refine"], t["render"]))
            ms, det, art, ref, ren = (float(np.median([r[k] for r in runs])) for k in range(5))
            n = len(scene.people)
            m = [alignment_metrics(r, views["masks"][i]) for i, r in enumerate(scene.people)]
            rep = ", ".join(f"{x['reprojection_px_median']:.1f}" for x in m)
            iou = ", ".join(f"{x['silhouette_iou']:.2f}" for x in m)
            print(f"| {name} | {n} | {ms:.0f} | {ms / n:.0f} | {det:.0f} | {art:.0f} | {ref:.0f} | {ren:.0f} | {rep} "
                  f"| {iou} |")
            if overlays:
                pathlib.Path(overlays).mkdir(parents=True, exist_ok=True)
                stem = name.replace(" ", "_").replace("+", "_").rsplit(".", 1)[0]
                Image.fromarray(views["overlay"]).save(pathlib.Path(overlays) / f"{stem}_overlay.png")
                Image.fromarray(views["keypoints"]).save(pathlib.Path(overlays) / f"{stem}_keypoints.png")


def throughput(photo, repeats):
    t0 = time.perf_counter()
    first, _ = one(photo, False, 0)
    print(f"first call (MediaPipe graph, body cache, OpenGL context): {(time.perf_counter() - t0) * 1000:.0f} ms; "
          f"detect {first['detect']:.0f} ms, articulate {first['articulate']:.0f} ms, render {first['render']:.0f} ms")
    for refine, its in ((False, 0), (True, 100)):
        runs = [one(photo, refine, its) for _ in range(repeats)]
        keys = runs[0][0].keys()
        med = {k: float(np.median([r[0][k] for r in runs])) for k in keys}
        label = f"refine {its} it" if refine else "no refine"
        print(f"\n{label}: {1000.0 / med['total']:.2f} images/s (median of {repeats})")
        print("  " + ", ".join(f"{k} {v:.0f} ms" for k, v in med.items()))
        m = runs[0][1]
        print(f"  reprojection mean {m['reprojection_px_mean']:.2f} px, median {m['reprojection_px_median']:.2f} px "
              f"over {m['confident_keypoints']} keypoints; silhouette IoU {m['silhouette_iou']:.3f}")


if __name__ == "__main__":
    main()
