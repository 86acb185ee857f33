"""``gush3r view``: a 4D viewer of reconstructions in the browser (viser)."""

from gush3r.viewer.server import ReconstructionViewer, ViewerConfig, ViewerSettings, splat_arrays

__all__ = ["ReconstructionViewer", "ViewerConfig", "ViewerSettings", "splat_arrays"]
