"""File formats: Gaussian splat files (the INRIA PLY :mod:`gush3r.io.ply`, antimatter15's
:mod:`gush3r.io.splat`), atomic writes of files and of whole folders
(:mod:`gush3r.io.transaction`)."""

from gush3r.io.atomic import atomic_write_bytes
from gush3r.io.ply import load_ply, save_ply
from gush3r.io.splat import load_splat, save_splat

__all__ = ["atomic_write_bytes", "load_ply", "load_splat", "save_ply", "save_splat"]
