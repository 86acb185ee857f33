"""The package's import graph: no cycles, and no import upwards across DESIGN.md's floors.

Every ``import`` / ``from ... import`` of a ``gush3r`` module is read with :mod:`ast`, wherever
it stands (module level, inside a function, under ``TYPE_CHECKING``): a lazy import inside a
function is a dependency all the same. An import names the deepest module that exists
(``from gush3r.foundation import prior`` -> ``gush3r.foundation.prior``; ``from
gush3r.foundation import Human3R`` -> the package ``gush3r.foundation``, its ``__init__``).
Importing a module also runs its parent packages' ``__init__``; those implicit edges are not
counted (every submodule would form a cycle with its own package otherwise).
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

#: DESIGN.md's floors, by the name under ``gush3r``; a module imports only from its own floor or
#: below (the viewer above the application's library, the command line above everything). The
#: package root re-exports ``Camera`` and ``Gaussians`` (floor 1); ``__main__`` runs the command
#: line.
FLOORS: dict[str, int] = {
    **dict.fromkeys(("gaussians", "camera", "sim3", "io", "render", "sh", "rotation", "cache",
                     "precision", "allocator", "procedural", "profiling", "typing", "configs",
                     "image_metrics"), 1),
    **dict.fromkeys(("body", "data"), 2),
    "foundation": 3,
    "decoders": 4,
    "stream": 5,
    **dict.fromkeys(("train", "eval", "app"), 6),
    "viewer": 7,
    **dict.fromkeys(("cli", "__main__"), 8),
}
#: floor 6 holds peers: none imports another, except what this allows (DESIGN.md: "train may
#: use eval's image metrics, nothing else of eval; what two of them need moves down")
PEER_IMPORTS: dict[str, set[str]] = {
    "train": {"gush3r.eval.metrics", "gush3r.eval.lpips"},
    "eval": set(),
    "app": set(),
}
ROOT_FLOOR = 1


def _package_dir() -> Path:
    spec = importlib.util.find_spec("gush3r")  # finds the package without importing it
    assert spec is not None and spec.submodule_search_locations
    return Path(next(iter(spec.submodule_search_locations)))


def _modules(pkg_dir: Path) -> dict[str, tuple[Path, bool]]:
    """Dotted name -> (file, is a package) of every module under ``gush3r/``."""
    out = {}
    for path in sorted(pkg_dir.rglob("*.py")):
        parts = list(path.relative_to(pkg_dir.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        out[".".join(parts)] = (path, is_pkg)
    return out


def _resolve(name: str, modules) -> str | None:
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def _imports(name: str, modules) -> list[tuple[str, int]]:
    """(imported gush3r module, line) of every import statement in module ``name``."""
    path, is_pkg = modules[name]
    package = name if is_pkg else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                full = ".".join(base + ([node.module] if node.module else []))
            else:
                full = node.module or ""
            targets = [f"{full}.{a.name}" if f"{full}.{a.name}" in modules else full
                       for a in node.names]
        else:
            continue
        for target in targets:
            if target.split(".")[0] == "gush3r":
                resolved = _resolve(target, modules)
                if resolved is not None and resolved != name:
                    out.append((resolved, node.lineno))
    return out


def _graph() -> tuple[dict[str, list[tuple[str, int]]], dict[str, tuple[Path, bool]]]:
    modules = _modules(_package_dir())
    return {m: _imports(m, modules) for m in modules}, modules


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def _floor(name: str) -> int | None:
    parts = name.split(".")
    return ROOT_FLOOR if len(parts) == 1 else FLOORS.get(parts[1])


def test_the_scanner_sees_every_kind_of_import():
    edges, _ = _graph()
    targets = {m: {t for t, _ in e} for m, e in edges.items()}
    # module level
    assert "gush3r.foundation.official" in targets["gush3r.foundation.human3r"]
    # inside a function (save_safetensors imports it lazily)
    assert "gush3r.io.atomic" in targets["gush3r.foundation.official"]
    # a package's __init__ re-exporting its modules
    assert "gush3r.foundation.human3r" in targets["gush3r.foundation"]


def test_cycle_finder():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set(), "c": {"b"}}) == []
    assert sorted(_cycles({"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"c", "a"}})) == [
        ["a", "b"], ["c", "d"]]


def test_no_import_cycles():
    edges, _ = _graph()
    cycles = _cycles({m: {t for t, _ in e} for m, e in edges.items()})
    lines = []
    for comp in cycles:
        members = set(comp)
        lines += [f"{m} -> {t} (line {ln})" for m in comp for t, ln in edges[m] if t in members]
    assert not cycles, "import cycles in gush3r:\n  " + "\n  ".join(lines)


def test_every_part_has_a_floor():
    _, modules = _graph()
    missing = sorted({m.split(".")[1] for m in modules if "." in m and _floor(m) is None})
    assert not missing, (f"no floor for gush3r.{missing} in tests/test_imports.py: give it the "
                         "one DESIGN.md / docs/architecture.md says")


def test_no_imports_upwards():
    edges, _ = _graph()
    upwards = [f"{m} (floor {_floor(m)}) -> {t} (floor {_floor(t)}), line {ln}"
               for m, e in sorted(edges.items()) for t, ln in e
               if _floor(m) is not None and (_floor(t) or 0) > _floor(m)]
    assert not upwards, "imports upwards across the floors:\n  " + "\n  ".join(upwards)


def _peer_crossings(edges: dict[str, list[tuple[str, int]]]) -> list[str]:
    """The imports between floor 6's peers that :data:`PEER_IMPORTS` does not allow."""
    crossing = []
    for m, e in sorted(edges.items()):
        part = m.split(".")[1] if "." in m else None
        if part not in PEER_IMPORTS:
            continue
        for t, ln in e:
            other = t.split(".")[1] if "." in t else None
            if other in PEER_IMPORTS and other != part and t not in PEER_IMPORTS[part]:
                crossing.append(f"{m} -> {t}, line {ln}")
    return crossing


def test_the_peer_rule():
    edges = {"gush3r.train.a": [("gush3r.eval.metrics", 1), ("gush3r.eval.nvs", 2),
                                ("gush3r.stream.model", 3)],
             "gush3r.app.b": [("gush3r.eval.metrics", 4), ("gush3r.train.trainer", 5)],
             "gush3r.eval.c": [("gush3r.eval.depth", 6)],
             "gush3r.cli.d": [("gush3r.eval.nvs", 7)]}
    assert _peer_crossings(edges) == ["gush3r.app.b -> gush3r.eval.metrics, line 4",
                                      "gush3r.app.b -> gush3r.train.trainer, line 5",
                                      "gush3r.train.a -> gush3r.eval.nvs, line 2"]


def test_floor_six_are_peers():
    edges, _ = _graph()
    crossing = _peer_crossings(edges)
    assert not crossing, ("floor 6 (train, eval, app) are peers; move what two need down "
                          "(the model: gush3r.stream.model):\n  " + "\n  ".join(crossing))
