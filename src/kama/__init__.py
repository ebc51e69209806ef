"""kama: 3D body keypoints (or a photo) to a posed, shaped body mesh in camera space.

Pipeline: keypoints -> `articulate` (closed form, KAMA section 2) -> `refine` (Adam with priors,
section 3) -> outputs (meshes, parameters, pictures).
"""

from kama.articulate import articulate
from kama.bodies import load_body
from kama.fit import Fit, load_fit
from kama.refine import refine  # the function; its package stays importable as kama.refine.*
from kama.keypoints import get_keypoint_set, keypoint_sets
from kama.sequence import fit_sequence

__version__ = "0.1.0"

__all__ = ["articulate", "refine", "fit_sequence", "Fit", "load_fit", "load_body", "get_keypoint_set", "keypoint_sets", "__version__"]
