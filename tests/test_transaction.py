"""gush3r.io.transaction: a folder replaced as a whole, a crash between its two renames
recovered, and a user's files never deleted."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from gush3r.io import transaction
from gush3r.io.outputs import lock_path
from gush3r.io.transaction import (
    PARTIAL_MARK,
    has_ledger,
    link_or_copy,
    old_path,
    partial_path,
    recover,
    replace_folder,
)


def _tree(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` with its bytes (what "byte-identical" compares)."""
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _write_folder(folder: Path, seed: int, n: int = 3) -> dict[str, bytes]:
    """A folder gush3r could have written: ``n`` random files (one in a subfolder) and the
    ledger ``out.json`` listing them."""
    rng = np.random.default_rng(seed)
    folder.mkdir(exist_ok=True)
    (folder / "sub").mkdir(exist_ok=True)
    names = [f"f{i}.bin" for i in range(n - 1)] + ["sub/g.bin"]
    for name in names:
        (folder / name).write_bytes(rng.bytes(int(rng.integers(1, 4000))))
    (folder / "out.json").write_text(json.dumps({"format": "gush3r-test", "seed": seed,
                                                 "files": ["out.json", *names]}))
    return _tree(folder)


def _beside(target: Path) -> list[str]:
    return sorted(p.name for p in target.parent.iterdir() if p.name != target.name)


def test_a_new_folder_is_created_and_an_owned_one_replaced(tmp_path):
    target = tmp_path / "out"
    with replace_folder(target) as tmp:
        assert tmp == partial_path(target.resolve())
        assert sorted(p.name for p in tmp.iterdir()) == [PARTIAL_MARK]
        assert lock_path(target).exists()  # the one-writer lock is held meanwhile
        first = _write_folder(tmp, seed=1)
    assert _tree(target) == {k: v for k, v in first.items() if k != PARTIAL_MARK}
    assert _beside(target) == []  # no partial, old copy or lock left
    with replace_folder(target) as tmp:
        second = _write_folder(tmp, seed=2, n=2)
    assert _tree(target) == {k: v for k, v in second.items() if k != PARTIAL_MARK}
    assert not (target / "f1.bin").exists()  # the old folder went as a whole
    assert _beside(target) == []


def test_an_empty_folder_and_a_link_are_written_through(tmp_path):
    real = tmp_path / "scratch"
    real.mkdir()
    link = tmp_path / "out"
    link.symlink_to(real, target_is_directory=True)
    with replace_folder(link) as tmp:
        written = _write_folder(tmp, seed=3)
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert _tree(real) == {k: v for k, v in written.items() if k != PARTIAL_MARK}


def test_a_failure_mid_write_leaves_the_target_byte_identical(tmp_path):
    target = tmp_path / "out"
    before = _write_folder(target, seed=4)

    class DiskFull(OSError):
        pass

    with pytest.raises(DiskFull):
        with replace_folder(target) as tmp:
            _write_folder(tmp, seed=5)
            raise DiskFull(28, "No space left on device")
    assert _tree(target) == before
    assert _beside(target) == []
    with pytest.raises(KeyboardInterrupt):  # an interruption too
        with replace_folder(tmp_path / "new") as tmp:
            _write_folder(tmp, seed=6)
            raise KeyboardInterrupt
    assert not (tmp_path / "new").exists() and _beside(target) == []


def test_a_failed_second_rename_puts_the_old_folder_back(tmp_path, monkeypatch):
    target = tmp_path / "out"
    before = _write_folder(target, seed=7)
    real = os.replace
    calls = []

    def second_fails(src, dst):
        calls.append((Path(src).name, Path(dst).name))
        if len(calls) == 2:
            raise OSError(5, "Input/output error")
        return real(src, dst)

    monkeypatch.setattr(transaction.os, "replace", second_fails)
    with pytest.raises(OSError, match="Input/output"):
        with replace_folder(target) as tmp:
            _write_folder(tmp, seed=8)
    assert calls[:2] == [("out", ".out.old"), (".out.partial", "out")]
    assert _tree(target) == before and _beside(target) == []


def _crash_between_renames(tmp_path: Path, finished: bool) -> tuple[Path, dict, dict]:
    """The folders a process killed between ``out -> .out.old`` and ``.out.partial -> out``
    leaves: the old folder aside and the new one (finished: with its ledger) in the partial."""
    target = tmp_path / "out"
    old = _write_folder(old_path(target), seed=9)
    partial = partial_path(target)
    partial.mkdir()
    (partial / PARTIAL_MARK).write_text("an unfinished gush3r write\n")
    (partial / "f0.bin").write_bytes(b"half")
    new = _write_folder(partial, seed=10) if finished else _tree(partial)
    return target, old, new


