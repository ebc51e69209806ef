"""A silhouette term for photos: the person's segmentation mask as evidence for the whole mesh.

Keypoints pin a body's joints; the mask says where its flesh is. After the keypoint refinement a
short stage (`refine_silhouette`: L-BFGS, 15 iterations, the full mesh each evaluation) moves the
pose and translation (by default; shape and scale on request) under the same keypoint terms and
priors plus two terms on the projected mesh (pixels, image coordinates with pixel centres at
+0.5, like kama.camera.project):

- inside: every projected vertex (weighted by its share of the surface) should lie on the
  allowed region (the person's own mask, plus the masks of people in front of them, who may hide
  parts of the body, plus anything outside the photo, which is unknown). Each vertex's distance
  to that region, read bilinearly from a Euclidean distance transform, beyond a margin of
  `inside_margin` x the body's height in pixels;
- coverage: points sampled on the person's mask contour should have a projected vertex near them:
  the distance from each contour point to its nearest projected vertex beyond `coverage_margin` x
  the body's height. Contour points next to another person's mask or the photo's border are not
  sampled (an occlusion or a cut, not the body's outline).

Clothes and hair make the mask wider than the body under them. The inside term only pulls a body
into the mask, never wider, so it moves pose and placement; the coverage term is what could
inflate a body, so it is the weaker one, starts a few centimetres (margin) away from the outline,
and is robust (Cauchy: a contour point far from every vertex, hair or a held ball, pulls little).
Both are stated in reference pixels (x F_REF / focal, like L2D) and averaged over their points,
then multiplied by K (the keypoint count): at weight 1 a silhouette one reference pixel off costs
what all keypoints one reference pixel off cost in L2D.

Per frame (person) the target is a `SilhouetteTarget` or None (no mask: the frame is left as it
is). `person_targets` builds them for a photo: from one mask per person (MediaPipe's from each
person's own crop) or one mask for the photo, each restricted to the pixels nearest that
person's projected body and to a box around it.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import roma
import torch
from scipy import ndimage

from kama.errors import InputError
from kama.fit import Fit
from kama.refine import default_solver, default_weights, make_fit
from kama.refine.problem import RefineWeights, State, set_up
from kama.refine.terms import loss_terms, perspective


@dataclass(frozen=True)
class SilhouetteWeights:
    """The silhouette stage's weights (module docstring for the units).

    inside, coverage: the two terms' weights (in keypoint-equivalents: a term at weight w with
        every point r reference pixels off costs what w * K keypoints r reference pixels off
        would in L2D at w2d = 1).
    inside_margin, coverage_margin: free distance before a term starts, as a fraction of the
        body's projected height (0.02 of a 1.75 m body: 3.5 cm, a shirt's looseness).
    inside_robust_px, coverage_robust_px: the terms' Cauchy scales, reference pixels: a point
        this far off costs log 2 x scale^2 instead of scale^2, and pulls less the farther it is.
    """

    inside: float = 1.0
    coverage: float = 0.3
    inside_margin: float = 0.005
    coverage_margin: float = 0.02
    inside_robust_px: float = 20.0
    coverage_robust_px: float = 20.0


@dataclass
class SilhouetteTarget:
    """One person's silhouette evidence in photo pixels.

    outside: (H, W) float tensor, pixels: each pixel's distance to the allowed region (0 on it).
    contour: (N, 2) float tensor, pixels (u, v), pixel centres at +0.5: sampled outline points.
    height_px: the body's projected size (pixels; person_targets: the larger side of its box),
        which the margins are fractions of.
    """

    outside: torch.Tensor
    contour: torch.Tensor
    height_px: float

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) pixels."""
        return self.outside.shape[1], self.outside.shape[0]


#: the most contour points a target keeps (evenly spread over the outline's pixels)
CONTOUR_SAMPLES = 400
#: contour pixels this close (pixels) to another person's mask or to the photo's border are not sampled
CONTOUR_GUARD_PX = 3


