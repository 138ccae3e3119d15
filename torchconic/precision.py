"""Mixed precision: torchconic's geometry and fields run in float32 (or float64) under ``torch.autocast``.

``torch.autocast`` runs matrix products in float16/bfloat16 to save time in a network; the
conic fields and the kinematics do not survive that (see :func:`outside_autocast`), so the
library's public entry points (the hand's geometry, the renderer) are decorated with
:func:`outside_autocast`, the way autocast itself keeps precision-sensitive ops in float32.
A pipeline under autocast gets float32 images and gradients and can cast them as it likes.
"""
from __future__ import annotations

import functools
from contextlib import ExitStack, contextmanager
from typing import Callable, Iterator, List

import torch

__all__ = ["AUTOCAST_DEVICES", "LOW_PRECISION", "autocast_disabled", "full_precision", "outside_autocast"]

LOW_PRECISION = (torch.float16, torch.bfloat16)
AUTOCAST_DEVICES = ("cpu", "cuda")


def full_precision(value):
    """``value`` with float16/bfloat16 tensors (also inside a NamedTuple such as Conics) in float32."""
    if isinstance(value, torch.Tensor):
        return value.float() if value.dtype in LOW_PRECISION else value
    if isinstance(value, tuple) and hasattr(value, "_fields"):
        return type(value)(*(full_precision(v) for v in value))
    return value


@contextmanager
def autocast_disabled() -> Iterator[List[str]]:
    """Turn ``torch.autocast`` off on every device where it is on; yields those devices."""
    active = [d for d in AUTOCAST_DEVICES if torch.is_autocast_enabled(d)]
    with ExitStack() as stack:
        for device in active:
            stack.enter_context(torch.autocast(device, enabled=False))
        yield active


def outside_autocast(fn: Callable) -> Callable:
    """Run ``fn`` outside ``torch.autocast``, in float32 for half-precision inputs.

    The fields ``d^T A d`` and the soft-min weights ``exp(a / tau)`` lose all their digits
    in bfloat16 (measured: 0.24 of alpha off at tau = 0.05), and millimetre positions keep
    about 0.5 mm at 100 mm, so, as autocast does for its precision-sensitive ops, the hand's
    geometry and the renderer compute in float32 and return float32 (the renderer's analytic
    derivatives too: its backward and forward-mode rules run under :func:`autocast_disabled`).
    """
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not any(torch.is_autocast_enabled(d) for d in AUTOCAST_DEVICES):  # the usual case, kept cheap
            return fn(*args, **kwargs)
        with autocast_disabled():
            return fn(*(full_precision(a) for a in args), **{k: full_precision(v) for k, v in kwargs.items()})
    return wrapper