def test_recover_finishes_a_swap_cut_between_the_renames(tmp_path):
    target, _, new = _crash_between_renames(tmp_path, finished=True)
    recover(target)
    assert _tree(target) == {k: v for k, v in new.items() if k != PARTIAL_MARK}
    assert _beside(target) == []  # the old copy is gone too


def test_recover_undoes_a_swap_whose_new_folder_is_unfinished(tmp_path):
    target, old, _ = _crash_between_renames(tmp_path, finished=False)
    recover(target)
    assert _tree(target) == old
    # the unfinished partial stays until the next write, which removes it (it is marked ours)
    assert _beside(target) == [".out.partial"]
    with replace_folder(target) as tmp:
        assert sorted(p.name for p in tmp.iterdir()) == [PARTIAL_MARK]
        new = _write_folder(tmp, seed=11)
    assert _tree(target) == {k: v for k, v in new.items() if k != PARTIAL_MARK}
    assert _beside(target) == []


def test_recover_after_the_second_rename_removes_the_mark_and_the_old_copy(tmp_path):
    target = tmp_path / "out"
    _write_folder(old_path(target), seed=12)
    new = _write_folder(target, seed=13)
    (target / PARTIAL_MARK).write_text("an unfinished gush3r write\n")
    recover(target)
    assert _tree(target) == new and _beside(target) == []


def test_recover_leaves_folders_that_are_not_ours(tmp_path):
    target = tmp_path / "out"
    partial, old = partial_path(target), old_path(target)
    partial.mkdir()
    (partial / "notes.txt").write_text("a user's, no mark")
    old.mkdir()
    (old / "photo.jpg").write_bytes(b"\xff\xd8 a user's, no ledger")
    snapshot = {p: _tree(p) for p in (partial, old)}
    recover(target)
    assert not target.exists()
    assert {p: _tree(p) for p in (partial, old)} == snapshot
    assert not has_ledger(old) and has_ledger(partial) is False
    with pytest.raises(FileExistsError, match="in the way"):
        with replace_folder(target):
            raise AssertionError("the block must not run")
    assert {p: _tree(p) for p in (partial, old)} == snapshot and not target.exists()


def test_foreign_files_are_never_deleted(tmp_path):
    target = tmp_path / "out"
    _write_folder(target, seed=14)
    (target / "sub" / "mine.txt").write_text("a user's file")
    before = _tree(target)
    with pytest.raises(FileExistsError, match=r"sub/mine\.txt"):
        with replace_folder(target):
            raise AssertionError("the block must not run")
    assert _tree(target) == before and _beside(target) == []


def test_a_file_dropped_in_during_the_write_stops_the_swap(tmp_path):
    target = tmp_path / "out"
    _write_folder(target, seed=15)
    with pytest.raises(FileExistsError, match="notes.txt"):
        with replace_folder(target) as tmp:
            _write_folder(tmp, seed=16)
            (target / "notes.txt").write_text("written by the user meanwhile")
    assert (target / "notes.txt").read_text() == "written by the user meanwhile"
    assert (target / "out.json").is_file() and _beside(target) == []


def test_a_stale_old_copy_loses_only_its_listed_files(tmp_path):
    target = tmp_path / "out"
    new = _write_folder(target, seed=17)
    old = old_path(target)
    _write_folder(old, seed=18)
    (old / "sub" / "kept.txt").write_text("nobody listed me")
    with pytest.warns(UserWarning, match=r"sub/kept\.txt"):
        recover(target)
    assert _tree(target) == new
    assert _tree(old) == {"sub/kept.txt": b"nobody listed me"}  # the ledger's files went


def test_link_or_copy_links_and_falls_back_to_a_copy(tmp_path, monkeypatch):
    rng = np.random.default_rng(19)
    src = tmp_path / "a.bin"
    src.write_bytes(rng.bytes(5000))
    link_or_copy(src, tmp_path / "b.bin")
    assert os.stat(tmp_path / "b.bin").st_ino == os.stat(src).st_ino

    def no_links(a, b):
        raise OSError(18, "Invalid cross-device link")

    monkeypatch.setattr(transaction.os, "link", no_links)
    link_or_copy(src, tmp_path / "c.bin")
    assert (tmp_path / "c.bin").read_bytes() == src.read_bytes()
    assert os.stat(tmp_path / "c.bin").st_ino != os.stat(src).st_ino
