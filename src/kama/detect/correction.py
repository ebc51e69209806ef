"""A learned correction from BlazePose's 33 landmarks to anny's kama26 keypoints.

BlazePose's landmarks are not where the body model's keypoints are: its hips sit higher and
wider than anny's hip joints, its ears and shoulders are surface points, and it has no head top
or small toes. Copying landmarks onto kama26 names (kama.keypoints.conventions, "blazepose33")
therefore biases the articulation. This module learns, per kama26 keypoint k, a small linear map
from a few neighbouring landmarks to the keypoint, expressed in a body-aligned frame so that it
turns with the body:

    y_k = sum_j W_kj z_j + b_k,     z_j = F^T (l_j - o),     x_k = o + F y_k

F (3 x 3, columns = frame axes) and o are built from landmarks of the same detection: the torso
frame (origin mid-hip, x = right hip -> left hip, y = down the spine, z = x cross y), the head
frame (origin mid-ear, x = right ear -> left ear, z = backwards from the nose) or a foot frame
(origin ankle, z = toe -> heel, x = subject's left). W_kj are full 3 x 3 blocks, b_k a 3-vector
(metres). Fitting is ridge regression pulling W toward the plain mapping (identity on the copied
landmark, 1/2 + 1/2 for means) with an outlier-trimmed second pass; see `fit_correction`.

The coefficients shipped in kama/data/blazepose_kama26_correction.npz were fitted on synthetic
renders of random anny bodies detected by BlazePose itself (`synthetic_detections`); the script
scripts/make_blazepose_correction.py regenerates them and prints the held-out errors quoted in
BENCHMARKS.md ("Image front end"). All arrays are numpy, batched over a leading axis B.

The hand points of kama26+hands (`hand_points`) are not learned: each is BlazePose's own pinky,
index or thumb landmark moved by the offset from BlazePose's wrist to the corrected wrist, so the
hand keeps the shape and turn BlazePose sees and hangs from the wrist the articulation fits.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib

import numpy as np

from kama.detect.blazepose import BLAZEPOSE33_NAMES
from kama.io import atomic_path
from kama.keypoints import HAND_NAMES, get_keypoint_set
from kama.keypoints.conventions import convert

log = logging.getLogger(__name__)

DATA_FILE = pathlib.Path(__file__).resolve().parent.parent / "data" / "blazepose_kama26_correction.npz"
FORMAT = "kama-blazepose-correction-1"

_L = {n: i for i, n in enumerate(BLAZEPOSE33_NAMES)}
FRAMES = ("torso", "head", "left_foot", "right_foot")


def _side(s: str) -> dict:
    o = "right" if s == "left" else "left"
    return {
        f"{s}_eye": ("head", (f"{s}_eye", f"{s}_eye_inner", f"{s}_eye_outer", "nose")),
        f"{s}_ear": ("head", (f"{s}_ear", f"{s}_eye_outer", "nose", f"{o}_ear")),
        f"{s}_shoulder": ("torso", (f"{s}_shoulder", f"{o}_shoulder", f"{s}_elbow", f"{s}_hip")),
        f"{s}_elbow": ("torso", (f"{s}_elbow", f"{s}_shoulder", f"{s}_wrist")),
        f"{s}_wrist": ("torso", (f"{s}_wrist", f"{s}_elbow", f"{s}_index", f"{s}_pinky", f"{s}_thumb")),
        f"{s}_hip": ("torso", (f"{s}_hip", f"{o}_hip", f"{s}_knee", f"{s}_shoulder")),
        f"{s}_knee": ("torso", (f"{s}_knee", f"{s}_hip", f"{s}_ankle")),
        f"{s}_ankle": (f"{s}_foot", (f"{s}_ankle", f"{s}_knee", f"{s}_heel", f"{s}_foot_index")),
        f"{s}_heel": (f"{s}_foot", (f"{s}_heel", f"{s}_ankle", f"{s}_foot_index")),
        f"{s}_big_toe": (f"{s}_foot", (f"{s}_foot_index", f"{s}_heel", f"{s}_ankle")),
        f"{s}_small_toe": (f"{s}_foot", (f"{s}_foot_index", f"{s}_heel", f"{s}_ankle")),
    }


# kama26 name -> (frame, input landmarks). The first input is the one the plain mapping copies
# (for head_top / small toes, which BlazePose lacks, the ridge prior starts from it).
SPEC: dict[str, tuple[str, tuple[str, ...]]] = {
    "nose": ("head", ("nose", "left_eye_inner", "right_eye_inner", "mouth_left", "mouth_right")),
    "neck": ("torso", ("left_shoulder", "right_shoulder", "nose", "left_ear", "right_ear")),
    "mid_hip": ("torso", ("left_hip", "right_hip", "left_knee", "right_knee", "left_shoulder", "right_shoulder")),
    "head_top": ("head", ("left_ear", "right_ear", "nose", "left_eye", "right_eye")),
    **_side("left"),
    **_side("right"),
}

# The plain mapping as prior weights: how much each input counts in the uncorrected keypoint.
_MEANS = {"neck": ("left_shoulder", "right_shoulder"), "mid_hip": ("left_hip", "right_hip"),
          "head_top": ("left_ear", "right_ear")}


def _prior_weights(name: str, inputs) -> np.ndarray:
    if name in _MEANS:
        return np.array([0.5 if i in _MEANS[name] else 0.0 for i in inputs])
    w = np.zeros(len(inputs))
    w[0] = 1.0
    return w


def _kama26_names():

    return get_keypoint_set("kama26").names


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-9), n[..., 0] > 1e-6


def _frame_from(origin, x_dir, z_hint) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right-handed frame with x along x_dir and z as close to z_hint as orthogonality allows.

    Returns origin (B, 3), F (B, 3, 3) with the axes as columns, ok (B,) False where degenerate
    (then F is the identity, i.e. camera axes)."""
    x, ok1 = _unit(x_dir)
    z = z_hint - (z_hint * x).sum(-1, keepdims=True) * x
    z, ok2 = _unit(z)
    y = np.cross(z, x)
    F = np.stack([x, y, z], axis=-1)
    ok = ok1 & ok2 & np.isfinite(F).all((-1, -2))
    F = np.where(ok[:, None, None], F, np.eye(3))
    return origin, F, ok


