"""gush3r.io.outputs: ledgers (what gush3r wrote), removing only that, the one-writer lock and
the checks before the work (the end-to-end cases are in tests/test_bad_inputs.py)."""

from __future__ import annotations

import errno
import json

import pytest

from gush3r.io.outputs import (
    HeldLock,
    OutputLocked,
    check_can_write,
    check_new_file,
    describe_entries,
    foreign_entries,
    is_inside,
    lock_path,
    os_cause,
    output_lock,
    owned_files,
    read_ledger,
    remove_owned,
    transient_name,
)


def _folder(tmp_path):
    f = tmp_path / "out"
    (f / "sub" / "deep").mkdir(parents=True)
    (f / "ledger.json").write_text(json.dumps({
        "format": "gush3r-test", "files": ["a.txt", "sub/b.bin", "sub/deep/c.bin", "../x",
                                           "/etc/passwd", 3]}))
    for name in ("a.txt", "sub/b.bin", "sub/deep/c.bin", "mine.txt", "sub/mine.bin"):
        (f / name).write_text(name)
    (f / "other.json").write_text(json.dumps({"format": "not-ours", "files": ["mine.txt"]}))
    (f / "emptydir").mkdir()
    (f / ".out.partial").mkdir()  # a transient name at the top level: neither
    return f


def test_ledgers_own_what_they_list_and_nothing_outside(tmp_path):
    f = _folder(tmp_path)
    owned = owned_files(f)
    assert owned == {"ledger.json", "a.txt", "sub/b.bin", "sub/deep/c.bin"}
    assert owned_files(f, extra=["mine.txt", "../y"]) == owned | {"mine.txt"}
    assert read_ledger(f / "other.json") is None and read_ledger(f / "nope.json") is None
    assert foreign_entries(f, owned) == ["emptydir", "mine.txt", "other.json", "sub/mine.bin"]
    assert describe_entries(["a", "b", "c", "d", "e", "f"]) == "a, b, c, d and 2 more"


def test_remove_owned_removes_only_the_listed_files(tmp_path):
    f = _folder(tmp_path)
    assert remove_owned(f, owned_files(f)) == 4
    left = sorted(p.relative_to(f).as_posix() for p in f.rglob("*"))
    assert left == [".out.partial", "emptydir", "mine.txt", "other.json", "sub", "sub/mine.bin"]
    assert not (f / "sub" / "deep").exists()  # emptied by the removal: gone too


def test_transient_names_and_inside(tmp_path):
    assert transient_name(".R.gush3r-lock") and transient_name(".R.partial")
    assert transient_name(".R.old") and transient_name(".R.probe.abc")
    assert not transient_name("R.partial") and not transient_name("notes.old.txt")
    (tmp_path / "a" / "b").mkdir(parents=True)
    assert is_inside(tmp_path / "a" / "b", tmp_path / "a")
    assert is_inside(tmp_path / "a", tmp_path / "a")
    assert not is_inside(tmp_path / "ab", tmp_path / "a")
    (tmp_path / "link").symlink_to(tmp_path / "a")
    assert is_inside(tmp_path / "link" / "b", tmp_path / "a")


def test_checks_name_the_os_cause(tmp_path, monkeypatch):
    import gush3r.io.outputs as outputs

    check_can_write(tmp_path / "new")  # a probe in tmp_path, removed
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError, match="does not exist"):
        check_can_write(tmp_path / "missing" / "new")

    def refuse(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(outputs.tempfile, "mkstemp", refuse)
    with pytest.raises(OSError, match="Permission denied") as e:
        check_can_write(tmp_path / "new", what="the thing")
    assert e.value.errno == errno.EACCES and "the thing" in str(e.value)
    assert os_cause(OSError(errno.ENOSPC, "x")) == "No space left on device"
    assert os_cause(OSError("plain")) == "plain"


def test_check_new_file(tmp_path):
    p = tmp_path / "x.png"
    assert check_new_file(p, overwrite=False) == p
    p.write_text("mine")
    with pytest.raises(FileExistsError, match="--overwrite"):
        check_new_file(p, overwrite=False)
    assert check_new_file(p, overwrite=True) == p and p.read_text() == "mine"
    with pytest.raises(IsADirectoryError):
        check_new_file(tmp_path, overwrite=True)


def test_the_lock_is_reentrant_in_a_process_and_removed_after(tmp_path):
    out = tmp_path / "R"
    with output_lock(out, "first") as path:
        assert path == lock_path(out) == tmp_path / ".R.gush3r-lock"
        info = json.loads(path.read_text())
        assert info["command"] == "first" and info["output"] == str(out.resolve())
        with output_lock(out, "second"):  # the same process: shared
            held = HeldLock(out)
            held.release()
            held.release()  # twice is a no-op
        assert path.exists()
    assert not lock_path(out).exists()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        with output_lock(tmp_path / "missing" / "R"):
            pass


def test_another_process_is_refused_naming_it(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "R"
    code = ("import sys, time\nfrom gush3r.io.outputs import output_lock\n"
            "with output_lock(sys.argv[1], 'holder'):\n"
            "    print('held', flush=True)\n    time.sleep(60)\n")
    p = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        with pytest.raises(OutputLocked, match=f"pid {p.pid} .*holder, started"):
            with output_lock(out):
                pass
    finally:
        p.kill()
        p.wait(10)
    with output_lock(out, "after"):  # the dead holder's lock is taken over
        assert json.loads(lock_path(out).read_text())["command"] == "after"
