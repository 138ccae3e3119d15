"""Shape checks for public entry points.

A tiny shape grammar in the spirit of kornia's ``KORNIA_CHECK_SHAPE``: each
entry of ``shape`` is either an integer string (that dimension must have that
size), a name (any size, but equal names must agree), or ``"*"`` (any number
of leading dimensions, only first).

Example:
    >>> check_shape(torch.zeros(2, 5, 3, 3), ["*", "3", "3"], "rotation")
"""
from __future__ import annotations

from typing import Sequence

import torch

from .errors import ShapeError

__all__ = ["ShapeError", "check_shape"]


def check_shape(x: torch.Tensor, shape: Sequence[str], name: str = "tensor") -> dict:
    """Check ``x.shape`` against ``shape`` and return the sizes bound to names.

    Args:
        x: the tensor to check.
        shape: e.g. ``["*", "3", "3"]`` or ``["B", "E", "4", "4"]``.
        name: how the tensor is called in the error message.

    Returns:
        dict from dimension names to their sizes.

    Raises:
        ShapeError: one line saying the expected and the actual shape.
    """
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor of shape {list(shape)}, got {type(x).__name__}")
    dims = list(shape)
    actual = tuple(x.shape)
    star = len(dims) > 0 and dims[0] == "*"
    tail = dims[1:] if star else dims
    ok = len(actual) >= len(tail) if star else len(actual) == len(tail)
    bound: dict = {}
    if ok:
        for want, got in zip(tail, actual[len(actual) - len(tail):]):
            if want.isdigit():
                ok = int(want) == got
            else:
                ok = bound.setdefault(want, got) == got
            if not ok:
                break
    if not ok:
        raise ShapeError(f"{name}: expected shape {list(shape)}, got {list(actual)}")
    return bound
