"""The one shared checking helper: shape checks with messages that say what was expected.

Shape specs are strings of space-separated dimension names or integers, e.g. ``"B 3 H W"``.
A name binds to the size it first meets, so the same name must have the same size everywhere
in one call of :func:`check_shapes`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from mvs.errors import ShapeError


def _shape_of(x: Any) -> tuple[int, ...]:
    shape = getattr(x, "shape", None)
    if shape is None:
        raise ShapeError(f"expected a tensor or array, got {type(x).__name__}")
    return tuple(int(s) for s in shape)


def check_shape(x: Any, spec: str, name: str = "tensor", sizes: dict[str, int] | None = None) -> dict[str, int]:
    """Check that ``x`` has the shape ``spec``; return the bound dimension sizes.

    Args:
        x: a tensor or array.
        spec: dimension names or integers separated by spaces, e.g. ``"B 3 H W"``; ``*`` matches any size.
        name: the argument's name, used in the error message.
        sizes: sizes already bound by earlier checks (updated in place and returned).

    Raises:
        ShapeError: when the rank or a dimension differs.
    """
    sizes = {} if sizes is None else sizes
    dims = spec.split()
    shape = _shape_of(x)
    if len(shape) != len(dims):
        raise ShapeError(f"{name}: expected shape ({spec}) of rank {len(dims)}, got {shape}")
    for dim, size in zip(dims, shape, strict=True):
        if dim == "*":
            continue
        if dim.lstrip("-").isdigit():
            if size != int(dim):
                raise ShapeError(f"{name}: expected shape ({spec}), got {shape} (dimension {dim} is {size})")
            continue
        bound = sizes.setdefault(dim, size)
        if bound != size:
            raise ShapeError(f"{name}: expected shape ({spec}) with {dim}={bound}, got {shape}")
    return sizes


def check_shapes(pairs: Sequence[tuple[Any, str, str]]) -> dict[str, int]:
    """Check several ``(x, spec, name)`` triples with shared dimension names; return the sizes."""
    sizes: dict[str, int] = {}
    for x, spec, name in pairs:
        check_shape(x, spec, name, sizes)
    return sizes


def require(condition: bool, error: type[Exception], message: str) -> None:
    """Raise ``error(message)`` unless ``condition`` holds."""
    if not condition:
        raise error(message)
