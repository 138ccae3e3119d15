"""The one switch between the two implementations: the compiled CPU kernel or torch.

The torch path (:mod:`~torchconic.raster`, :mod:`~torchconic.jacobian`, the hand's torch
kinematics) is the reference and the path for CUDA, soft-min and every derivative. The C
kernel (:mod:`~torchconic.cpu_kernel`) computes the same hard-mode values as loops on the
CPU. Every caller asks :func:`kernel_applies` and nothing else, so the rule lives here:

* the kernel is built and loaded (``TORCHCONIC_CPU_KERNEL=0`` turns it off for the process),
  and no :func:`torch_only` block is active;
* the input is a CPU tensor of float32 or float64;
* no derivative is wanted of any tensor involved (:func:`wants_derivative`): forward-mode AD
  and ``torch.func`` transforms take the torch path (its jvp and vmap rules);
* or, for the culled renders with their own backward (the learning path), autograd's reverse
  mode is wanted of the main input only (:func:`kernel_differentiates`): the kernel renders
  and its VJP (``cpu_kernel.field_vjp``) runs the backward, hard and soft mode alike.

Example:
    >>> with torch_only():   # compare the two paths, or time the torch one
    ...     image = renderer(x)
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch
from torch.autograd import forward_ad

from . import cpu_kernel

__all__ = ["kernel_applies", "kernel_differentiates", "torch_only", "wants_derivative"]

_torch_only = 0  # depth of torch_only() blocks


def _transform_active() -> bool:
    """A ``torch.func`` transform or a forward-mode AD level is active (else no tensor can carry a tangent)."""
    return torch._C._functorch.maybe_current_level() is not None or forward_ad._current_level >= 0


def wants_derivative(x: torch.Tensor) -> bool:
    """True under autograd recording, forward-mode AD, or a ``torch.func`` transform of ``x``."""
    if torch.is_grad_enabled() and x.requires_grad:
        return True
    if not _transform_active():  # the common case, checked once instead of per tensor (hot path)
        return False
    if torch._C._functorch.is_functorch_wrapped_tensor(x):
        return True
    return forward_ad.unpack_dual(x).tangent is not None


def kernel_applies(x: torch.Tensor, *others: torch.Tensor) -> bool:
    """Whether the C kernel may compute with ``x`` (and ``others``) instead of torch.

    Args:
        x: the computation's main input (a state, or conic centres): its device and dtype decide.
        others: further tensors the computation reads (the body's and cameras' own tensors);
            none of them may want a derivative either.
    """
    if _torch_only or x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64):
        return False
    if wants_derivative(x):
        return False
    # One global test instead of a per-tensor one (the hot path): without a transform or a
    # forward-AD level, only requires_grad can ask for a derivative.
    if _transform_active():
        wanted = any(t.is_floating_point() and wants_derivative(t) for t in others)
    else:
        wanted = torch.is_grad_enabled() and any(t.requires_grad for t in others)
    return not wanted and cpu_kernel.available()


def kernel_differentiates(x: torch.Tensor, *others: torch.Tensor) -> bool:
    """Whether the C kernel may render from ``x`` and run the backward of that render (reverse mode).

    As :func:`kernel_applies`, except that ``x`` may require grad: no forward-mode AD level
    or ``torch.func`` transform is active (their rules are the torch path's), and none of
    ``others`` (tensors whose derivative the kernel's backward would not give) wants one.

    Args:
        x: the input the kernel's backward differentiates (a state, conic parameters, dual quadrics).
        others: further tensors the render reads.
    """
    if _torch_only or x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64):
        return False
    if _transform_active():
        return False
    if torch.is_grad_enabled() and any(t.requires_grad for t in others):
        return False
    return cpu_kernel.available()


@contextmanager
def torch_only() -> Iterator[None]:
    """Within this block every computation takes the torch path (for comparisons and benchmarks)."""
    global _torch_only
    _torch_only += 1
    try:
        yield
    finally:
        _torch_only -= 1
