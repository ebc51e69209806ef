"""Looking at kama's results in 3D: `kama view OUT_DIR` (an interactive viser viewer,
kama.view.server; the optional extra `view`) and report.html (kama.view.report, self-contained,
offline). Both read an output folder through kama.view.scene."""

from kama.view.report import write_report
from kama.view.scene import Scene, image_plane, load_scene, to_view

__all__ = ["Scene", "image_plane", "load_scene", "to_view", "write_report"]
