"""One entry point to the sequences of a dataset folder, in our format or a public dataset's.

:func:`open_dataset` finds every sequence under a folder in the layout of ``format`` and opens
it lazily (images are read per frame), so ``gush3r eval --format ...`` can evaluate any of
them the same way:

- ``"synth"``: our own :class:`~gush3r.data.sequence.Sequence` folders (``meta.json``); the
  folder itself, or its sub-folders that are sequences;
- ``"neuman"``: a NeuMan scene folder, or a folder of them (:mod:`gush3r.data.neuman`);
- ``"emdb"``: an EMDB sequence folder, a participant folder (``P0``) or the root holding
  ``P0 ... P9`` (:mod:`gush3r.data.emdb`);
- ``"bedlam"``: a BEDLAM scene folder (every sequence in ``png/``), or a folder of scenes
  (:mod:`gush3r.data.bedlam`).

Sequences come in name order. Keyword options go to the reader (e.g. ``units="colmap"`` for
NeuMan, ``labels=...`` for BEDLAM).
"""

from __future__ import annotations

import os
from pathlib import Path

from gush3r.data.bedlam import bedlam_sequences, is_bedlam_scene
from gush3r.data.emdb import EmdbSequence, is_emdb_sequence
from gush3r.data.neuman import NeumanSequence, is_neuman_scene
from gush3r.data.sequence import Sequence, is_sequence

__all__ = ["DATASET_FORMATS", "open_dataset"]

DATASET_FORMATS = ("synth", "neuman", "emdb", "bedlam")


def _subfolders(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if p.is_dir())


def _open_synth(path: Path, **options) -> list[Sequence]:
    if options:
        raise ValueError(f"format 'synth' takes no options, got {sorted(options)}")
    folders = [path] if is_sequence(path) else [p for p in _subfolders(path) if is_sequence(p)]
    return [Sequence(p) for p in folders]


def _open_neuman(path: Path, **options) -> list[Sequence]:
    scenes = [path] if is_neuman_scene(path) else [p for p in _subfolders(path)
                                                   if is_neuman_scene(p)]
    return [NeumanSequence(p, **options) for p in scenes]


def _open_emdb(path: Path, **options) -> list[Sequence]:
    if is_emdb_sequence(path):
        folders = [path]
    else:
        folders = [p for p in _subfolders(path) if is_emdb_sequence(p)]
        if not folders:  # the root: P0/<sequence>, ...
            folders = [s for p in _subfolders(path) for s in _subfolders(p)
                       if is_emdb_sequence(s)]
    return [EmdbSequence(p, **options) for p in folders]


def _open_bedlam(path: Path, **options) -> list[Sequence]:
    scenes = [path] if is_bedlam_scene(path) else [p for p in _subfolders(path)
                                                   if is_bedlam_scene(p)]
    return [s for p in scenes for s in bedlam_sequences(p, **options)]


def open_dataset(path: str | os.PathLike[str], format: str, **options) -> list[Sequence]:
    """The sequences under ``path`` in the layout ``format`` (see the module docstring).

    Args:
        path: a sequence folder or a folder above sequences.
        format: one of :data:`DATASET_FORMATS`.
        **options: keyword arguments of the reader (``NeumanSequence``, ``EmdbSequence``,
            ``BedlamSequence``); none for ``"synth"``.

    Returns:
        the sequences, each a :class:`~gush3r.data.sequence.Sequence` (the public datasets'
        readers are subclasses that read their native files; see
        :class:`~gush3r.data.external.ExternalSequence`).

    Raises:
        ValueError: an unknown ``format``, options for ``"synth"``, or no sequence under
            ``path``.
        FileNotFoundError: ``path`` does not exist (and the readers' own errors).
    """
    p = Path(path).expanduser()
    if format not in DATASET_FORMATS:
        raise ValueError(f"unknown dataset format {format!r}; expected one of "
                         f"{DATASET_FORMATS}")
    if not p.exists():
        raise FileNotFoundError(f"{p} does not exist")
    if not p.is_dir():
        raise NotADirectoryError(f"{p} is not a folder")
    openers = {"synth": _open_synth, "neuman": _open_neuman, "emdb": _open_emdb,
               "bedlam": _open_bedlam}
    found = openers[format](p, **options)
    if not found:
        raise ValueError(f"{p}: no {format} sequences found (see gush3r.data.open for the "
                         "layouts searched)")
    return found
