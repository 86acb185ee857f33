"""gush3r: people and scenes from monocular video as 3D Gaussians (GUSH3R)."""

from gush3r.camera import Camera
from gush3r.gaussians import Gaussians

__all__ = ["Camera", "Gaussians", "__version__"]
__version__ = "0.1.0"
