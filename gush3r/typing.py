"""Shape annotations for tensors in signatures: ``means: Float[Tensor, "N 3"]``.

The convention (DESIGN.md: "shapes in signatures are annotated"): a tensor parameter, field or
return value is written ``Float[Tensor, "dims"]`` (``Int``, ``Bool`` for integer and boolean
tensors, ``Shaped`` when the dtype may be either), with jaxtyping's dims string: names and
sizes separated by spaces (``"B H W 3"``), ``*B`` for any number of leading axes, ``...`` for
any shape, ``_C`` for a size the annotation names but does not tie to others. A dims string
that is one name takes a leading space (``Float[Tensor, " N"]``): ruff would read ``"N"`` as a
forward reference to an undefined name (F821; the other strings are not Python expressions,
F722 is off in pyproject.toml).

Nothing is checked or evaluated at run time: every module of the package starts with
``from __future__ import annotations``, so annotations stay strings. A static checker sees
jaxtyping's own types (when jaxtyping is installed; it is no dependency of the package).
At run time the names below build ``typing.Annotated[Tensor, Shape(...)]``, so
``typing.get_type_hints`` and :mod:`dataclasses` read the annotations as usual (the hint is
``Tensor``; ``include_extras=True`` keeps the :class:`Shape`).

The module is ``gush3r.typing``; inside the package ``import typing`` still means the
standard library (imports are absolute), so the name shadows nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any

__all__ = ["Bool", "Float", "Int", "Shape", "Shaped"]


@dataclass(frozen=True)
class Shape:
    """The metadata of one shape annotation: the dtype kind and the dims string.

    Attributes:
        kind: "float", "int", "bool" or "any".
        dims: jaxtyping's dims string, e.g. ``"N 3"``, ``"*B 4 4"``, ``"..."``.
    """

    kind: str
    dims: str


class _ShapeAnnotation:
    """``Float``, ``Int``, ``Bool``, ``Shaped``: ``X[Tensor, "dims"]`` is
    ``Annotated[Tensor, Shape(kind, "dims")]``."""

    def __init__(self, kind: str) -> None:
        self._kind = kind

    def __getitem__(self, item: tuple[Any, str]) -> Any:
        if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[1], str)):
            raise TypeError(f"{self!r}[array_type, dims]: dims must be a string such as "
                            f"\"N 3\", got {item!r}")
        array_type, dims = item
        return Annotated[array_type, Shape(self._kind, dims)]

    def __repr__(self) -> str:
        return {"any": "Shaped"}.get(self._kind, self._kind.capitalize())


if TYPE_CHECKING:
    from jaxtyping import Bool, Float, Int, Shaped
else:
    Float = _ShapeAnnotation("float")
    Int = _ShapeAnnotation("int")
    Bool = _ShapeAnnotation("bool")
    Shaped = _ShapeAnnotation("any")
