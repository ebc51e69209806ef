"""BlazePose on a video: MediaPipe's tracking mode (static_image_mode=False), one graph per clip.

In tracking mode the person detector runs only when there is no track: every later frame crops
around the landmarks of the frame before, so the model follows one person through the clip
(instead of re-picking "the most prominent" person each frame, which can jump between people),
and MediaPipe's landmark filter (smooth_landmarks) damps the frame-to-frame jitter using the
frames' timestamps. A frame where the landmark model loses the person gives no detection; the
next frame runs the person detector again.

    with VideoTracker() as tracker:
        for t, rgb in frames:
            det = tracker.track(rgb, t)     # Detection or None

The graph's state is per clip: use a fresh VideoTracker for each video (graphs are not shared
with kama.detect.blazepose's cache of static-image graphs).

MediaPipe's tracker decides whom it follows (the person detector's most prominent person when it
(re)starts a track). PersonFollower follows a chosen one instead: the people on the first frame
where anyone is found are numbered as kama.detect.people.detect_people numbers a photo's (by
visible box area, largest first: the numbering of `kama image`'s person<I>_ files), and person I
is followed: each later frame runs detect_people on a square crop around the person's predicted
box (FOLLOW_EXPAND times the body's recent size; the crop's landmarks are moved back to the
frame's pixels, the world landmarks are metric about the hips and stay as they are) and keeps
the crop's person whose box overlaps the prediction most; when the person is lost (nobody in
the crop, or a jump of more than a body size) the whole frame is searched for the person
nearest the last box, within a distance that grows with the time since they were seen. No
landmark filter runs across frames (the fit's temporal smoothing does that).

    with PersonFollower(1) as follower:
        for t, rgb in frames:
            det = follower.track(rgb, t)    # Detection (full-frame pixels) or None
    follower.candidates                     # the numbered people's boxes on the first frame
"""

from __future__ import annotations

import logging

import numpy as np

from kama.detect.blazepose import _THRESHOLDS, Detection, _as_rgb, _stderr_to_log, detection_from, mediapipe_pose_module
from kama.detect.people import Person, _iou, detect_people
from kama.errors import InputError

log = logging.getLogger(__name__)


class VideoTracker:
    """One MediaPipe Pose graph in tracking mode, fed the frames of one clip in order.

    Args:
        model_complexity: 1 ("full", shipped in the wheel); 0 / 2 need the lite / heavy files.
        smooth: MediaPipe's landmark filter across frames (smooth_landmarks).
        segmentation: also return the person mask per frame (costs time; off by default).
        min_detection_confidence, min_tracking_confidence: MediaPipe's thresholds (its defaults).
    """

    def __init__(self, model_complexity: int = 1, smooth: bool = True, segmentation: bool = False,
                 min_detection_confidence: float = _THRESHOLDS[0],
                 min_tracking_confidence: float = _THRESHOLDS[1]) -> None:
        mp = mediapipe_pose_module(model_complexity, "video")
        self.segmentation = segmentation
        self._settings = dict(
            static_image_mode=False,
            model_complexity=model_complexity,
            smooth_landmarks=smooth,
            enable_segmentation=segmentation,
            min_detection_confidence=min_detection_confidence,
            min_tracking_confidence=min_tracking_confidence,
        )
        self._mp_pose = mp.solutions.pose.Pose
        self._pose = None  # built with the first frame (see track)
        self._closed = False
        self._last_us: int | None = None
        self._quiet_after = 3  # frames with a detection still run with fd 2 routed into logging

    def __enter__(self) -> "VideoTracker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._pose is not None:
            with _stderr_to_log():
                self._pose.close()
            self._pose = None
        self._closed = True

    def _stamp(self, seconds: float | None) -> None:
        """Give the graph the frame's real time. The legacy solution API stamps packets itself,
        33333 us apart (30 fps), which would mis-time the landmark filter for other frame rates
        or every N-th frame; its counter is set so that its own increment lands on `seconds`.
        Timestamps must increase, so a time not after the previous one is nudged by 1 us."""
        if seconds is None or not hasattr(self._pose, "_simulated_timestamp"):
            return
        us = int(round(seconds * 1e6))
        if self._last_us is not None and us <= self._last_us:
            us = self._last_us + 1
        self._pose._simulated_timestamp = us - 33333
        self._last_us = us

    def _process(self, rgb, seconds):
        self._stamp(seconds)
        return self._pose.process(rgb)

    def track(self, image, seconds: float | None = None) -> Detection | None:
        """The tracked person's landmarks in the next frame ((H, W, 3) uint8 RGB) at time
        `seconds` (None: MediaPipe's own 30 fps clock), or None when nobody is found."""
        if self._closed:
            raise RuntimeError("VideoTracker is closed")
        rgb = _as_rgb(image)
        H, W = rgb.shape[:2]
        if self._quiet_after <= 0:
            result = self._process(rgb, seconds)
        else:
            # Building the graph starts threads that set up the models, and the first runs of
            # the detector, the landmark model and the tracking path initialise their
            # delegates; all of them print to fd 2, routed into logging until a few frames
            # after the first detection.
            with _stderr_to_log():
                if self._pose is None:
                    self._pose = self._mp_pose(**self._settings)
                result = self._process(rgb, seconds)
        detection = detection_from(result, W, H, self.segmentation)
        if detection is not None:
            self._quiet_after -= 1
        return detection


