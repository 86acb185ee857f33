"""The application: what ``gush3r reconstruct`` and ``gush3r demo`` run, callable from Python.

- :func:`reconstruct`: a video, image folder or glob to a result folder (scene and people as
  Gaussians, cameras, body parameters, videos, a summary).
- :func:`run_demo`: a synthetic sequence generated, reconstructed and pictured.
"""

from gush3r.app.demo import DemoConfig, DemoSettings, run_demo
from gush3r.app.reconstruct import ReconstructConfig, ReconstructSettings, open_source, reconstruct

# ReconstructSettings: the old name of ReconstructConfig (deprecated; kept for one release)
__all__ = ["DemoConfig", "DemoSettings", "ReconstructConfig", "ReconstructSettings", "open_source",
           "reconstruct", "run_demo"]