def make_target(own: np.ndarray, height_px: float, allowed: np.ndarray | None = None,
                foreign: np.ndarray | None = None, samples: int = CONTOUR_SAMPLES,
                device=None, dtype=torch.float32) -> SilhouetteTarget | None:
    """A silhouette target from a person's mask.

    Args:
        own: (H, W) bool, the person's silhouette (mask > 0.5).
        height_px: the body's projected height, pixels (the margins scale with it).
        allowed: (H, W) bool where the body may project (a superset of `own`: the masks of people
            in front of this one); None: `own`.
        foreign: (H, W) bool pixels whose edge is not this person's outline (other people's
            masks, a cut region); contour points near them are not sampled. None: none.
        samples: the most contour points kept.
    Returns:
        SilhouetteTarget, or None when `own` is empty.
    """
    own = np.asarray(own, dtype=bool)
    if own.ndim != 2:
        raise InputError(f"a silhouette mask must be (H, W), got shape {own.shape}")
    if not own.any():
        return None
    if not (math.isfinite(height_px) and height_px > 0):
        raise InputError(f"height_px must be a positive number of pixels, got {height_px!r}")
    region = own if allowed is None else (np.asarray(allowed, dtype=bool) | own)
    outside = ndimage.distance_transform_edt(~region).astype(np.float32)
    edge = own & ~ndimage.binary_erosion(own, border_value=1)
    H, W = own.shape
    g = CONTOUR_GUARD_PX
    keep = np.zeros_like(own)
    keep[g:H - g, g:W - g] = True
    if foreign is not None and np.asarray(foreign).any():
        keep &= ~ndimage.binary_dilation(np.asarray(foreign, dtype=bool), iterations=g)
    rows, cols = np.nonzero(edge & keep)
    if len(rows) > samples:
        pick = np.linspace(0, len(rows) - 1, samples).round().astype(int)
        rows, cols = rows[pick], cols[pick]
    contour = np.stack([cols + 0.5, rows + 0.5], -1).astype(np.float64)
    return SilhouetteTarget(outside=torch.as_tensor(outside, dtype=dtype, device=device),
                            contour=torch.as_tensor(contour, dtype=dtype, device=device), height_px=float(height_px))