# the crop around the followed person's predicted box: this many times the box's longer side,
# and never smaller than MIN_CROP_PX (the person detector letterboxes its input to 224 px)
FOLLOW_EXPAND = 1.5
MIN_CROP_PX = 192
# the followed person is lost when the box centre lands more than this many body sizes (the
# longer side of the visible landmarks' box: a body's height upright, its length mid-flip) from
# the prediction; re-acquisition allows REACQUIRE_SPEED more body sizes per second since the
# person was last seen (a runner covers about two body heights a second)
FOLLOW_JUMP = 1.0
REACQUIRE_SPEED = 2.0
# the body size is the median over the last SIZE_FRAMES detections: one frame where the
# landmarks bunch up (a tuck, a partial view) does not shrink the crop or the allowance
SIZE_FRAMES = 15
# the prediction carries the last velocity on for at most this many frames without the person
# (a lost person's last motion, a jump or a fall, says little about where they are later)
MAX_COAST = 5


class FollowIndexError(InputError):
    """--follow names a person that the first frame with people does not have."""


def _centre(box) -> np.ndarray:
    return np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])


def square_crop(box, width: int, height: int, expand: float = FOLLOW_EXPAND, min_side: int = MIN_CROP_PX):
    """(x0, y0, side) of the square crop around a box (x0, y0, x1, y1): centred on it, `expand`
    times its longer side (at least min_side), shifted to lie inside the frame where it fits
    (x0, y0 may be negative or the square reach past the frame where it does not: those pixels
    are black)."""
    c = _centre(box)
    side = int(round(max(expand * max(box[2] - box[0], box[3] - box[1]), min_side)))
    x0, y0 = int(round(c[0] - side / 2)), int(round(c[1] - side / 2))
    x0 = min(max(x0, 0), width - side) if side <= width else (width - side) // 2
    y0 = min(max(y0, 0), height - side) if side <= height else (height - side) // 2
    return x0, y0, side


def _cut(rgb: np.ndarray, x0: int, y0: int, side: int) -> np.ndarray:
    """The square [x0, x0 + side) x [y0, y0 + side) of rgb, black outside the frame."""
    H, W = rgb.shape[:2]
    out = np.zeros((side, side, 3), np.uint8)
    a, b = max(x0, 0), max(y0, 0)
    c, d = min(x0 + side, W), min(y0 + side, H)
    if c > a and d > b:
        out[b - y0:d - y0, a - x0:c - x0] = rgb[b:d, a:c]
    return out


def shifted(person: Person, dx: float, dy: float, width: int, height: int) -> Person:
    """A crop's person in the full frame: 2D landmarks, box and region of interest moved by
    (dx, dy) (the crop's corner), the image size the frame's. The world landmarks are metric
    about the hips and need no change; the mask is dropped (it is the crop's)."""
    off = np.array([dx, dy], dtype=np.float32)
    x0, y0, x1, y1 = person.box
    cx, cy, side, rot = person.roi
    return Person(landmarks3d=person.landmarks3d, landmarks2d=person.landmarks2d + off, visibility=person.visibility,
                  mask=None, image_size=(width, height), score=person.score, roi=(cx + dx, cy + dy, side, rot),
                  box=(x0 + dx, y0 + dy, x1 + dx, y1 + dy))


def nearest(people, box, limit: float) -> Person | None:
    """The person whose box overlaps `box` most (by IoU; without overlap the nearest box centre),
    or None when that person's box centre is more than `limit` pixels from box's."""
    if not people:
        return None
    b = np.asarray(box, dtype=np.float64)
    c = _centre(b)
    best = max(people, key=lambda p: (_iou(np.asarray(p.box), b), -float(np.linalg.norm(_centre(p.box) - c))))
    return best if float(np.linalg.norm(_centre(best.box) - c)) <= limit else None


