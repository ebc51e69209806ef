"""Photo -> body mesh in camera space: detection, placement, articulation, refinement.

    result = fit_image("photo.jpg")            # ImageResult
    result.fit.export_mesh("mesh.obj")         # camera-space mesh (metres; glTF axes: x right, y up, z back)

Stages (each timed in `ImageResult.timings_ms`):
1. load: the photo, upright (EXIF orientation), with clear errors for missing/corrupt/huge files.
2. intrinsics: user values (fx, fy, cx, cy or one focal length), else the EXIF focal length,
   else kama.camera.default_intrinsics (55 degree horizontal field of view, centred principal
   point). The source is recorded: the absolute depth of the body scales with the focal length.
3. detect: BlazePose GHUM 3D (kama.detect); no person -> ValueError "no person found in ...".
4. keypoints: BlazePose's root-relative world landmarks -> kama26 with the learned correction
   (kama.detect.correction), placed in camera space by a 2D-3D least-squares translation
   (kama.camera.solve_translation) on all 33 landmarks weighted by visibility, the lifted body
   turned onto the ray through it (place_keypoints).
5. articulate: kama.articulate on the camera-space kama26 points.
6. refine (optional): kama.refine.refine with L2D against the 2D keypoints (PHOTO_WEIGHTS).
7. silhouette (optional, `silhouette=True`): kama.refine.silhouette's short stage that also fits
   the mesh's outline to MediaPipe's person segmentation (pose and placement).

Every person (`fit_people`, what `kama image` runs): kama.detect.people finds everyone
(BlazePose's detector on the photo and its tiles, the landmark model on each person's crop),
kama.detect.people.separate refuses fused bodies and drops landmarks off a person's silhouette,
each person is placed like above, keypoints not seen (outside the photo, another person's, low
visibility) get confidence 0 so the priors hold them, and the articulation and refinement run
once, batched over the people, in one camera space. `render_scene` draws everyone far to near.

Rendering and alignment metrics for the outputs live here too (`render_views`,
`alignment_metrics`, `render_scene`), so the CLI (kama.commands.image) only writes files.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from kama.camera import DEFAULT_FOV_DEG, Intrinsics, default_intrinsics, project, solve_translation
from kama.articulate import articulate
from kama.bodies import load_body
from kama.detect import BLAZEPOSE33_NAMES, detect, exif_focal_px, load_image
from kama.detect import correction as C
from kama.detect.people import detect_people, separate
from kama.keypoints import HAND_NAMES, get_keypoint_set
from kama.keypoints.conventions import convert
from kama.refine import RefineWeights, default_solver
from kama.refine import refine as refine_fit
from kama.refine.silhouette import person_targets, refine_silhouette
from kama.render import draw_keypoints, edges_from_parents, render_mask, render_mesh, render_side_view
from kama.errors import InputError
from kama.fit import Fit
from kama.runtime import torch_threads

log = logging.getLogger(__name__)

_BODY_LANDMARK_NAMES = ("nose", "left_eye", "right_eye", "left_ear", "right_ear") + tuple(
    f"{s}_{j}" for s in ("left", "right")
    for j in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle", "heel", "foot_index")
)


def _body_landmark_mask() -> np.ndarray:

    return np.array([n in _BODY_LANDMARK_NAMES for n in BLAZEPOSE33_NAMES], dtype=np.float64)


_BODY_LANDMARKS = _body_landmark_mask()

# Keypoints at or above this confidence count as "confident" in the alignment metrics.
CONFIDENT = 0.5

#: the refinement's weights on photos, per solver (a solver not listed: its defaults,
#: kama.refine.default_weights). LM's with the pose prior at 8 (4) and the shape prior at 4
#: (0.5): the lifted keypoints' errors are mostly in depth, and a body held nearer the priors
#: follows less of them. On Pose2Sim's Trial_2 (4 calibrated views, 200 single-view fits with
#: the true focal length, BENCHMARKS.md "Single view against the triangulation"), with the turn
#: onto the ray (place_keypoints): PA-MPJPE 69.3 -> 68.5 mm, root-relative MPJPE 151 -> 143 mm,
#: relative depth error 92 -> 83 mm, reprojection 7.7 -> 7.5 px; messi5 2.5 -> 2.8 px, IoU 0.69
#: either way. Down-weighting the 3D term along the camera ray (RefineWeights.ray < 1) made
#: every one of those worse there: the depth the 2D term and the priors give is worse than
#: BlazePose's.
PHOTO_WEIGHTS = {"lm": RefineWeights(w_pose=8.0, w_shape=4.0)}


@dataclass
class ImageResult:
    """Everything `fit_image` found for one photo.

    fit: the final Fit (refined unless refine=False), batch of one, camera space, metres.
    articulated: the articulation's Fit before refinement.
    intrinsics, intrinsics_source: the camera used and where it came from ("user", "exif" or
        "default (55 degree horizontal field of view)").
    detection: the raw BlazePose Detection (33 landmarks, mask).
    keypoints3d: (26, 3) kama26 camera-space metres (the fit's 3D targets).
    keypoints2d: (26, 2) pixels (the fit's 2D targets).
    confidence: (26,) in [0, 1].
    image: (H, W, 3) uint8 RGB photo as fitted (upright).
    timings_ms: stage -> milliseconds. notes: human-readable caveats.
    unseen: (fit_people) kama26 keypoint name -> why it was not seen ("outside the photo",
        "another person's", "low visibility").
    """

    fit: Fit
    articulated: Fit
    intrinsics: Intrinsics
    intrinsics_source: str
    detection: object
    keypoints3d: np.ndarray
    keypoints2d: np.ndarray
    confidence: np.ndarray
    image: np.ndarray
    path: str
    corrected: bool
    timings_ms: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    unseen: dict = field(default_factory=dict)  # kama26 name -> why it was not seen (fit_people)


def resolve_intrinsics(width: int, height: int, path=None, focal=None, camera=None) -> tuple[Intrinsics, str]:
    """The camera for a photo and where it came from.

    Args:
        width, height: image size in pixels.
        path: the photo (for EXIF), or None.
        focal: one focal length in pixels (fx = fy), or None.
        camera: an Intrinsics, or a dict with any of fx, fy, cx, cy (pixels; missing focal
            lengths come from `focal`/EXIF/default, a missing principal point is the centre).
    Returns:
        (Intrinsics, source) with source "user", "exif" or "default (...)".
    """
    if isinstance(camera, Intrinsics):
        if (camera.width, camera.height) != (width, height):
            raise ValueError(
                f"camera intrinsics are for {camera.width}x{camera.height} but the image is {width}x{height}"
            )
        return camera, "user"
    cam = dict(camera or {})
    unknown = set(cam) - {"fx", "fy", "cx", "cy"}
    if unknown:
        raise ValueError(f"unknown camera keys {sorted(unknown)}: use fx, fy, cx, cy")
    cam = {k: v for k, v in cam.items() if v is not None}
    for k, v in cam.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise ValueError(f"camera {k} must be a finite number of pixels, got {v!r}")
    if focal is not None:
        if not (isinstance(focal, (int, float)) and math.isfinite(focal) and focal > 0):
            raise ValueError(f"focal length must be a positive number of pixels, got {focal!r}")
    source = "user" if (cam or focal is not None) else None
    fx, fy = cam.get("fx"), cam.get("fy")
    if fx is None and fy is None:
        f = focal
        if f is None and path is not None:

            f = exif_focal_px(path)
            if f is not None:
                source = "exif" if source is None else source + " + exif focal"
        if f is None:
            f = default_intrinsics(width, height).fx
            tag = f"default ({DEFAULT_FOV_DEG:g} degree horizontal field of view)"
            source = tag if source is None else source + " + " + tag
        fx = fy = float(f)
    elif fx is None or fy is None:
        fx = fy = float(fx if fx is not None else fy)
    K = Intrinsics(fx, fy, cam.get("cx", width / 2.0), cam.get("cy", height / 2.0), width, height)
    return K, source


def ray_rotation(direction) -> np.ndarray:
    """(3, 3) the smallest rotation taking the optical axis (0, 0, 1) onto `direction` (3,)."""
    n = np.asarray(direction, dtype=np.float64)
    n = n / np.linalg.norm(n)
    v = np.array([-n[1], n[0], 0.0])  # (0, 0, 1) x n
    s2, c = float(v @ v), float(n[2])
    if s2 < 1e-18:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    V = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + V + V @ V * ((1.0 - c) / s2)


def place_keypoints(landmarks3d, landmarks2d, visibility, intrinsics: Intrinsics, correction="default",
                    turn: bool = True, hands: bool = False):
    """BlazePose landmarks -> camera-space kama26 (or kama26+hands) keypoints.

    The translation comes from the detector's own landmarks (3D root-relative + 2D, consistent
    pairs); the correction then moves points in 3D and the 2D targets move by the projection of
    that change, so the 2D detections stay the evidence and the corrected points stay consistent.

    BlazePose lifts the person as seen by a camera looking straight at its crop; a person off
    the optical axis is seen along the ray through them, so with `turn` the lifted body is
    turned by the rotation from the optical axis onto the ray through its root (ray_rotation;
    up to ~15 degrees at the edge of a phone photo). On Pose2Sim's Trial_2 (4 calibrated views,
    BENCHMARKS.md "Single view against the triangulation") this cut the lifted keypoints'
    relative depth error from 89 to 75 mm and the root-relative MPJPE from 152 to 135 mm.

    Args:
        landmarks3d: (33, 3) BlazePose world landmarks (metres, root-relative, camera axes).
        landmarks2d: (33, 2) pixels. visibility: (33,) in [0, 1].
        intrinsics: the camera.
        correction: "default" (the shipped one), a kama.detect.correction.Correction, or None
            for the plain mapping (head top and small toes missing).
        turn: turn the lifted body onto the ray through it (above).
        hands: also the six hand points of kama26+hands (kama.detect.correction.hand_points:
            BlazePose's pinky, index, thumb hung from the placed wrists; confidence = visibility).
    Returns:
        points3d (K, 3) metres camera space (NaN = missing), points2d (K, 2) pixels,
        confidence (K,), translation (3,) metres; K = 26, or 32 with `hands`.
    """
    P3 = np.asarray(landmarks3d, dtype=np.float64)
    P2 = np.asarray(landmarks2d, dtype=np.float64)
    vis = np.asarray(visibility, dtype=np.float64)
    if P3.shape != (33, 3) or P2.shape != (33, 2) or vis.shape != (33,):
        raise ValueError(f"need BlazePose landmarks (33, 3), (33, 2), (33,), got {P3.shape}, {P2.shape}, {vis.shape}")
    # only the body landmarks: hand and face points are many and close together, and would
    # weigh the solve toward the hands and face
    w = vis * _BODY_LANDMARKS
    t = solve_translation(torch.as_tensor(P3), torch.as_tensor(P2), intrinsics, weights=torch.as_tensor(w))[0].numpy()
    if turn:
        P3 = P3 @ ray_rotation(t).T
        t = solve_translation(torch.as_tensor(P3), torch.as_tensor(P2), intrinsics, weights=torch.as_tensor(w))[0].numpy()
    if correction is None:
        p3 = C.plain_kama26(P3[None])[0]
        conf = C.plain_confidence(vis[None])[0]

        p2, _ = convert(P2, vis, source="blazepose33", target="kama26")
        return _with_hands(P3 + t, P2, vis, p3 + t, p2, conf, hands) + (t,)
    corr = C.default_correction() if isinstance(correction, str) and correction == "default" else correction
    ident = C.identity_correction()
    stand3 = ident.apply(P3)  # the plain mapping with stand-ins for head top / small toes
    # the same linear combinations of the 2D landmarks (the identity map's weights are scalars)
    weights = ident.coef[:, 0:-1:3, 0]  # (26, M): row 3 j of each map is w_j * identity
    stand2 = np.einsum("km,kmd->kd", np.where(ident.mask, weights, 0.0), P2[ident.inputs])
    p3 = corr.apply(P3) + t
    K = intrinsics
    moved = project(torch.as_tensor(p3), K).numpy() - project(torch.as_tensor(stand3 + t), K).numpy()
    p2 = stand2 + moved
    conf = corr.confidence(vis)
    return _with_hands(P3 + t, P2, vis, p3, p2, conf, hands) + (t,)


_WRISTS = [get_keypoint_set("kama26").index(n) for n in ("right_wrist", "left_wrist")]


def _with_hands(P3, P2, vis, p3, p2, conf, hands: bool):
    """The kama26 points, followed with `hands` by the hand points (same frames)."""
    if not hands:
        return p3, p2, conf
    h3, hc = C.hand_points(P3, vis, p3[_WRISTS])
    h2, _ = C.hand_points(P2, vis, p2[_WRISTS])
    return np.concatenate([p3, h3]), np.concatenate([p2, h2]), np.concatenate([conf, hc])


def _another_person(image: np.ndarray, points2d: np.ndarray, conf: np.ndarray) -> bool:
    """Whether BlazePose finds a second person once the first one is painted over.

    MediaPipe's graph tracks one person and segments only inside that person's crop, so other
    people are invisible in its output; hiding the found person's box (grown by a quarter) and
    detecting again is the cheap check (one more detection, ~40 ms)."""
    ok = (conf > 0.3) & np.isfinite(points2d).all(-1)
    if ok.sum() < 3:
        return False
    H, W = image.shape[:2]
    lo, hi = points2d[ok].min(0), points2d[ok].max(0)
    pad = 0.25 * (hi - lo) + 0.05 * max(H, W)
    x0, y0 = np.clip(np.floor(lo - pad), 0, [W, H]).astype(int)
    x1, y1 = np.clip(np.ceil(hi + pad), 0, [W, H]).astype(int)
    if (x1 - x0) * (y1 - y0) > 0.9 * W * H:
        return False  # the person fills the photo: nothing left to look at
    hidden = image.copy()
    hidden[y0:y1, x0:x1] = image.reshape(-1, 3).mean(0).astype(np.uint8)
    second = detect(hidden, segmentation=False)
    if second is None:
        return False
    sv = second.visibility > 0.5
    if sv.sum() < 8:
        return False
    centre = second.landmarks2d[sv].mean(0)
    return not (x0 <= centre[0] <= x1 and y0 <= centre[1] <= y1)


def fit_image(
    path,
    focal: float | None = None,
    camera=None,
    refine: bool = True,
    iterations: int | None = None,
    body="anny",
    device: str = "cpu",
    model_path: str | None = None,
    correction="default",
    check_people: bool = True,
    threads: int | None = 1,
    silhouette: bool | None = None,
    robust: str | None = None,
    hands: bool = True,
) -> ImageResult:
    """Fit a body mesh to the most prominent person in a photo (MediaPipe's single-person
    graph; `fit_people` fits everyone).

    Args:
        path: image file (JPEG, PNG, ... anything Pillow reads).
        focal: focal length in pixels (fx = fy) or None.
        camera: Intrinsics or a dict with fx, fy, cx, cy (pixels); overrides `focal`.
        refine: run the Adam refinement with L2D after the articulation.
        iterations: refinement steps.
        body: body name ("anny", or "smpl"/"smplh"/"smplx" with model_path) or a loaded body.
        device: torch device.
        correction: "default", a Correction, or None (plain BlazePose -> kama26 mapping).
        check_people: look for a second person (one more detection) and add a note if found.
        silhouette: after the refinement, a short stage that also fits the mesh's outline to
            MediaPipe's segmentation (kama.refine.silhouette; only with the refinement on);
            None: SILHOUETTE_DEFAULT.
        robust: the refinement's robust data terms (kama.refine.refine's `robust`).
        hands: fit kama26+hands (BlazePose's pinky, index and thumb turn the hands; BENCHMARKS.md
            "Hands") on bodies that have it; False: kama26, the hands stay at rest.
        threads: torch CPU threads for the articulation and refinement (restored afterwards).
            One body means tiny tensors, where thread hand-offs cost more than they save:
            measured 24 ms per refinement step on 1 thread vs 190 ms on 2 on this busy 2-core
            machine (BENCHMARKS.md). None keeps torch's setting.
    Returns:
        ImageResult (see there).
    Raises:
        FileNotFoundError / ValueError with a one-line message for unreadable input, bad
        intrinsics, or no person in the photo.
    """
    timings = {}
    notes: list[str] = []
    t0 = time.perf_counter()
    image = load_image(path)
    H, W = image.shape[:2]
    timings["load"] = (time.perf_counter() - t0) * 1000
    t0 = time.perf_counter()
    K, source = resolve_intrinsics(W, H, path, focal, camera)
    if source.startswith("default"):
        notes.append(f"no focal length given or in EXIF: assumed a {DEFAULT_FOV_DEG:g} degree horizontal field "
                     "of view; the body's absolute depth scales with this guess (pass --focal)")
    timings["intrinsics"] = (time.perf_counter() - t0) * 1000

    t0 = time.perf_counter()
    det = detect(image)
    timings["detect"] = (time.perf_counter() - t0) * 1000
    if det is None:
        raise ValueError(f"no person found in {path}")

    t0 = time.perf_counter()
    p3, p2, conf, _ = place_keypoints(det.landmarks3d, det.landmarks2d, det.visibility, K, correction, hands=hands)
    timings["keypoints"] = (time.perf_counter() - t0) * 1000
    low = [n for n, c in zip(_names(), conf) if c < CONFIDENT]
    if low:
        notes.append(f"{len(low)} keypoint(s) below confidence {CONFIDENT}: {', '.join(low)}")
    if check_people:
        t0 = time.perf_counter()
        if _another_person(image, p2, conf):
            notes.append("several people may be present: BlazePose follows the most prominent one "
                         "(crop the photo to choose another)")
        timings["people_check"] = (time.perf_counter() - t0) * 1000
    inside = (p2[:, 0] >= 0) & (p2[:, 0] <= W) & (p2[:, 1] >= 0) & (p2[:, 1] <= H)
    if not inside[conf > 0].all():
        notes.append("part of the body is outside the image: those keypoints are the detector's guesses")

    with torch_threads(threads if str(device) == "cpu" else None):
        fit, final = _fit_body(body, model_path, device, p3, p2, conf, K, refine, iterations, timings,
                               masks=[det.mask] if _silhouette_on(silhouette) else None, robust=robust)
    n = fit.keypoints.shape[-2]  # 26 where the body has no kama26+hands
    p3, p2, conf = p3[:n], p2[:n], conf[:n]
    return ImageResult(
        fit=final, articulated=fit, intrinsics=K, intrinsics_source=source, detection=det,
        keypoints3d=p3, keypoints2d=p2, confidence=conf, image=image, path=str(path),
        corrected=correction is not None, timings_ms=timings, notes=notes,
    )


#: whether fit_image and fit_people run the silhouette stage when not told: off, since on the
#: benchmark photos it raised the IoU by 0.002-0.03 for 0.2-0.3 s of CPU per person and up to
#: 0.8 px of median reprojection (BENCHMARKS.md, "Silhouette term")
SILHOUETTE_DEFAULT = False


def _silhouette_on(silhouette: bool | None) -> bool:

    return SILHOUETTE_DEFAULT if silhouette is None else bool(silhouette)


def _fit_body(body, model_path, device, p3, p2, conf, K, refine, iterations, timings, masks=None, weights=None, robust=None):

    t0 = time.perf_counter()
    b = body if not isinstance(body, str) else load_body(body, path=model_path, device=device)
    # loading the body model (once per process) is not the articulation's time
    timings["body"] = (time.perf_counter() - t0) * 1000
    t0 = time.perf_counter()
    dtype = b.dtype
    keypoint_set = "kama26+hands" if p3.shape[-2] == 32 and b.can_articulate("kama26+hands") else "kama26"
    n = get_keypoint_set(keypoint_set).num_keypoints
    p3, p2, conf = p3[..., :n, :], p2[..., :n, :], conf[..., :n]
    X = torch.as_tensor(np.nan_to_num(p3), dtype=dtype, device=b.device)
    c = torch.as_tensor(np.where(np.isfinite(p3).all(-1), conf, 0.0), dtype=dtype, device=b.device)
    # the body's proportions from the keypoints' segment lengths (as kama fit): measured better
    # than the mean shape on the eval sets at every noise level (BENCHMARKS.md "Torso from the mocap")
    fit = articulate(X, c, body=b, shape="estimate", keypoint_set=keypoint_set)
    timings["articulate"] = (time.perf_counter() - t0) * 1000

    final = fit
    t0 = time.perf_counter()
    if refine and iterations != 0:

        u = torch.as_tensor(np.nan_to_num(p2), dtype=dtype, device=b.device)
        if weights is None:
            weights = PHOTO_WEIGHTS.get(default_solver(b))
        final = refine_fit(fit, X, c, keypoints2d=u, camera=K, iterations=iterations, weights=weights, robust=robust)
    timings["refine"] = (time.perf_counter() - t0) * 1000
    if masks is not None and refine and iterations != 0 and any(m is not None for m in masks):
        t0 = time.perf_counter()
        final = _silhouette_stage(final, X, c, u, K, masks, weights)
        timings["silhouette"] = (time.perf_counter() - t0) * 1000
    return fit, final


def _silhouette_stage(fit: Fit, X, c, u, K: Intrinsics, masks, weights=None) -> Fit:
    """The silhouette stage on every person with a mask (kama.refine.silhouette): each person's
    mask kept where their projected body is the nearest and the masks of people in front allowed."""
    with torch.no_grad():
        uv = project(fit.vertices().detach().cpu().double(), K).numpy()
    depths = fit.translation[:, 2].detach().cpu().tolist()
    targets = person_targets(masks, list(uv), depths, device=fit.body.device, dtype=fit.body.dtype)
    return refine_silhouette(fit, X, c, u, K, targets, refine_weights=weights)


def _names():

    return get_keypoint_set("kama26").names


def render_views(result: ImageResult, side_size: int = 512,
                 parts=("overlay", "mask", "side", "keypoints")) -> dict[str, np.ndarray]:
    """The pictures of a result: {"overlay", "side", "keypoints", "mask"} (or the `parts` asked
    for) as uint8 arrays ((H, W, 3) for the photo-sized ones, "mask" (H, W) bool); timed into
    result.timings_ms["render"]."""
    t0 = time.perf_counter()
    verts = result.fit.vertices()[0].detach().cpu().numpy()
    faces = result.fit.body.faces
    K = result.intrinsics
    views = {}
    if "overlay" in parts:
        views["overlay"] = render_mesh(verts, faces, K, result.image, alpha=0.6)
    if "mask" in parts:
        views["mask"] = render_mask(verts, faces, K)
    if "side" in parts:
        views["side"] = render_side_view(verts, faces, size=side_size or 512)
    if "keypoints" in parts:
        edges = edges_from_parents(get_keypoint_set(result.fit.keypoint_set).parents)
        uv = project(result.fit.keypoints[0].detach().cpu().double(), K).numpy()
        # detections in red with the skeleton; the fitted mesh's keypoints as smaller blue dots
        img = draw_keypoints(result.image, result.keypoints2d, result.confidence, edges=edges, threshold=0.0)
        views["keypoints"] = draw_keypoints(img, uv, result.confidence, threshold=0.0, color=(40, 90, 255),
                                            radius=max(1, round(min(K.width, K.height) / 300)))
    result.timings_ms["render"] = (time.perf_counter() - t0) * 1000
    return views


def alignment_metrics(result: ImageResult, mask: np.ndarray | None = None) -> dict:
    """How well the mesh matches the photo.

    Returns a dict: reprojection_px_mean / _median (the fitted mesh's kama26 keypoints projected
    with the intrinsics vs the 2D keypoints, over keypoints with confidence >= CONFIDENT),
    confident_keypoints (count), silhouette_iou (rendered mesh mask vs MediaPipe's segmentation
    at 0.5; None without a segmentation), and the same reprojection for the articulation alone.
    """
    out = {}
    ok = (result.confidence >= CONFIDENT) & np.isfinite(result.keypoints2d).all(-1)
    for label, fit in (("", result.fit), ("articulated_", result.articulated)):
        uv = project(fit.keypoints[0].detach().cpu().double(), result.intrinsics).numpy()
        err = np.linalg.norm(uv - result.keypoints2d, axis=-1)[ok]
        out[f"{label}reprojection_px_mean"] = float(err.mean()) if err.size else None
        out[f"{label}reprojection_px_median"] = float(np.median(err)) if err.size else None
    out["confident_keypoints"] = int(ok.sum())
    seg = result.detection.mask
    if seg is None:
        out["silhouette_iou"] = None
    else:
        if mask is None:

            verts = result.fit.vertices()[0].detach().cpu().numpy()
            mask = render_mask(verts, result.fit.body.faces, result.intrinsics)
        s = seg > 0.5
        union = (mask | s).sum()
        out["silhouette_iou"] = float((mask & s).sum() / union) if union else None
    return out



# ------------------------------------------------------------------------------ every person
# Keypoints not seen in the photo (outside it, another person's limb, or below CONFIDENT) get
# this confidence: the articulation leaves their bones at rest and the refinement keeps them
# where the pose prior and joint limits put them, not where BlazePose guessed (on truncated
# photos it guesses bent legs inside the frame).
UNSEEN_CONFIDENCE = 0.0
PERSON_COLOURS = ((0.55, 0.75, 1.0), (1.0, 0.62, 0.35), (0.5, 0.9, 0.5), (0.95, 0.5, 0.8), (0.95, 0.9, 0.4),
                  (0.55, 0.9, 0.95))
UNSEEN_COLOUR = (0.55, 0.55, 0.55)


@dataclass
class SceneResult:
    """Every person `fit_people` fitted in one photo, in one camera space.

    people: one ImageResult per person (batch-of-one fits sliced from the joint fit), person 0
        the largest (kama.detect.people's order), each with its own `notes` and `unseen`.
    refused: (box (x0, y0, x1, y1) pixels, reason) per body found but not fitted (fused).
    found: how many people the detector found before --max-people / --person and refusals.
    fit, articulated: the joint Fit of all people (batch = people), refined and not.
    """

    people: list
    refused: list
    found: int
    fit: Fit
    articulated: Fit
    intrinsics: Intrinsics
    intrinsics_source: str
    image: np.ndarray
    path: str
    timings_ms: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    def depth_order(self) -> list[int]:
        """Person indices far to near (by the body's translation depth): the drawing order."""
        z = [float(p.fit.translation[0, 2]) for p in self.people]
        return sorted(range(len(self.people)), key=lambda i: -z[i])


def unseen_keypoints(points2d: np.ndarray, confidence: np.ndarray, width: int, height: int,
                     foreign: np.ndarray | None = None) -> dict[int, str]:
    """kama26 keypoint index -> why it was not seen: "outside the photo", "another person's"
    (a fused limb) or "low visibility" (confidence below CONFIDENT)."""
    out = {}
    for k, (uv, c) in enumerate(zip(points2d, confidence)):
        if not np.isfinite(uv).all():
            continue
        if foreign is not None and foreign[k]:
            out[k] = "another person's"
        elif not (0 <= uv[0] <= width and 0 <= uv[1] <= height):
            out[k] = "outside the photo"
        elif c < CONFIDENT:
            out[k] = "low visibility"
    return out


def _foreign_kama26(foreign33: np.ndarray, hands: bool = False) -> np.ndarray:
    """kama26 keypoints built from a foreign BlazePose landmark (any input of its map), and with
    `hands` the hand points (their own landmark)."""
    ident = C.identity_correction()
    idx = np.where(ident.mask, ident.inputs, -1)
    out = np.array([bool(foreign33[row[row >= 0]].any()) for row in idx])
    if hands:
        out = np.concatenate([out, [bool(foreign33[BLAZEPOSE33_NAMES.index(n)]) for n in HAND_NAMES]])
    return out


def fit_people(
    path,
    focal: float | None = None,
    camera=None,
    refine: bool = True,
    iterations: int | None = None,
    body="anny",
    device: str = "cpu",
    model_path: str | None = None,
    correction="default",
    max_people: int | None = None,
    person: int | None = None,
    threads: int | None = 1,
    silhouette: bool | None = None,
    robust: str | None = None,
    hands: bool = True,
) -> SceneResult:
    """Fit a body mesh to every person in a photo, all in the photo's camera space.

    Detection: kama.detect.people (BlazePose's person detector on the photo and its tiles, the
    landmark model on each person's own crop), people numbered largest first. Bodies whose
    landmarks straddle two people are refused (kama.detect.people.separate; the reason is in
    `refused`); a fused limb's landmarks are dropped. Each person's keypoints are placed like
    fit_image's (place_keypoints); keypoints outside the photo or on another person get
    confidence UNSEEN_CONFIDENCE, so the refinement keeps them at the priors' values. The
    articulation and the refinement run once, batched over the people.

    Args: as fit_image, plus
        max_people: fit at most this many (the largest), None for all.
        person: fit only this one (index in the largest-first order of everyone found).
        silhouette: the silhouette stage (as fit_image), each person against their own crop's
            mask, split from their neighbours' by the nearest projected body.
        robust: the refinement's robust data terms (kama.refine.refine's `robust`).
    Raises:
        ValueError (InputError) for bad input, nobody in the photo, or a `person` index
        beyond the people found; also when every body found was refused.
    """
    timings: dict = {}
    notes: list[str] = []
    if person is not None and (isinstance(person, bool) or not isinstance(person, int) or person < 0):
        raise InputError(f"person must be an index >= 0, got {person!r}")
    t0 = time.perf_counter()
    image = load_image(path)
    H, W = image.shape[:2]
    timings["load"] = (time.perf_counter() - t0) * 1000
    K, source = resolve_intrinsics(W, H, path, focal, camera)
    if source.startswith("default"):
        notes.append(f"no focal length given or in EXIF: assumed a {DEFAULT_FOV_DEG:g} degree horizontal field "
                     "of view; the bodies' absolute depths scale with this guess (pass --focal)")
    t0 = time.perf_counter()
    found = detect_people(image)
    kept, refused = separate(found)
    timings["detect"] = (time.perf_counter() - t0) * 1000
    if not found:
        raise InputError(f"no person found in {path}")
    order = [p for p in found if any(p is k for k in kept)]  # largest first, fused ones out
    if person is not None:
        if person >= len(found):
            raise InputError(f"--person {person}: only {len(found)} person(s) found in {path} (0..{len(found) - 1})")
        chosen = found[person]
        why = next((r for p, r in refused if p is chosen), None)
        if why is not None:
            raise InputError(f"person {person} in {path} is not fitted: {why}")
        order = [chosen]
    elif max_people is not None:
        order = order[:max_people]
    if not order:
        raise InputError(f"no body fitted in {path}: " + "; ".join(r for _, r in refused))
    for p, why in refused:
        notes.append(f"a body at {tuple(round(v) for v in p.box)} was not fitted: {why}")
    if len(order) < len(kept) and person is None:
        notes.append(f"{len(kept)} people found, fitted the {len(order)} largest (--max-people)")

    t0 = time.perf_counter()
    P3, P2, CONF, extras = [], [], [], []
    names = get_keypoint_set("kama26+hands" if hands else "kama26").names
    for det in order:
        p3, p2, conf, _ = place_keypoints(det.landmarks3d, det.landmarks2d, det.visibility, K, correction, hands=hands)
        foreign = _foreign_kama26(det.foreign, hands) if det.foreign is not None and det.foreign.any() else None
        unseen = unseen_keypoints(p2, conf, W, H, foreign)
        conf = conf.copy()
        for k in unseen:
            conf[k] = min(conf[k], UNSEEN_CONFIDENCE)
        P3.append(p3)
        P2.append(p2)
        CONF.append(conf)
        extras.append(unseen)
    timings["keypoints"] = (time.perf_counter() - t0) * 1000
    P3, P2, CONF = np.stack(P3), np.stack(P2), np.stack(CONF)
    with torch_threads(threads if str(device) == "cpu" else None):
        fit, final = _fit_body(body, model_path, device, P3, P2, CONF, K, refine, iterations, timings,
                               masks=[d.mask for d in order] if _silhouette_on(silhouette) else None,
                               robust=robust)
    n = fit.keypoints.shape[-2]  # 26 where the body has no kama26+hands
    P3, P2, CONF = P3[:, :n], P2[:, :n], CONF[:, :n]
    results = []
    for i, det in enumerate(order):
        unseen = {k: why for k, why in extras[i].items() if k < n}
        pnotes = []
        groups: dict[str, list[str]] = {}
        for k, why in unseen.items():
            groups.setdefault(why, []).append(names[k])
        for why, ks in groups.items():
            pnotes.append(f"not seen ({why}): {', '.join(ks)}")
        r = ImageResult(
            fit=slice_fit(final, i), articulated=slice_fit(fit, i), intrinsics=K, intrinsics_source=source,
            detection=det, keypoints3d=P3[i], keypoints2d=P2[i], confidence=CONF[i], image=image, path=str(path),
            corrected=correction is not None, timings_ms=dict(timings), notes=pnotes,
            unseen={names[k]: why for k, why in unseen.items()},
        )
        results.append(r)
    return SceneResult(people=results, refused=[(p.box, why) for p, why in refused], found=len(found), fit=final,
                       articulated=fit, intrinsics=K, intrinsics_source=source, image=image, path=str(path),
                       timings_ms=timings, notes=notes)


def slice_fit(fit: Fit, i: int) -> Fit:
    """Frame (here: person) i of a batched Fit as a Fit of one."""
    sel = slice(i, i + 1)
    return dataclasses.replace(
        fit, pose=fit.pose[sel], shape=fit.shape[sel], scale=fit.scale[sel], translation=fit.translation[sel],
        keypoints=fit.keypoints[sel], residuals=fit.residuals[sel], target=fit.target[sel],
        confidence=fit.confidence[sel], status=None if fit.status is None else [fit.status[i]],
        frame_ids=None if fit.frame_ids is None else [fit.frame_ids[i]], extras=dict(fit.extras))


def _part_faces(result: ImageResult, verts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The mesh's faces split into (seen, unseen): a face is unseen when each of its vertices is
    nearest (in 3D) to a fitted keypoint that was not seen in the photo. verts: the fit's (V, 3)
    vertices when already computed."""
    faces = np.asarray(result.fit.body.faces.cpu() if hasattr(result.fit.body.faces, "cpu") else result.fit.body.faces)
    bad = np.array([n in result.unseen for n in get_keypoint_set(result.fit.keypoint_set).names])
    if not bad.any():
        return faces, faces[:0]
    if verts is None:
        verts = result.fit.vertices()[0].detach().cpu().numpy()
    kp = result.fit.keypoints[0].detach().cpu().double()
    nearest = torch.cdist(torch.as_tensor(verts, dtype=torch.float64), kp).argmin(1).numpy()
    unseen_face = bad[nearest][faces].all(1)
    return faces[~unseen_face], faces[unseen_face]


def _shaded(verts, faces, K, colour) -> tuple[np.ndarray, np.ndarray]:
    """One rasterisation: (H, W, 3) float shaded mesh on black and its (H, W) mask (the shading
    has an ambient term, so no mesh pixel is black)."""
    img = render_mesh(verts, faces, K, None, color=colour, alpha=1.0, background=(0, 0, 0))
    return img.astype(np.float32), img.any(-1)


def render_scene(scene: SceneResult, alpha: float = 0.6) -> dict[str, np.ndarray]:
    """{"overlay": everyone over the photo, far to near (nearer people drawn over farther ones),
    person i in PERSON_COLOURS[i] with the parts not seen in grey (where a person's unseen and
    seen parts overlap in the picture the seen part is drawn); "masks": (N, H, W) bool each
    person's own silhouette (for the IoU); "keypoints": everyone's 2D keypoints, the ones not
    seen left out}. Timed into scene.timings_ms["render"]."""
    t0 = time.perf_counter()
    K = scene.intrinsics
    canvas = scene.image.astype(np.float32)
    masks = [None] * len(scene.people)
    for i in scene.depth_order():
        r = scene.people[i]
        verts = r.fit.vertices()[0].detach().cpu().numpy()
        seen, unseen = _part_faces(r, verts)
        shade = np.zeros_like(canvas)
        mask = np.zeros(canvas.shape[:2], bool)
        for part, colour in ((unseen, UNSEEN_COLOUR), (seen, PERSON_COLOURS[i % len(PERSON_COLOURS)])):
            if len(part):
                img, m = _shaded(verts, part, K, colour)
                shade[m] = img[m]
                mask |= m
        canvas = np.where(mask[..., None], (1.0 - alpha) * canvas + alpha * shade, canvas)
        masks[i] = mask
    overlay = np.clip(np.rint(canvas), 0, 255).astype(np.uint8)
    kimg = scene.image
    for i, r in enumerate(scene.people):
        kp_set = get_keypoint_set(r.fit.keypoint_set)
        edges = edges_from_parents(kp_set.parents)
        shown = np.where([n in r.unseen for n in kp_set.names], 0.0, r.confidence)
        kimg = draw_keypoints(kimg, r.keypoints2d, shown, edges=edges, threshold=0.0,
                              color=tuple(int(255 * c) for c in PERSON_COLOURS[i % len(PERSON_COLOURS)]))
    scene.timings_ms["render"] = (time.perf_counter() - t0) * 1000
    return {"overlay": overlay, "masks": np.stack(masks), "keypoints": kimg}