def body_frames(landmarks3d: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The body-aligned frames of a batch of BlazePose detections.

    Args:
        landmarks3d: (B, 33, 3) metres, camera axes (x right, y down, z forward).
    Returns:
        frame name -> (origin (B, 3), F (B, 3, 3) axes as columns, ok (B,)).
    """
    P = landmarks3d
    lh, rh, ls, rs = P[:, _L["left_hip"]], P[:, _L["right_hip"]], P[:, _L["left_shoulder"]], P[:, _L["right_shoulder"]]
    mid_hip, mid_sh = 0.5 * (lh + rh), 0.5 * (ls + rs)
    down = mid_hip - mid_sh
    # torso: x to the subject's left, y down the spine, z = x cross y (out of the subject's back)
    x_t, _ = _unit(lh - rh)
    y_t = down - (down * x_t).sum(-1, keepdims=True) * x_t
    frames = {"torso": _frame_from(mid_hip, lh - rh, np.cross(x_t, y_t))}
    le, re, nose = P[:, _L["left_ear"]], P[:, _L["right_ear"]], P[:, _L["nose"]]
    mid_ear = 0.5 * (le + re)
    frames["head"] = _frame_from(mid_ear, le - re, mid_ear - nose)
    for s in ("left", "right"):
        ank, heel, toe = P[:, _L[f"{s}_ankle"]], P[:, _L[f"{s}_heel"]], P[:, _L[f"{s}_foot_index"]]
        fwd = toe - heel
        up = ank - heel
        frames[f"{s}_foot"] = _frame_from(ank, np.cross(up, fwd), -fwd)
    return frames


@dataclasses.dataclass
class Correction:
    """Fitted per-keypoint maps (see the module docstring).

    inputs: (26, M) landmark indices (padded with 0, see `mask`); mask: (26, M) bool;
    frame: (26,) index into FRAMES; coef: (26, 3 M + 1, 3): rows 3 j .. 3 j + 2 are W_kj^T,
    the last row is b_k (metres); ridge: the ridge weight used; info: fitting metadata.
    """

    inputs: np.ndarray
    mask: np.ndarray
    frame: np.ndarray
    coef: np.ndarray
    ridge: float = 0.0
    info: dict = dataclasses.field(default_factory=dict)

    # ------------------------------------------------------------ applying
    def features(self, landmarks3d: np.ndarray) -> tuple[np.ndarray, list]:
        """(B, 26, 3 M + 1) frame-local inputs and the frames used per keypoint."""
        P = np.asarray(landmarks3d, dtype=np.float64)
        frames = body_frames(P)
        B = P.shape[0]
        K, M = self.inputs.shape
        feats = np.zeros((B, K, 3 * M + 1))
        used = []
        for k in range(K):
            o, F, ok = frames[FRAMES[self.frame[k]]]
            z = np.einsum("bji,bmj->bmi", F, P[:, self.inputs[k]] - o[:, None])  # F^T (l - o)
            z = np.where(self.mask[k][None, :, None], z, 0.0)
            feats[:, k, : 3 * M] = z.reshape(B, 3 * M)
            feats[:, k, -1] = 1.0
            used.append((o, F, ok))
        return feats, used

    def apply(self, landmarks3d: np.ndarray) -> np.ndarray:
        """Corrected kama26 keypoints.

        Args:
            landmarks3d: (B, 33, 3) or (33, 3) BlazePose world landmarks (metres, camera axes).
        Returns:
            (B, 26, 3) (or (26, 3)) keypoints in the same frame and units; rows where a body
            frame is degenerate fall back to the plain mapping.
        """
        P = np.asarray(landmarks3d, dtype=np.float64)
        single = P.ndim == 2
        if single:
            P = P[None]
        if P.ndim != 3 or P.shape[1:] != (33, 3):
            raise ValueError(f"landmarks3d must be (B, 33, 3) BlazePose landmarks, got {P.shape}")
        feats, used = self.features(P)
        out = np.empty((P.shape[0], self.inputs.shape[0], 3))
        plain = plain_kama26(P)
        for k, (o, F, ok) in enumerate(used):
            y = feats[:, k] @ self.coef[k]  # (B, 3) in the frame
            x = o + np.einsum("bij,bj->bi", F, y)
            fallback = ~ok | ~np.isfinite(x).all(-1)
            x[fallback] = plain[fallback, k]
            out[:, k] = x
        return out[0] if single else out

    def confidence(self, visibility: np.ndarray) -> np.ndarray:
        """(B, 26) confidences from (B, 33) visibilities: the plain mapping's where it has the
        keypoint, else the minimum over the map's inputs (head top, small toes)."""
        vis = np.asarray(visibility, dtype=np.float64)
        single = vis.ndim == 1
        if single:
            vis = vis[None]
        base = plain_confidence(vis)
        derived = np.where(self.mask[None], vis[:, self.inputs], np.inf).min(-1)
        out = np.where(base > 0, base, derived)
        return out[0] if single else out

    # ------------------------------------------------------------ files
    def save(self, path) -> pathlib.Path:
        import json


        path = pathlib.Path(path)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(
                    fh, format=np.array(FORMAT), inputs=self.inputs, mask=self.mask, frame=self.frame,
                    coef=self.coef, ridge=np.array(self.ridge), info=np.array(json.dumps(self.info)),
                    keypoints=np.array(list(_kama26_names())), frames=np.array(FRAMES),
                )
        return path

    @classmethod
    def load(cls, path=None) -> "Correction":
        import json

        path = pathlib.Path(path or DATA_FILE)
        if not path.is_file():
            raise FileNotFoundError(f"BlazePose correction file not found: {path}")
        with np.load(path, allow_pickle=False) as d:
            if "format" not in d or str(d["format"]) != FORMAT:
                raise ValueError(f"{path} is not a {FORMAT} file")
            c = cls(
                inputs=d["inputs"].astype(np.int64), mask=d["mask"].astype(bool), frame=d["frame"].astype(np.int64),
                coef=d["coef"].astype(np.float64), ridge=float(d["ridge"]), info=json.loads(str(d["info"])),
            )
        K, M = c.inputs.shape
        if K != 26 or c.coef.shape != (K, 3 * M + 1, 3) or c.mask.shape != (K, M) or c.frame.shape != (K,):
            raise ValueError(f"{path}: inconsistent array shapes")
        return c


_DEFAULT: list = []


def default_correction() -> Correction:
    """The shipped correction (loaded once)."""
    if not _DEFAULT:
        _DEFAULT.append(Correction.load(DATA_FILE))
    return _DEFAULT[0]


def plain_kama26(landmarks3d: np.ndarray) -> np.ndarray:
    """(B, 26, 3) the uncorrected mapping (NaN for head top and small toes)."""
    p, _ = convert(np.asarray(landmarks3d, dtype=np.float64), None, source="blazepose33", target="kama26")
    return p


def plain_confidence(visibility: np.ndarray) -> np.ndarray:

    vis = np.asarray(visibility, dtype=np.float64)
    _, c = convert(np.zeros(vis.shape + (3,)), vis, source="blazepose33", target="kama26")
    return c


def _layout() -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    names = _kama26_names()
    M = max(len(SPEC[n][1]) for n in names)
    inputs = np.zeros((len(names), M), dtype=np.int64)
    mask = np.zeros((len(names), M), dtype=bool)
    frame = np.zeros(len(names), dtype=np.int64)
    priors = []
    for k, n in enumerate(names):
        f, ins = SPEC[n]
        inputs[k, : len(ins)] = [_L[i] for i in ins]
        mask[k, : len(ins)] = True
        frame[k] = FRAMES.index(f)
        priors.append(_prior_weights(n, ins))
    return inputs, mask, frame, priors


def identity_correction() -> Correction:
    """A Correction that reproduces the plain mapping (head top = mid-ear, small toe = big toe)."""
    inputs, mask, frame, priors = _layout()
    K, M = inputs.shape
    coef = np.zeros((K, 3 * M + 1, 3))
    for k in range(K):
        for j, w in enumerate(priors[k]):
            coef[k, 3 * j : 3 * j + 3] = w * np.eye(3)
    return Correction(inputs, mask, frame, coef, 0.0, {"kind": "identity"})


def fit_correction(
    landmarks3d: np.ndarray,
    targets: np.ndarray,
    ridge: float = 1e-2,
    trim: float = 3.0,
    offset_only: bool = False,
) -> Correction:
    """Least-squares fit of the per-keypoint maps.

    Args:
        landmarks3d: (N, 33, 3) BlazePose world landmarks (metres, camera axes, root-relative).
        targets: (N, 26, 3) the true kama26 keypoints in the same frame, up to one translation
            per sample (see `align_targets` / `SyntheticSet.targets`).
        ridge: weight (per sample, metres^2 of feature variance) pulling W toward the plain
            mapping; it scales with N so the same value works for any data size.
        trim: after a first fit, samples whose residual exceeds `trim` x the median residual of
            that keypoint (left-right swaps, failed detections) are dropped and the fit repeated.
        offset_only: keep W at the plain mapping and fit only the frame offset b.
    Returns:
        Correction.
    """
    P = np.asarray(landmarks3d, dtype=np.float64)
    T = np.asarray(targets, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (33, 3) or T.shape != (P.shape[0], 26, 3):
        raise ValueError(f"need landmarks3d (N, 33, 3) and targets (N, 26, 3), got {P.shape} and {T.shape}")
    N = P.shape[0]
    if N < 10:
        raise ValueError(f"need at least 10 samples to fit a correction, got {N}")
    corr = identity_correction()
    feats, used = corr.features(P)
    K, M = corr.inputs.shape
    D = 3 * M + 1
    kept_frac = []
    for k in range(K):
        o, F, ok = used[k]
        y = np.einsum("bji,bj->bi", F, T[:, k] - o)  # target in the frame
        X = feats[:, k]
        keep = ok & np.isfinite(X).all(-1) & np.isfinite(y).all(-1)
        prior = corr.coef[k].copy()
        active = np.concatenate([np.repeat(corr.mask[k], 3), [True]])
        for _round in range(2):
            if offset_only:
                coef = prior.copy()
                coef[-1] = (y[keep] - X[keep] @ prior).mean(0)
            else:
                coef = _ridge(X[keep][:, active], y[keep], prior[active], ridge * keep.sum())
                full = np.zeros((D, 3))
                full[active] = coef
                coef = full
            r = np.linalg.norm(X @ coef - y, axis=-1)
            if _round == 0 and trim:
                keep = keep & (r <= trim * np.median(r[keep]))
        corr.coef[k] = coef
        kept_frac.append(float(keep.mean()))
    corr.ridge = float(ridge)
    corr.info = {"kind": "offset" if offset_only else "linear", "samples": int(N), "ridge": float(ridge),
                 "trim": float(trim), "kept_fraction_min": min(kept_frac)}
    return corr


def _ridge(X, y, prior, lam):
    """argmin |X c - y|^2 + lam |c[:-1] - prior[:-1]|^2 (the bias, the last row, is free)."""
    D = X.shape[1]
    reg = np.eye(D) * lam
    reg[-1, -1] = 0.0
    A = X.T @ X + reg
    b = X.T @ y + reg @ prior
    return np.linalg.solve(A, b)


# ------------------------------------------------------------------- evaluation and data
def keypoint_errors(pred: np.ndarray, targets: np.ndarray, align: str = "translation") -> np.ndarray:
    """(N, K) distances (mm) after aligning each pred frame onto its target.

    align: "translation" (optimal shift over the keypoints both have) or "similarity"
    (Procrustes rotation + scale + shift). NaN where pred or target is missing.
    """
    pred = np.asarray(pred, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    ok = np.isfinite(pred).all(-1) & np.isfinite(targets).all(-1)
    out = np.full(ok.shape, np.nan)
    for n in range(pred.shape[0]):
        a, b = pred[n, ok[n]], targets[n, ok[n]]
        if align == "similarity":
            ma, mb = a.mean(0), b.mean(0)
            U, S, Vt = np.linalg.svd((b - mb).T @ (a - ma))
            d = np.sign(np.linalg.det(U @ Vt))
            R = U @ np.diag([1, 1, d]) @ Vt
            s = (S * [1, 1, d]).sum() / ((a - ma) ** 2).sum()
            a = s * (a - ma) @ R.T + mb
        elif align == "translation":
            a = a - a.mean(0) + b.mean(0)
        else:
            raise ValueError(f"align must be 'translation' or 'similarity', got {align!r}")
        out[n, ok[n]] = np.linalg.norm(a - b, axis=-1) * 1000.0
    return out


def align_targets(keypoints: np.ndarray, plain: np.ndarray) -> np.ndarray:
    """(N, 26, 3) `keypoints` translated so that their centroid over the keypoints present in
    `plain` (N, 26, 3; NaN = missing) matches plain's centroid."""
    common = np.isfinite(plain).all(-1) & np.isfinite(keypoints).all(-1)
    w = common[..., None].astype(np.float64)
    c_true = (np.nan_to_num(keypoints) * w).sum(1) / w.sum(1)
    c_plain = (np.nan_to_num(plain) * w).sum(1) / w.sum(1)
    return keypoints - c_true[:, None] + c_plain[:, None]


def hand_points(landmarks: np.ndarray, visibility: np.ndarray, wrists: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """kama26+hands' six hand points (HAND_NAMES order) from BlazePose's hand landmarks.

    Args:
        landmarks: (..., 33, D) BlazePose landmarks (D = 3: metres, D = 2: pixels).
        visibility: (..., 33) in [0, 1].
        wrists: (..., 2, D) the (corrected) kama26 right and left wrists in the same frame.
    Returns:
        points (..., 6, D): each hand landmark plus (kama26 wrist - BlazePose wrist) of its side;
        confidence (..., 6): the landmark's visibility (NaN points get 0).
    """
    P = np.asarray(landmarks, dtype=np.float64)
    vis = np.asarray(visibility, dtype=np.float64)
    W = np.asarray(wrists, dtype=np.float64)
    if P.shape[-2] != 33 or vis.shape != P.shape[:-1] or W.shape != P.shape[:-2] + (2, P.shape[-1]):
        raise ValueError(f"need landmarks (..., 33, D), visibility (..., 33), wrists (..., 2, D); got "
                         f"{P.shape}, {vis.shape}, {W.shape}")
    side = [0 if n.startswith("right") else 1 for n in HAND_NAMES]
    own = P[..., [_L[f"{('right', 'left')[s]}_wrist"] for s in side], :]
    hand = P[..., [_L[n] for n in HAND_NAMES], :] + (W[..., side, :] - own)
    conf = vis[..., [_L[n] for n in HAND_NAMES]]
    conf = np.where(np.isfinite(hand).all(-1), conf, 0.0)
    return hand, conf