class PersonFollower:
    """Follow person `index` of the first frame with people through a clip (module docstring).

    Same interface as VideoTracker (track(image, seconds), a context manager). After the first
    frame with people, `candidates` holds their boxes (x0, y0, x1, y1, full-frame pixels) in
    detect_people's order, and `acquired_at` that frame's time; `reacquired` counts the frames
    where the whole frame was searched again.

    Raises FollowIndexError (an InputError) from track when that frame has fewer than index + 1
    people.
    """

    def __init__(self, index: int, expand: float = FOLLOW_EXPAND) -> None:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
            raise InputError(f"the person to follow must be a non-negative integer, got {index!r}")
        self.index = int(index)
        self.expand = float(expand)
        self.candidates: list[tuple[float, float, float, float]] | None = None
        self.acquired_at: float | None = None
        self.reacquired = 0
        self._box = None  # last box (x0, y0, x1, y1)
        self._sizes: list[float] = []  # the longer side of the last SIZE_FRAMES boxes
        self._velocity = np.zeros(2)  # box centre motion per frame
        self._since = 0  # frames since the person was last seen
        self._frames = 0

    def __enter__(self) -> "PersonFollower":
        return self

    def __exit__(self, *exc) -> None:
        pass

    def close(self) -> None:
        pass

    @property
    def size(self) -> float | None:
        """The followed body's size in pixels (the median longer side of its recent boxes)."""
        return float(np.median(self._sizes)) if self._sizes else None

    def predicted_box(self):
        """The last box moved on by the last velocity for the frames since (at most MAX_COAST;
        None before the person is found)."""
        if self._box is None:
            return None
        d = self._velocity * min(self._since + 1, MAX_COAST)
        x0, y0, x1, y1 = self._box
        return (x0 + d[0], y0 + d[1], x1 + d[0], y1 + d[1])

    def _accept(self, person: Person) -> Person:
        if self._box is not None:
            self._velocity = (_centre(person.box) - _centre(self._box)) / (self._since + 1)
        self._box = person.box
        self._sizes = (self._sizes + [max(person.box[2] - person.box[0], person.box[3] - person.box[1])])[-SIZE_FRAMES:]
        self._since = 0
        return person

    def track(self, image, seconds: float | None = None) -> Detection | None:
        """The followed person's landmarks in the next frame ((H, W, 3) uint8 RGB), in the
        frame's pixels, or None where they are not found. `seconds`: the frame's time (for
        `acquired_at` and the re-acquisition's allowance; None: counted at 30 fps)."""
        rgb = _as_rgb(image)
        H, W = rgb.shape[:2]
        t = self._frames / 30.0 if seconds is None else float(seconds)
        self._frames += 1
        if self.candidates is None:
            people = detect_people(rgb, segmentation=False)
            if not people:
                return None
            self.candidates = [tuple(round(float(v), 1) for v in p.box) for p in people]
            self.acquired_at = t
            self._last_t = t
            if self.index >= len(people):
                raise FollowIndexError(
                    f"cannot follow person {self.index}: the first frame with people ({t:.2f} s) has "
                    f"{len(people)} ({describe(self.candidates)}); pick 0-{len(people) - 1} or set --start")
            return self._accept(people[self.index])
        pred = self.predicted_box()
        size = max(float(np.median(self._sizes)), 1.0)
        c = _centre(pred)
        x0, y0, side = square_crop((c[0] - size / 2, c[1] - size / 2, c[0] + size / 2, c[1] + size / 2), W, H,
                                   self.expand)
        found = [shifted(p, x0, y0, W, H) for p in detect_people(_cut(rgb, x0, y0, side), segmentation=False)]
        person = nearest(found, pred, FOLLOW_JUMP * size)
        if person is None:
            # lost: the whole frame, the person nearest the last box, allowing for the time since
            self.reacquired += 1
            gap = max(t - self._last_t, 0.0)
            person = nearest(detect_people(rgb, segmentation=False), self._box, size * (FOLLOW_JUMP + REACQUIRE_SPEED * gap))
        if person is None:
            self._since += 1
            return None
        self._last_t = t
        return self._accept(person)


def describe(boxes) -> str:
    """'person 0 at (x0, y0)-(x1, y1) px, person 1 ...' for a list of boxes."""
    return ", ".join(f"person {i} at ({b[0]:.0f}, {b[1]:.0f})-({b[2]:.0f}, {b[3]:.0f}) px" for i, b in enumerate(boxes))


__all__ = ["VideoTracker", "PersonFollower", "FollowIndexError", "square_crop", "nearest", "describe"]
