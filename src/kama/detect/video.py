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
"""

from __future__ import annotations

import logging

from kama.detect.blazepose import _THRESHOLDS, Detection, _as_rgb, _stderr_to_log, detection_from, mediapipe_pose_module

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


__all__ = ["VideoTracker"]
