"""Calibrated multi-view input: camera calibrations, robust triangulation, swap resolution."""

from kama.multiview.calibration import Camera, make_camera, read_calibration, write_json
from kama.multiview.triangulate import Triangulation, resolve_swaps, triangulate

__all__ = ["Camera", "make_camera", "read_calibration", "write_json", "Triangulation", "resolve_swaps", "triangulate"]
