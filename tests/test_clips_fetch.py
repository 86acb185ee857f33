"""gush3r fetch clips: the manifest's downloads, checked by SHA-256, never over a user's file."""

from __future__ import annotations

import hashlib
import json

import pytest

from gush3r.cli import main
from gush3r.eval.clips import MANIFEST, fetch_clips, file_problems, find_clips, load_manifest


def _published(tmp_path, name="clip", size=300_001, seed=0):
    """A 'published' file (random bytes) and its manifest entry pointing at it by file://."""
    import random

    data = random.Random(seed).randbytes(size)
    src = tmp_path / "published" / f"{name}.mp4"
    src.parent.mkdir(parents=True, exist_ok=True)
    src.write_bytes(data)
    entry = {"name": name, "file": f"{name}-dir/{name}.mp4", "source": "someone/repo x.mp4",
             "licence": "MIT", "people": 1, "download": [
                 {"file": f"{name}-dir/{name}.mp4", "url": src.as_uri(),
                  "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}]}
    return data, entry


def _manifest(tmp_path, entries):
    p = tmp_path / "manifest.json"
    p.write_text(json.dumps({"clips": entries}))
    return p


def test_fetch_clips_checks_and_keeps(tmp_path):
    data, entry = _published(tmp_path)
    clips = load_manifest(_manifest(tmp_path, [entry]))
    root = tmp_path / "clips"
    res = fetch_clips(clips, root)
    dest = root / "clip-dir" / "clip.mp4"
    assert res["fetched"] == [str(dest)] and not res["failed"] and not res["refused"]
    assert dest.read_bytes() == data
    src = (root / "clip-dir" / "SOURCE.txt").read_text()
    assert "licence: MIT" in src and entry["download"][0]["sha256"] in src
    assert file_problems(clips[0], root) == []
    found, missing = find_clips(root, _manifest(tmp_path, [entry]))
    assert [c.name for c in found] == ["clip"] and file_problems(found[0]) == []
    again = fetch_clips(clips, root)
    assert again["present"] == [str(dest)] and not again["fetched"]


def test_fetch_clips_a_wrong_download_leaves_nothing(tmp_path):
    _, entry = _published(tmp_path)
    entry["download"][0]["sha256"] = "0" * 64
    root = tmp_path / "clips"
    res = fetch_clips(load_manifest(_manifest(tmp_path, [entry])), root)
    assert len(res["failed"]) == 1 and "SHA-256" in res["failed"][0]
    assert not (root / "clip-dir" / "clip.mp4").exists()
    assert [p.name for p in (root / "clip-dir").iterdir()] == []   # no .part, no SOURCE.txt
    _, gone = _published(tmp_path, "gone")
    gone["download"][0]["url"] = (tmp_path / "absent.mp4").as_uri()
    res = fetch_clips(load_manifest(_manifest(tmp_path, [gone])), root)
    assert len(res["failed"]) == 1 and "absent.mp4" in res["failed"][0]


def test_fetch_clips_never_replaces_a_users_file(tmp_path):
    data, entry = _published(tmp_path)
    root = tmp_path / "clips"
    dest = root / "clip-dir" / "clip.mp4"
    dest.parent.mkdir(parents=True)
    dest.write_bytes(b"my own video")
    clips = load_manifest(_manifest(tmp_path, [entry]))
    res = fetch_clips(clips, root)
    assert len(res["refused"]) == 1 and "left as it is" in res["refused"][0]
    assert dest.read_bytes() == b"my own video"
    probs = file_problems(clips[0], root)
    assert len(probs) == 1 and "bytes" in probs[0]
    dest.write_bytes(bytes(len(data)))              # the right size, other bytes
    assert "SHA-256 differs" in file_problems(clips[0], root)[0]
    dest.unlink()
    assert "missing" in file_problems(clips[0], root)[0]


@pytest.mark.parametrize("field,value,match", [
    ("sha256", "xyz", "sha256 must be 64"),
    ("file", "../outside.mp4", "relative path inside"),
    ("file", "/abs.mp4", "relative path inside"),
    ("bytes", 0, "bytes must be a positive"),
    ("url", "ftp://x/y.mp4", "url must be"),
    ("extra", 1, "download"),
])
def test_manifest_download_entries_are_checked(tmp_path, field, value, match):
    _, entry = _published(tmp_path)
    entry["download"][0][field] = value
    with pytest.raises(ValueError, match=match) as e:
        load_manifest(_manifest(tmp_path, [entry]))
    assert "'clip'" in str(e.value)


def test_the_shipped_manifest_downloads_every_clip():
    for c in load_manifest(MANIFEST):
        assert c.download, c.name
        for f in c.download:
            assert f.file == c.file or f.file.startswith(c.file + "/"), (c.name, f.file)
            assert f.url.startswith("https://raw.githubusercontent.com/")
            commit = f.url.split("/")[5]
            assert len(commit) == 40 and commit[:8] in c.source, (c.name, f.url)


def test_cli_fetch_clips(tmp_path, capsys):
    data, entry = _published(tmp_path)
    man = _manifest(tmp_path, [entry])
    root = tmp_path / "clips"
    assert main(["fetch", "clips", "--out", str(root), "--manifest", str(man)]) == 0
    assert (root / "clip-dir" / "clip.mp4").read_bytes() == data
    assert "1 files fetched" in capsys.readouterr().out
    (root / "clip-dir" / "clip.mp4").write_bytes(b"changed")
    assert main(["fetch", "clips", "--out", str(root), "--manifest", str(man)]) == 2
    assert "left as it is" in capsys.readouterr().out
    assert main(["fetch", "clips", "--out", str(root), "--manifest", str(man),
                 "--only", "nope"]) == 2
    assert "unknown clip" in capsys.readouterr().err
    assert main(["fetch", "clips", "--manifest", str(man)]) == 2
    assert "--out" in capsys.readouterr().err


def test_select_clips_by_name_in_the_order_given():
    from gush3r.eval.clips import select_clips

    clips = load_manifest(MANIFEST)
    assert select_clips(clips, None) == clips and select_clips(clips, []) == clips
    got = select_clips(clips, ["room", "runner", "room"])
    assert [c.name for c in got] == ["room", "runner"]
    with pytest.raises(ValueError, match=r"unknown clip\(s\) \['nope'\]; the manifest has"):
        select_clips(clips, ["runner", "nope"])
