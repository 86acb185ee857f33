"""Every tensor in the public API and the seams between the parts carries a shape annotation.

DESIGN.md: "shapes in signatures are annotated". The convention is :mod:`gush3r.typing`'s
``Float[Tensor, "N 3"]`` (``Int``, ``Bool``, ``Shaped``). Each listed module's public functions,
classes, methods, properties and dataclass fields are read with :mod:`inspect` (annotations are
strings: every module has ``from __future__ import annotations``); a parameter, field or return
value whose annotation names ``Tensor`` outside such a wrapper fails the test.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import re
import typing

import pytest
import torch

from gush3r.typing import Bool, Float, Int, Shape, Shaped

#: the modules whose public names must annotate their tensors' shapes
MODULES = (
    "gush3r.render",
    "gush3r.gaussians",
    "gush3r.camera",
    "gush3r.foundation.prior",
    "gush3r.decoders.scene",
    "gush3r.decoders.human",
    "gush3r.decoders.adapter",
    "gush3r.decoders.dpt",
    "gush3r.stream.scene_map",
    "gush3r.body.base",
    "gush3r.body.skinning",
)
_WRAPPERS = {"Float", "Int", "Bool", "Shaped"}
_DIM = re.compile(r"^(\*|#)?([A-Za-z_][A-Za-z0-9_]*|\d+|[A-Za-z0-9_]+([*+\-/][A-Za-z0-9_]+)+)$")


def _problems(annotation: str) -> list[str]:
    """What is wrong with one annotation string: a bare ``Tensor``, a malformed dims string."""
    tree = ast.parse(annotation, mode="eval")
    out: list[str] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name) \
                and node.value.id in _WRAPPERS:
            sl = node.slice
            if not (isinstance(sl, ast.Tuple) and len(sl.elts) == 2
                    and isinstance(sl.elts[1], ast.Constant) and isinstance(sl.elts[1].value, str)):
                out.append(f"{node.value.id}[...] needs (Tensor, \"dims\")")
                return
            dims = sl.elts[1].value
            if not dims.split() or not all(_DIM.match(d) or d == "..." for d in dims.split()):
                out.append(f"malformed dims {dims!r}")
            return  # the wrapped type is the tensor itself
        if isinstance(node, ast.Name) and node.id == "Tensor" or \
                isinstance(node, ast.Attribute) and node.attr == "Tensor":
            out.append("Tensor without a shape")
            return
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree.body)
    return out


def _annotations(module_name: str):
    """(qualified name, annotation string) of every public tensor-bearing slot of a module."""
    module = importlib.import_module(module_name)
    names = getattr(module, "__all__", None) or [n for n in vars(module) if not n.startswith("_")]
    for name in names:
        obj = getattr(module, name)
        if getattr(obj, "__module__", None) != module_name:
            continue  # re-exported from elsewhere: checked where it is defined
        if inspect.isfunction(obj):
            yield from _signature(f"{module_name}.{name}", obj)
        elif inspect.isclass(obj):
            qual = f"{module_name}.{name}"
            for field, ann in vars(obj).get("__annotations__", {}).items():
                if not field.startswith("_"):
                    yield f"{qual}.{field}", ann
            for attr, member in vars(obj).items():
                if attr.startswith("_") and attr not in ("__init__", "__call__"):
                    continue
                if attr == "__init__" and dataclasses.is_dataclass(obj):
                    continue  # the fields, already read
                if isinstance(member, property):
                    member = member.fget
                elif isinstance(member, (classmethod, staticmethod)):
                    member = member.__func__
                if inspect.isfunction(member):
                    yield from _signature(f"{qual}.{attr}", member)


def _signature(qual: str, fn):
    for pname, ann in fn.__annotations__.items():
        if isinstance(ann, str):
            yield (f"{qual} -> return" if pname == "return" else f"{qual}({pname})"), ann


def _all_problems() -> list[str]:
    out = []
    for module_name in MODULES:
        for where, ann in _annotations(module_name):
            out += [f"{where}: {ann!r}: {p}" for p in _problems(ann)]
    return out


def test_every_public_tensor_has_a_shape():
    problems = _all_problems()
    assert not problems, ("tensors without a shape annotation (write Float[Tensor, \"N 3\"], "
                          "see gush3r/typing.py):\n  " + "\n  ".join(problems))


def test_the_checker_sees_a_missing_shape():
    assert _problems('Float[Tensor, "N 3"]') == []
    assert _problems('Float[Tensor, "*B H W 3"] | None') == []
    assert _problems('list[Float[Tensor, "1 P _C"]]') == []
    assert _problems('Int[Tensor, " N"] | None') == []
    assert _problems('dict[str, Shaped[Tensor, "..."]]') == []
    assert _problems('Float[Tensor, "K 6*J"]') == []
    assert _problems('tuple[Int[Tensor, "K"], float | Bool[Tensor, "N"]]') == []
    assert _problems("Tensor") == ["Tensor without a shape"]
    assert _problems("torch.Tensor | None") == ["Tensor without a shape"]
    assert _problems('tuple[Float[Tensor, "N 3"], Tensor]') == ["Tensor without a shape"]
    assert _problems("Float[Tensor]") == ['Float[...] needs (Tensor, "dims")']
    assert _problems('Float[Tensor, "N, 3"]') == ["malformed dims 'N, 3'"]
    assert _problems('Float[Tensor, ""]') == ["malformed dims ''"]


def test_the_checker_reads_fields_methods_and_returns():
    found = dict(_annotations("gush3r.gaussians"))
    assert found["gush3r.gaussians.Gaussians.means"] == "Float[Tensor, 'N 3']"  # as stored
    assert "gush3r.gaussians.Gaussians.from_points(means)" in found
    assert "gush3r.gaussians.Gaussians.rotmats -> return" in found
    found = dict(_annotations("gush3r.render"))
    assert "gush3r.render.rasterize(background)" in found
    assert "gush3r.render.RenderOutput.rgb" in found


def test_the_annotations_are_annotated_tensors_at_run_time():
    hint = Float[torch.Tensor, "N 3"]
    assert typing.get_origin(hint) is typing.Annotated
    assert typing.get_args(hint) == (torch.Tensor, Shape("float", "N 3"))
    assert typing.get_args(Int[torch.Tensor, "K"])[1] == Shape("int", "K")
    assert typing.get_args(Bool[torch.Tensor, "H W"])[1] == Shape("bool", "H W")
    assert typing.get_args(Shaped[torch.Tensor, "..."])[1] == Shape("any", "...")
    with pytest.raises(TypeError, match="dims must be a string"):
        Float[torch.Tensor]


@pytest.mark.parametrize("qualname", [
    "gush3r.gaussians.Gaussians", "gush3r.camera.Camera", "gush3r.render.RenderOutput",
    "gush3r.foundation.prior.PriorFrame", "gush3r.foundation.prior.HumanPriors",
    "gush3r.body.base.BodyParams", "gush3r.body.base.BodyOutput",
    "gush3r.body.base.CanonicalBody", "gush3r.stream.scene_map.SceneMap",
])
def test_get_type_hints_reads_the_public_classes(qualname):
    module_name, _, name = qualname.rpartition(".")
    cls = getattr(importlib.import_module(module_name), name)
    hints = typing.get_type_hints(cls, include_extras=True)
    shaped = [h for h in hints.values() if typing.get_origin(h) is typing.Annotated]
    assert shaped, f"{qualname}: no shape-annotated field"
    assert all(isinstance(typing.get_args(h)[1], Shape) for h in shaped)
    plain = typing.get_type_hints(cls)  # the extras stripped: plain Tensor
    assert all(plain[k] is torch.Tensor for k, h in hints.items() if h in shaped)
    if dataclasses.is_dataclass(cls):
        assert {f.name for f in dataclasses.fields(cls)} <= set(hints)
