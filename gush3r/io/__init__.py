"""File formats: Gaussian splat files (:mod:`gush3r.io.ply`), atomic writes of files and of
whole folders (:mod:`gush3r.io.transaction`)."""

from gush3r.io.atomic import atomic_write_bytes
from gush3r.io.ply import load_ply, load_splat, save_ply, save_splat

__all__ = ["atomic_write_bytes", "load_ply", "load_splat", "save_ply", "save_splat"]
