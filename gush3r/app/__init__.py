"""The application: what ``gush3r reconstruct`` and ``gush3r demo`` run, callable from Python.

- :func:`reconstruct`: a video, image folder or glob to a result folder (scene and people as
  Gaussians, cameras, body parameters, videos, a summary).
- :func:`run_demo`: a synthetic sequence generated, reconstructed and pictured.
"""

from gush3r.app.demo import DemoSettings, run_demo
from gush3r.app.reconstruct import ReconstructSettings, open_source, reconstruct

__all__ = ["DemoSettings", "ReconstructSettings", "open_source", "reconstruct", "run_demo"]