def person_targets(masks: Sequence[np.ndarray | None], vertices_uv: Sequence[np.ndarray],
                   depths: Sequence[float], box_pad: float = 0.15, device=None,
                   dtype=torch.float32) -> list[SilhouetteTarget | None]:
    """Each person's silhouette target in one photo.

    A person's own silhouette is their mask (> 0.5), kept only where (a) the pixel is nearer to
    their projected body than to any other person's whose mask also covers it (a crop's mask may
    show a neighbour too) and (b) inside their projected body's box grown by `box_pad` of its
    diagonal (a single-person mask may hold someone else far off). The allowed region adds the
    masks of people nearer to the camera (they may hide this one); other people's masks are
    `foreign` for the contour.

    Args:
        masks: per person an (H, W) float mask in [0, 1] (MediaPipe's segmentation), or None.
            One photo-wide mask may be passed for everyone: the nearest-body rule splits it.
        vertices_uv: per person (V, 2) the current fit's projected vertices, pixels.
        depths: per person the body's depth (metres; smaller is nearer).
    Returns:
        per person a SilhouetteTarget or None (no mask, or nothing of it left).
    """
    n = len(masks)
    if len(vertices_uv) != n or len(depths) != n:
        raise InputError(f"need one projected body and depth per mask: {n} masks, {len(vertices_uv)} bodies, "
                         f"{len(depths)} depths")
    shapes = {np.shape(m) for m in masks if m is not None}
    if not shapes:
        return [None] * n
    if len(shapes) > 1:
        raise InputError(f"the masks of one photo must have one size, got {sorted(shapes)}")
    H, W = shapes.pop()
    on = [None if m is None else np.asarray(m) > 0.5 for m in masks]
    # distance from every pixel to each person's projected vertices (the vertices are dense
    # enough on the mesh that their pixels stand for the body's projection)
    near = np.empty((n, H, W), np.float32)
    boxes = []
    for i, uv in enumerate(vertices_uv):
        uv = np.asarray(uv, dtype=np.float64)
        ok = np.isfinite(uv).all(-1)
        col = np.floor(uv[ok, 0]).astype(int)
        row = np.floor(uv[ok, 1]).astype(int)
        inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
        hit = np.zeros((H, W), bool)
        hit[row[inside], col[inside]] = True
        near[i] = ndimage.distance_transform_edt(~hit) if hit.any() else np.inf
        lo, hi = uv[ok].min(0), uv[ok].max(0)
        boxes.append((lo, hi))
    covered = np.stack([m if m is not None else np.zeros((H, W), bool) for m in on])
    nearest = np.where(covered, near, np.inf).argmin(0)
    out: list[SilhouetteTarget | None] = []
    for i in range(n):
        if on[i] is None:
            out.append(None)
            continue
        lo, hi = boxes[i]
        pad = box_pad * float(np.hypot(*(hi - lo)))
        x0, y0 = np.floor(lo - pad).astype(int)
        x1, y1 = np.ceil(hi + pad).astype(int)
        box = np.zeros((H, W), bool)
        box[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = True
        own = on[i] & (nearest == i) & box
        others = [j for j in range(n) if j != i and on[j] is not None]
        front = [j for j in others if depths[j] < depths[i]]
        allowed = np.any([on[j] for j in front], axis=0) if front else None
        # an outline point next to masked pixels that are not this person's own (a neighbour, a
        # part cut off by the box) is an occlusion or a cut, not the body's edge
        foreign = (on[i] | (np.any([on[j] for j in others], axis=0) if others else False)) & ~own
        # the body's size in the picture: the larger side of its box (a lying body is wide, not tall)
        size = max(float(np.max(hi - lo)), 1.0)
        out.append(make_target(own, height_px=size, allowed=allowed, foreign=foreign, device=device, dtype=dtype))
    return out


def _sample(field: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear values of an (H, W) field at (N, 2) pixel positions (centres at +0.5), 0 outside
    the image; differentiable in uv."""
    H, W = field.shape
    # align_corners=True: -1 and 1 are the first and last pixel centres (0.5 and W - 0.5)
    gx = (uv[:, 0] - 0.5) / max(W - 1, 1) * 2 - 1
    gy = (uv[:, 1] - 0.5) / max(H - 1, 1) * 2 - 1
    grid = torch.stack([gx, gy], -1).view(1, 1, -1, 2).to(field.dtype)
    val = torch.nn.functional.grid_sample(field[None, None], grid, mode="bilinear", padding_mode="zeros",
                                          align_corners=True)
    return val.view(-1).to(uv.dtype)


def _cauchy(r: torch.Tensor, scale: float) -> torch.Tensor:
    return scale * scale * torch.log1p((r / scale).square())


@dataclass
class MeshSampling:
    """Which vertices the terms read, fixed per body.

    area: (V,) each vertex's share of the rest mesh's surface (a third of its faces' areas),
        summing to 1: the inside term is an area average, so the dense hands and face weigh
        what their skin covers, not what their vertex count is.
    spread: (M,) indices of vertices about SPREAD_M apart on the rest mesh: the candidates for
        the coverage term's nearest vertex (all 13718 of anny's against 400 contour points
        cost more than the body's forward pass).
    """

    area: torch.Tensor
    spread: torch.Tensor


#: spacing (metres, rest mesh) of the vertices the coverage term picks its nearest from
SPREAD_M = 0.02


_SAMPLINGS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def mesh_sampling(body, spacing: float = SPREAD_M) -> MeshSampling:
    """The body's MeshSampling (rest pose, mean shape), computed once per body and spacing."""
    cached = _SAMPLINGS.setdefault(body, {})
    if spacing not in cached:
        with torch.no_grad():
            v = body(vertices=True, keypoint_set=None).vertices[0].detach().cpu().double().numpy()
        faces = np.asarray(body.faces.cpu() if torch.is_tensor(body.faces) else body.faces, dtype=np.int64)
        a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
        face_area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1)
        area = np.bincount(faces.reshape(-1), weights=np.repeat(face_area / 3, 3), minlength=len(v))
        cells = np.floor(v / spacing).astype(np.int64)
        cells -= cells.min(0)
        key = (cells[:, 0] * (cells[:, 1].max() + 1) + cells[:, 1]) * (cells[:, 2].max() + 1) + cells[:, 2]
        _, first = np.unique(key, return_index=True)
        cached[spacing] = MeshSampling(
            area=torch.as_tensor(area / area.sum(), dtype=body.dtype, device=body.device),
            spread=torch.as_tensor(np.sort(first), device=body.device))
    return cached[spacing]


def silhouette_terms(target: SilhouetteTarget, uv: torch.Tensor, pix_scale: float, keypoints: int,
                     weights: SilhouetteWeights = SilhouetteWeights(), sampling: MeshSampling | None = None,
                     nearest: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """One frame's silhouette terms (scalars): {"inside", "coverage"}, and "nearest".

    Args:
        target: the frame's SilhouetteTarget.
        uv: (V, 2) projected vertices, pixels.
        pix_scale: F_REF / focal (reference pixels per pixel).
        keypoints: K, the keypoint count the weights are stated per (module docstring).
        sampling: the body's MeshSampling (None: every vertex alike).
        nearest: (N,) each contour point's nearest vertex from an earlier call (None: found now).
    Returns:
        {"inside": (), "coverage": (), "nearest": (N,) long, the vertices the coverage read}.
    """
    h = target.height_px
    d = _sample(target.outside, uv)
    r_in = (d - weights.inside_margin * h).clamp_min(0.0) * pix_scale
    rho = _cauchy(r_in, weights.inside_robust_px)
    mean_in = rho.mean() if sampling is None else (sampling.area.to(rho) * rho).sum()
    terms = {"inside": weights.inside * keypoints * mean_in}
    b = target.contour.to(uv.dtype)
    if len(b) and weights.coverage > 0:
        if nearest is None:
            with torch.no_grad():
                pool = uv.detach() if sampling is None else uv.detach()[sampling.spread]
                nearest = torch.cdist(b, pool).argmin(1)
                if sampling is not None:
                    nearest = sampling.spread[nearest]
        gap = (b - uv[nearest]).norm(dim=-1)
        r_cov = (gap - weights.coverage_margin * h).clamp_min(0.0) * pix_scale
        terms["coverage"] = weights.coverage * keypoints * _cauchy(r_cov, weights.coverage_robust_px).mean()
    else:
        terms["coverage"] = uv.new_zeros(())
    terms["nearest"] = nearest
    return terms


#: L-BFGS iterations of the silhouette stage when none are given
DEFAULT_STEPS = 15
FREE_PARAMETERS = ("pose", "translation", "scale", "shape")
#: what the stage moves when not told: pose and placement. With the shape (or the scale) free too
#: the coverage term fits the body to the clothes: on basketball1/2's right-hand player the rest
#: volume grew 13-15 % for +0.01 IoU more (BENCHMARKS.md, "Silhouette term")
DEFAULT_FREE = ("pose", "translation")
#: the coverage term's contour-to-vertex pairs are found again every this many steps (the
#: body moves a few pixels in between; the distances themselves are exact every step)
NEAREST_REFRESH = 5


def refine_silhouette(
    fit: Fit,
    keypoints,
    confidence,
    keypoints2d,
    camera,
    targets: Sequence[SilhouetteTarget | None],
    steps: int = DEFAULT_STEPS,
    weights: SilhouetteWeights | None = None,
    refine_weights: RefineWeights | None = None,
    free: Sequence[str] = DEFAULT_FREE,
    return_history: bool = False,
) -> Fit:
    """A short L-BFGS stage after the keypoint refinement: the keypoint terms and priors of
    kama.refine plus the silhouette terms, on the full mesh.

    Args:
        fit: the refined Fit (batch B), start of the stage.
        keypoints, confidence, keypoints2d, camera: the refinement's targets (kama.refine.refine).
        targets: per frame a SilhouetteTarget or None (that frame is returned as it was).
        steps: L-BFGS iterations (0: the fit unchanged; at most 1.25 x as many evaluations).
        weights: SilhouetteWeights (None: the defaults).
        refine_weights: the keypoint terms' and priors' weights (None: those of the body's
            default solver, as kama.refine.refine uses).
        free: which of "pose", "translation", "scale", "shape" move (the others stay the start's).
        return_history: record per evaluation the mean of each term in `extras["silhouette_history"]`.
    Returns:
        A new Fit; `extras["silhouette"]` lists per frame whether the stage ran on it.
    """
    B = fit.pose.shape[0]
    if len(targets) != B:
        raise InputError(f"need one silhouette target (or None) per frame: {B} frames, {len(targets)} targets")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise InputError(f"steps must be an int >= 0, got {steps!r}")
    free = tuple(free)
    unknown = set(free) - set(FREE_PARAMETERS)
    if unknown or not free:
        raise InputError(f"free must name some of {', '.join(FREE_PARAMETERS)}, got {list(free)}")
    weights = weights or SilhouetteWeights()
    body = fit.body
    refine_weights = refine_weights or default_weights(default_solver(body))
    problem = set_up(fit, keypoints, confidence, keypoints2d, camera, weights=refine_weights)
    if not problem.use2d:
        raise InputError("the silhouette stage needs the 2D keypoints and the camera")
    active = [i for i, t in enumerate(targets) if t is not None]
    start = State(fit.pose.detach().clone(), fit.shape.detach().clone(), fit.scale.detach().clone(),
                  fit.translation.detach().clone())
    history: list = []
    state = start
    if active and steps:
        sub = _sub_problem(problem, active)
        idx = torch.tensor(active, device=body.device)
        moved = _solve(sub, State(*(x[idx] for x in (start.pose, start.shape, start.scale, start.translation))),
                       [targets[i] for i in active], steps, weights, free, history if return_history else None)
        state = State(*(x.index_copy(0, idx, y) for x, y in zip(
            (start.pose, start.shape, start.scale, start.translation),
            (moved.pose, moved.shape, moved.scale, moved.translation))))
    extras = dict(fit.extras)
    extras["silhouette"] = [t is not None and steps > 0 for t in targets]
    if return_history:
        extras["silhouette_history"] = history
    return make_fit(problem, state, method=f"{fit.method} + silhouette ({steps} L-BFGS it)", extras=extras,
                    template=fit)


def _sub_problem(problem, frames: list[int]):
    """The problem restricted to some frames (a shallow copy with the per-frame tensors indexed)."""
    idx = torch.tensor(frames, device=problem.x.device)
    per_frame = {k: getattr(problem, k)[idx] for k in ("x", "c", "valid", "u", "c2", "cam", "pix_scale")}
    return dataclasses.replace(problem, **per_frame)


def _solve(problem, start: State, targets, steps, weights, free_names, history) -> State:
    body, bones = problem.body, problem.bones
    K = problem.x.shape[1]
    pose0 = start.pose.detach()
    free = pose0[:, bones].clone().requires_grad_("pose" in free_names)
    shape = start.shape.detach().clone().requires_grad_("shape" in free_names)
    log_scale = start.scale.detach().clamp_min(1e-3).log().clone().requires_grad_("scale" in free_names)
    trans = start.translation.detach().clone().requires_grad_("translation" in free_names)
    params = [p for p in (free, trans, log_scale, shape) if p.requires_grad]
    bounds = body.shape_bounds
    R0 = roma.rotvec_to_rotmat(pose0)
    pix = problem.pix_scale.view(-1).tolist()
    sampling = mesh_sampling(body)
    nearest = [None] * len(targets)
    with torch.no_grad():
        # the bone alignments follow the shape by a fraction of a degree over a few steps: held
        # (the final Fit's keypoints are exact, kama.refine.make_fit)
        alignment = body.bone_alignment(body.blend_coefficients(shape))

    def objective():
        nonlocal nearest
        pose = pose0.index_copy(1, bones, free)
        R = R0.index_copy(1, bones, roma.rotvec_to_rotmat(free))
        out = body(pose=R, pose_is_rotmat=True, shape=shape, scale=log_scale.exp(), translation=trans,
                   vertices=True, keypoint_set=problem.keypoint_set, alignment=alignment)
        terms = loss_terms(problem, pose, out.keypoints, shape)
        uv = perspective(out.vertices, problem.cam)
        per_frame = [silhouette_terms(t, uv[b], pix[b], K, weights, sampling, nearest[b])
                     for b, t in enumerate(targets)]
        nearest = [f["nearest"] for f in per_frame]
        for name in ("inside", "coverage"):
            terms[name] = torch.stack([f[name] for f in per_frame])
        return terms

    def record(terms):
        if history is not None:
            history.append({k: float(v.detach().mean()) for k, v in terms.items()})

    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=NEAREST_REFRESH, max_eval=int(NEAREST_REFRESH * 1.25),
                            history_size=10, line_search_fn="strong_wolfe", tolerance_grad=1e-9, tolerance_change=1e-9)

    def closure():
        opt.zero_grad(set_to_none=True)
        terms = objective()
        total = sum(t.sum() for t in terms.values())
        total.backward()
        record(terms)
        return total

    # the contour-to-vertex pairs are found again between rounds of NEAREST_REFRESH iterations,
    # never inside one: a line search whose trial points met another objective (pairs found
    # anew at an evaluation count) could end without progress, which stopped L-BFGS altogether
    # on some vector units (25 steps left a body at IoU 0.63 there, 0.89 elsewhere)
    done = 0
    while done < steps:
        n = min(NEAREST_REFRESH, steps - done)
        opt.param_groups[0].update(max_iter=n, max_eval=max(n, int(n * 1.25)))
        nearest = [None] * len(targets)
        opt.step(closure)
        done += n
    if bounds is not None:
        with torch.no_grad():
            shape.clamp_(bounds[:, 0], bounds[:, 1])
    return State(pose0.index_copy(1, bones, free.detach()), shape.detach(), log_scale.exp().detach(), trans.detach())


__all__ = [
    "CONTOUR_SAMPLES", "DEFAULT_STEPS", "MeshSampling", "NEAREST_REFRESH", "SPREAD_M", "SilhouetteTarget",
    "SilhouetteWeights", "make_target", "mesh_sampling", "person_targets",
    "refine_silhouette", "silhouette_terms",
]
