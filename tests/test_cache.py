from pathlib import Path

from gush3r.body.anny_data import anny_cache_dir
from gush3r.cache import cache_root
from gush3r.render._extension import cache_dir as extension_cache_dir


def test_cache_root_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("GUSH3R_CACHE_DIR", str(tmp_path / "c"))
    assert cache_root() == tmp_path / "c"
    assert extension_cache_dir() == tmp_path / "c" / "torch_extensions"
    assert anny_cache_dir() == tmp_path / "c" / "anny"
    assert anny_cache_dir(tmp_path / "mine") == tmp_path / "mine"
    monkeypatch.delenv("GUSH3R_CACHE_DIR")
    assert cache_root() == Path.home() / ".cache" / "gush3r"
