"""The CPU kernel of the hard-min fast path: ``csrc/hard_raster.c``, built on first use.

The torch path (:func:`~torchconic.raster.pixel_pairs`, :func:`~torchconic.raster.rasterize_pairs`,
the moments of :func:`~torchconic.jacobian.normal_equations`) spends most of a 3-camera
320x240 solver iteration in the fixed cost of a few hundred tensor ops over the
(conic, pixel) pairs. The C kernel does the same work as two plain loops over each
conic's exact row spans: one renders (per-pixel max and winner), one accumulates the
winners' 5x5 moments and the cost. It mirrors the torch arithmetic operation by
operation, so it finds the same pixels and the same winners; it is tested against the
torch path (``tests/test_cpu_kernel.py``), which stays the reference and the path for
CUDA, soft-min and autograd.

**Build.** No build step at install: the first call compiles the C file with the
system's C compiler (``$CC`` or ``cc``; about a second, no torch or Python headers)
into ``$TORCHCONIC_CACHE`` (default ``~/.cache/torchconic``, else a private temporary folder;
a folder or library that another user could write is not used),
named by a hash of the source and flags, and loads it with :mod:`ctypes`. Where there is
no compiler, or ``TORCHCONIC_CPU_KERNEL=0`` is set, :func:`available` is False and the
torch path is used (the reason is logged once).
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from importlib import resources
from typing import Optional, Tuple

import torch

__all__ = ["available", "hand_twists", "hard_raster", "project_twists"]

log = logging.getLogger(__name__)

_FLAGS = ["-O3", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math", "-std=c99"]
_NUM_SUMS = 17
_library: Optional[ctypes.CDLL] = None
_failed: Optional[str] = None


def _private(path: str) -> bool:
    """Owned by this user and writable by nobody else (a shared folder must not hand us a library)."""
    st = os.stat(path)
    return (not hasattr(os, "getuid") or st.st_uid == os.getuid()) and not st.st_mode & 0o022


def _cache_dir() -> str:
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    for folder in (os.environ.get("TORCHCONIC_CACHE"), os.path.join(os.path.expanduser("~"), ".cache", "torchconic"),
                   os.path.join(tempfile.gettempdir(), f"torchconic-{uid}")):
        if folder:
            try:
                os.makedirs(folder, mode=0o700, exist_ok=True)
                if os.access(folder, os.W_OK) and _private(folder):
                    return folder
            except OSError:
                continue
    raise OSError("no private writable cache folder (set TORCHCONIC_CACHE)")


def _build() -> ctypes.CDLL:
    source = resources.files("torchconic").joinpath("csrc/hard_raster.c").read_bytes()
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not compiler:
        raise OSError("no C compiler (set CC)")
    digest = hashlib.sha256(source + " ".join([compiler, *_FLAGS]).encode()).hexdigest()[:16]
    path = os.path.join(_cache_dir(), f"hard_raster_{digest}.so")
    if os.path.exists(path) and not _private(path):
        os.remove(path)  # not ours alone: build it again
    if not os.path.exists(path):
        with tempfile.TemporaryDirectory() as tmp:
            src = os.path.join(tmp, "hard_raster.c")
            with open(src, "wb") as f:
                f.write(source)
            built = os.path.join(tmp, "hard_raster.so")
            run = subprocess.run([compiler, *_FLAGS, "-o", built, src, "-lm"], capture_output=True, text=True)
            if run.returncode != 0:
                raise OSError(f"{compiler} failed: {run.stderr.strip().splitlines()[-1:] or run.returncode}")
            staged = f"{path}.{os.getpid()}"
            shutil.copyfile(built, staged)
            os.replace(staged, path)  # atomic: concurrent builders agree on the result
    lib = ctypes.CDLL(path)
    args = [ctypes.c_int64] * 4 + [ctypes.c_void_p] * 3 + [ctypes.c_double] * 3 + [ctypes.c_void_p] * 5
    for name in ("hard_raster_f32", "hard_raster_f64"):
        getattr(lib, name).argtypes, getattr(lib, name).restype = args, None
    args = [ctypes.c_int64] * 3 + [ctypes.c_void_p] * 5 + [ctypes.c_double] + [ctypes.c_void_p] * 4
    for name in ("project_twists_f32", "project_twists_f64"):
        getattr(lib, name).argtypes, getattr(lib, name).restype = args, None
    args = [ctypes.c_int64] * 4 + [ctypes.c_void_p] * 9 + [ctypes.c_double] + [ctypes.c_void_p] * 4
    for name in ("hand_twists_f32", "hand_twists_f64"):
        getattr(lib, name).argtypes, getattr(lib, name).restype = args, None
    return lib


def available() -> bool:
    """Whether the kernel is built and loaded (builds it on the first call)."""
    global _library, _failed
    if _library is not None:
        return True
    if _failed is not None:
        return False
    if os.environ.get("TORCHCONIC_CPU_KERNEL", "1") == "0":
        _failed = "disabled by TORCHCONIC_CPU_KERNEL=0"
    else:
        try:
            _library = _build()
            return True
        except OSError as err:
            _failed = str(err)
    log.info("torchconic CPU kernel not used (%s): the torch path renders instead", _failed)
    return False


def _check_cpu(*tensors: torch.Tensor) -> None:
    """The loops read raw host memory: refuse anything else (a CUDA pointer would crash the process)."""
    if not available():
        raise RuntimeError(f"the torchconic CPU kernel is not available: {_failed}")
    for t in tensors:
        if t.device.type != "cpu":
            raise ValueError(f"the torchconic CPU kernel takes CPU tensors, got one on {t.device}")


def hard_raster(center: torch.Tensor, precision: torch.Tensor, valid: torch.Tensor, image_size: Tuple[int, int],
                edge_width: float = 0.0, saturation: float = 1.0, target: Optional[torch.Tensor] = None):
    """Hard-min render (and, with ``target``, the winners' moments) of normalised conics.

    Args:
        center: (B, C, E, 2); precision: (B, C, E, 2, 2); valid: (B, C, E) bool.
        image_size: (H, W).
        edge_width, saturation: the profile options of :mod:`torchconic.raster`.
        target: optional (B, C, H, W).

    Returns:
        image (B, C, H, W); with ``target`` also ``sums`` (B * C * E, 17) in float64: per conic
        the 12 monomial sums ``c^2 du^a dv^b`` (degree 2-4, in the order of
        ``torchconic.jacobian._MOMENT_TERMS``) and the 5 sums ``c r psi``, and ``cost`` (B,).
    """
    _check_cpu(center, precision, valid, *([] if target is None else [target]))
    B, C, E = valid.shape
    H, W = image_size
    dtype = center.dtype
    c = center.detach().contiguous()
    A = precision.detach().to(dtype).contiguous()
    ok = valid.to(torch.uint8).contiguous()
    image = torch.empty(B, C, H, W, dtype=dtype)
    winner = torch.empty(B * C * H * W, dtype=torch.int32)
    fn = _library.hard_raster_f32 if dtype == torch.float32 else _library.hard_raster_f64
    if target is None:
        fn(B * C * E, E, H, W, c.data_ptr(), A.data_ptr(), ok.data_ptr(), 1.0 + edge_width, edge_width, saturation,
           None, image.data_ptr(), winner.data_ptr(), None, None)
        return image
    t = target.detach().to(dtype).contiguous()
    sums = torch.empty(B * C * E, _NUM_SUMS, dtype=torch.float64)
    cost = torch.empty(B * C, dtype=torch.float64)
    fn(B * C * E, E, H, W, c.data_ptr(), A.data_ptr(), ok.data_ptr(), 1.0 + edge_width, edge_width, saturation,
       t.data_ptr(), image.data_ptr(), winner.data_ptr(), sums.data_ptr(), cost.data_ptr())
    return image, sums, cost.view(B, C).sum(1)


def project_twists(centers: torch.Tensor, shapes: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor):
    """Conics and their field tangents under the 6 world twists, as loops.

    Equal (to rounding) to :func:`~torchconic.projection.project_ellipsoid_twists` followed by
    :func:`~torchconic.jacobian.field_tangents`.

    Args:
        centers: (B, E, 3); shapes: (B, E, 3, 3); K, R: (C, 3, 3); t: (C, 3).

    Returns:
        center (B, C, E, 2), precision (B, C, E, 2, 2), valid (B, C, E) bool and W (B, C, E, 6, 5).
    """
    _check_cpu(centers, shapes, K, R, t)
    from .projection import _MIN_KAPPA

    B, E = centers.shape[:2]
    C = K.shape[0]
    dtype = centers.dtype
    inputs = [v.detach().to(dtype).contiguous() for v in (centers, shapes, K, R, t)]
    center = torch.empty(B, C, E, 2, dtype=dtype)
    precision = torch.empty(B, C, E, 2, 2, dtype=dtype)
    valid = torch.empty(B, C, E, dtype=torch.uint8)
    W = torch.empty(B, C, E, 6, 5, dtype=dtype)
    fn = _library.project_twists_f32 if dtype == torch.float32 else _library.project_twists_f64
    fn(B, C, E, *(v.data_ptr() for v in inputs), _MIN_KAPPA, center.data_ptr(), precision.data_ptr(),
       valid.data_ptr(), W.data_ptr())
    return center, precision, valid.bool(), W


def hand_twists(hand, x: torch.Tensor):
    """The hand's ellipsoids and per-parameter twists, as loops.

    Equal (to rounding) to :meth:`~torchconic.hand.HandModel.ellipsoid_twists`.

    Args:
        hand: a :class:`~torchconic.hand.HandModel`.
        x: (B, D) states.

    Returns:
        centers (B, E, 3), shapes (B, E, 3, 3), directions (B, E, 6, D).
    """
    _check_cpu(x, hand.lengths)
    from .rotations import _SERIES_BELOW

    hand._check_state(x)
    B, D = x.shape
    NB, E = hand.num_bones, hand.num_ellipsoids
    dtype = x.dtype
    floats = [hand._cast(name, x).contiguous() for name in
              ("rest_rotations", "lengths", "ellipsoid_translation", "ellipsoid_local_shape")]
    ints = [hand._mobile, hand.parents, hand.ellipsoid_bone]
    moves = hand._ellipsoid_moves.to(torch.uint8)
    xc = x.detach().contiguous()
    centers = torch.empty(B, E, 3, dtype=dtype)
    shapes = torch.empty(B, E, 3, 3, dtype=dtype)
    directions = torch.empty(B, E, 6, D, dtype=dtype)
    work = torch.empty(27 * NB + 6 * D, dtype=dtype)
    fn = _library.hand_twists_f32 if dtype == torch.float32 else _library.hand_twists_f64
    fn(B, NB, D, E, xc.data_ptr(), floats[0].data_ptr(), ints[0].data_ptr(), ints[1].data_ptr(), floats[1].data_ptr(),
       ints[2].data_ptr(), floats[2].data_ptr(), floats[3].data_ptr(), moves.data_ptr(), _SERIES_BELOW,
       centers.data_ptr(), shapes.data_ptr(), directions.data_ptr(), work.data_ptr())
    return centers, shapes, directions
