"""Person detectors that turn a photo into keypoints (BlazePose GHUM 3D via MediaPipe)."""

from kama.detect.blazepose import (
    BLAZEPOSE33_EDGES,
    BLAZEPOSE33_NAMES,
    MAX_MEGAPIXELS,
    Detection,
    detect,
    exif_focal_px,
    load_image,
)

__all__ = [
    "BLAZEPOSE33_EDGES",
    "BLAZEPOSE33_NAMES",
    "MAX_MEGAPIXELS",
    "Detection",
    "detect",
    "exif_focal_px",
    "load_image",
]
