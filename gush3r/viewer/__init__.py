"""``gush3r view``: a 4D viewer of reconstructions in the browser (viser)."""

from gush3r.viewer.server import ReconstructionViewer, ViewerSettings, splat_arrays

__all__ = ["ReconstructionViewer", "ViewerSettings", "splat_arrays"]
