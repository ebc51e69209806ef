"""Person detectors that turn a photo into keypoints (BlazePose GHUM 3D via MediaPipe): `detect`
(MediaPipe's single-person graph) and `detect_people` (everyone, kama.detect.people)."""

from kama.detect.blazepose import (
    BLAZEPOSE33_EDGES,
    BLAZEPOSE33_NAMES,
    MAX_MEGAPIXELS,
    Detection,
    detect,
    exif_focal_px,
    load_image,
)
from kama.detect.people import Person, detect_people, separate

__all__ = [
    "BLAZEPOSE33_EDGES",
    "BLAZEPOSE33_NAMES",
    "MAX_MEGAPIXELS",
    "Detection",
    "detect",
    "exif_focal_px",
    "load_image",
    "Person",
    "detect_people",
    "separate",
]
