"""The CPU kernel of the fast paths (tracking and learning): ``csrc/hard_raster.c``, built on first use.

The torch path (:func:`~torchconic.raster.pixel_pairs`, :func:`~torchconic.raster.rasterize_pairs`,
the moments of :func:`~torchconic.jacobian.normal_equations`) spends most of a 3-camera
320x240 solver iteration in the fixed cost of a few hundred tensor ops over the
(conic, pixel) pairs. The C kernel does the same work as two plain loops over each
conic's exact row spans: one renders (per-pixel max and winner), one accumulates the
winners' 5x5 moments and the cost. It follows the torch arithmetic, so it finds the same
pixels and winners up to rounding; it is tested against the torch path
(``tests/test_cpu_kernel.py``, by tolerances), which stays the reference and the path for
CUDA, forward-mode AD and ``torch.func``. Which path runs is decided in :mod:`torchconic.backend` only.
:func:`hard_moments` splits each image into tiles of 32 rows over :func:`moment_threads` threads
(a conic's sums are its tiles' sums added in row order, so the result does not depend on the
count): a tracker's 3-camera frame is too few images to split by image. Measured on a 2-core AMD
EPYC (3 cameras 320x240, float32, median of 1000 alternating calls): 0.89 ms on one thread,
0.63 ms on two.

**The learning path** (``csrc/field_raster_impl.h``): :func:`field_raster` renders the hard
or the soft field (the soft-min blend in one pass per pair, with the weights below
:func:`soft_margin` left out: within rounding), :func:`field_vjp` is its reverse-mode product
with the same row spans (per-conic sums from which any tangents give the gradient), and
:func:`tangent_vjp` maps those sums through the analytic tangents to a state or to dual
quadrics. The renderer's and the rasteriser's autograd Functions use them on the CPU
(:func:`~torchconic.backend.kernel_differentiates` decides), so ``loss.backward()`` runs no
torch ops over pixel pairs. Both field kernels split the batch and cameras by image over
:func:`render_threads` threads (:func:`get_threads`: ``torch.get_num_threads()`` unless
:func:`set_threads` says otherwise; POSIX threads started per call, none spinning between
calls; the result does not depend on the count).

**Entry points.** :func:`hard_raster`, :func:`hard_moments`, :func:`project_twists`,
:func:`hand_twists`, :func:`field_raster`, :func:`field_vjp`, :func:`tangent_vjp` and
:func:`silhouette_overlap` (the render's silhouette against the data's, counted without the image);
:func:`hand_equations`, the tracker's normal equations as one call (:func:`hand_twists`,
:func:`project_twists`, :func:`hard_moments` and :func:`moment_equations` inside the C, the same
bits as :func:`hand_equations_in_parts`, their calls from Python); :func:`lm_step` and
:func:`lm_trial`, the solver's damped step and its trial state around it. Each checks
every tensor before it reaches C: the documented shape (:class:`~torchconic.errors.ShapeError`,
naming the argument), a CPU device and one floating
dtype (float32 or float64, the main input's) for all real tensors
(:class:`~torchconic.errors.TorchconicError`, naming the argument). Non-contiguous tensors
are accepted and copied to contiguous memory (the C reads dense row-major arrays).
Gradients are not tracked (the inputs are detached): the autograd Functions of
:mod:`~torchconic.renderer` and :mod:`~torchconic.raster` call :func:`field_vjp` in their backward.

**Constants.** Everything the C shares with the torch code comes from Python at each call:
the rotation series and its threshold (:mod:`torchconic.rotations`), ``_MIN_KAPPA``
(:mod:`torchconic.projection`), the layout of the moment sums (:func:`sum_layout`, derived
from :data:`torchconic.jacobian._MOMENT_TERMS`). Work buffer sizes are asked from the C.

**Build.** No build step at install: the first call of :func:`available` compiles the C
sources with the system's C compiler (``$CC``, else ``cc``, ``gcc`` or ``clang``; about a
second, no torch or Python headers; ``-pthread``) into ``$TORCHCONIC_CACHE`` (default
``~/.cache/torchconic``, else a private temporary folder; a folder or library that another
user could write is not used) and loads it with :mod:`ctypes`. Building on first use keeps
``pip install`` a pure-Python install (editable installs and wheels alike, no compiler
needed to install, nothing platform-specific in the wheel) while any machine with a C
compiler gets the fast path. The library's name is a hash of the sources, the flags, the
platform (``sys.platform``, ``platform.machine()``) and the compiler's path and version
(first line of ``<cc> --version``), so a home folder shared between machines never loads a
foreign build. When no compiler is found or the build fails, one :class:`RuntimeWarning`
per process says that the torch path (about 6x slower) is used and how to get the fast
path (install a C compiler such as gcc, or set ``CC``). ``TORCHCONIC_CPU_KERNEL=0``
disables the kernel on purpose: that is logged at info level, without a warning.
"""
from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
import weakref
from importlib import resources
from typing import TYPE_CHECKING, Dict, Iterator, List, NamedTuple, Optional, Sequence, Tuple

import torch

from .check import check_shape
from .errors import TorchconicError
from .projection import _MIN_KAPPA  # neither module imports this one
from .rotations import _SERIES, _SERIES_BELOW

if TYPE_CHECKING:  # raster imports this module: no import cycle at run time
    from .hand import HandModel
    from .raster import RenderSettings

__all__ = ["FieldRaster", "HandTwists", "HardMoments", "ProjectedTwists", "available", "field_raster", "field_vjp",
           "get_threads", "hand_ellipsoids", "hand_equations", "hand_equations_in_parts", "hand_twists", "hard_moments",
           "hard_raster", "lm_step", "lm_trial", "moment_equations", "moment_threads", "one_thread", "project_conics",
           "project_twists", "render_threads", "set_threads", "silhouette_overlap", "soft_margin", "sum_layout",
           "tangent_vjp", "threads_setting"]

log = logging.getLogger(__name__)

_SOURCES = ("hard_raster.c", "hard_raster_impl.h", "field_raster_impl.h", "lm_step_impl.h")  # the .c includes the rest; all hashed
_FLAGS = ["-O3", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math", "-std=c99", "-pthread"]
_library: Optional[ctypes.CDLL] = None
_failed: Optional[str] = None
_versions: Dict[str, str] = {}  # compiler path -> first line of its --version, per process
_build_lock = threading.Lock()


class HardMoments(NamedTuple):
    """:func:`hard_moments`' result.

    Attributes:
        image: (B, C, H, W) the hard-min render, in the inputs' dtype.
        sums: (B * C * E, S) float64 per conic: the moment sums in the :func:`sum_layout` order
            (S = 17: 12 monomials ``c^2 du^a dv^b``, then 5 features ``c r psi``); turn them into
            moments with :func:`~torchconic.jacobian.moments_from_sums`.
        cost: (B,) float64 ``sum (target - image)^2`` over cameras and pixels.
    """

    image: torch.Tensor
    sums: torch.Tensor
    cost: torch.Tensor


class ProjectedTwists(NamedTuple):
    """:func:`project_twists`' result: normalised conics and their field tangents.

    Attributes:
        center: (B, C, E, 2); precision: (B, C, E, 2, 2); valid: (B, C, E) bool;
        tangents: (B, C, E, 6, 5) field tangents under the 6 world twists
            (:func:`~torchconic.jacobian.field_tangents`).
    """

    center: torch.Tensor
    precision: torch.Tensor
    valid: torch.Tensor
    tangents: torch.Tensor


class HandTwists(NamedTuple):
    """:func:`hand_twists`' result, as :meth:`~torchconic.hand.HandModel.ellipsoid_twists`.

    Attributes:
        centers: (B, E, 3); shapes: (B, E, 3, 3); twists: (B, E, 6, D) the world twist of each
            state parameter acting on each ellipsoid.
    """

    centers: torch.Tensor
    shapes: torch.Tensor
    twists: torch.Tensor


# ---------------------------------------------------------------------------------- build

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


def _compiler() -> str:
    """Path of the C compiler: ``$CC``, else ``cc``, ``gcc`` or ``clang`` on the PATH."""
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not compiler:
        raise OSError("no C compiler found")
    return compiler


def _compiler_version(compiler: str) -> str:
    """First line of ``<compiler> --version`` (cached per process): part of the library's name."""
    if compiler not in _versions:
        try:
            run = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60)
        except (OSError, subprocess.SubprocessError) as err:
            raise OSError(f"cannot run the C compiler {compiler!r}: {err}") from None
        lines = (run.stdout or run.stderr).strip().splitlines()
        if run.returncode != 0 or not lines:
            raise OSError(f"{compiler} --version failed")
        _versions[compiler] = lines[0]
    return _versions[compiler]


def _library_name(sources: Dict[str, bytes], compiler: str) -> str:
    """File name of the built library: a hash of everything that makes the binary what it is."""
    h = hashlib.sha256()
    for name in sorted(sources):
        h.update(name.encode() + b"\0" + sources[name] + b"\0")
    for part in (sys.platform, platform.machine(), compiler, _compiler_version(compiler), *_FLAGS):
        h.update(part.encode() + b"\0")
    return f"hard_raster_{h.hexdigest()[:16]}.so"


def _build() -> ctypes.CDLL:
    folder = resources.files("torchconic").joinpath("csrc")
    sources = {name: folder.joinpath(name).read_bytes() for name in _SOURCES}
    compiler = _compiler()
    path = os.path.join(_cache_dir(), _library_name(sources, compiler))
    if os.path.exists(path) and not _private(path):
        os.remove(path)  # not ours alone: build it again
    if not os.path.exists(path):
        with tempfile.TemporaryDirectory() as tmp:
            for name, text in sources.items():
                with open(os.path.join(tmp, name), "wb") as f:
                    f.write(text)
            built = os.path.join(tmp, "hard_raster.so")
            run = subprocess.run([compiler, *_FLAGS, "-o", built, os.path.join(tmp, _SOURCES[0]), "-lm"],
                                 capture_output=True, text=True)
            if run.returncode != 0:
                raise OSError(f"{compiler} failed: {run.stderr.strip().splitlines()[-1:] or run.returncode}")
            staged = f"{path}.{os.getpid()}"
            shutil.copyfile(built, staged)
            os.replace(staged, path)  # atomic: concurrent builders agree on the result
    return _declare(ctypes.CDLL(path))


def _declare(lib: ctypes.CDLL) -> ctypes.CDLL:
    """ctypes signatures of the C entry points (see hard_raster_impl.h for their documentation)."""
    i64, ptr, f64, i32 = ctypes.c_int64, ctypes.c_void_p, ctypes.c_double, ctypes.c_int
    signatures = {
        "hard_raster": [i64] * 4 + [ptr] * 3 + [f64] * 4 + [ptr] * 3 + [i64] + [ptr] * 3 + [i64],
        "project_twists": [i64] * 3 + [ptr] * 5 + [f64] + [ptr] * 4,
        "hand_twists": [i64] * 4 + [ptr] * 9 + [f64, ptr, i64] + [ptr] * 4 + [i64],
        "field_raster": [i64] * 4 + [ptr] * 3 + [f64] * 5 + [i64] + [ptr] * 3,
        "field_vjp": [i64] * 4 + [ptr] * 3 + [f64] * 5 + [i64] + [ptr] * 5,
        "silhouette_overlap": [i64] * 4 + [ptr] * 3 + [f64] * 3 + [ptr] + [f64] * 2 + [i64, ptr],
        "tangent_vjp": [i64] * 5 + [ptr] * 5,
        "moment_equations": [i64] * 6 + [ptr] * 8,
        "lm_step": [i64] * 2 + [ptr] * 4 + [f64] + [ptr] * 3,
        "lm_trial": [i64] * 2 + [ptr] * 8 + [f64, i64] + [ptr] * 3,
        "hand_equations": [i64] * 4 + [ptr] * 9 + [f64, ptr, i64] + [i64] + [ptr] * 3 + [f64] + [i64] * 2
                          + [f64] * 4 + [ptr, i64] + [ptr] * 2 + [i64] + [ptr] * 4 + [i64],
    }
    for name, args in signatures.items():
        for suffix in ("_f32", "_f64"):
            fn = getattr(lib, name + suffix)
            fn.argtypes, fn.restype = args, i32
    for suffix in ("_f32", "_f64"):
        size = getattr(lib, "hand_equations_work_size" + suffix)
        size.argtypes, size.restype = [i64] * 6, i64
    lib.hand_twists_work_size.argtypes, lib.hand_twists_work_size.restype = [i64, i64], i64
    lib.sum_layout_max_power.argtypes, lib.sum_layout_max_power.restype = [], i64
    lib.threads_supported.argtypes, lib.threads_supported.restype = [], i64
    return lib


def available() -> bool:
    """Whether the kernel is built and loaded (builds it on the first call).

    ``TORCHCONIC_CPU_KERNEL=0`` disables it (logged at info level). A missing compiler or a
    failed build gives one :class:`RuntimeWarning` per process; either way the torch path runs.
    """
    if _library is not None:
        return True
    if _failed is not None:
        return False
    with _build_lock:  # threads of one process asking at once (the tracker's read-ahead) build it once
        return _load()


def _load() -> bool:
    """:func:`available`'s body, under its lock."""
    global _library, _failed
    if _library is not None or _failed is not None:
        return _library is not None
    if os.environ.get("TORCHCONIC_CPU_KERNEL", "1") == "0":
        _failed = "disabled by TORCHCONIC_CPU_KERNEL=0"
        log.info("torchconic CPU kernel %s: the torch path renders instead", _failed)
        return False
    try:
        _library = _build()
        return True
    except OSError as err:
        _failed = str(err)
    warnings.warn(f"torchconic: the C kernel of the CPU fast path could not be built ({_failed}); the torch path "
                  "(about 6x slower on CPU) is used instead. For the fast path install a C compiler such as gcc, "
                  "or set CC to one; TORCHCONIC_CPU_KERNEL=0 silences this.", RuntimeWarning, stacklevel=3)
    return False


def _lib() -> ctypes.CDLL:
    if not available():
        raise RuntimeError(f"the torchconic CPU kernel is not available: {_failed}")
    return _library


def _call(fn_name: str, dtype: torch.dtype, *args) -> None:
    """Call ``fn_name`` for ``dtype``; a nonzero status from C is an internal error (the checks missed it)."""
    suffix = "_f32" if dtype == torch.float32 else "_f64"
    status = getattr(_lib(), fn_name + suffix)(*args)
    if status != 0:
        raise RuntimeError(f"torchconic CPU kernel {fn_name}{suffix} refused its arguments (status {status})")


def _ptr(t: Optional[torch.Tensor]) -> Optional[int]:
    """A tensor's address for C, or None (NULL) for an output not wanted."""
    return None if t is None else t.data_ptr()


def _undecided(value: Optional[float]) -> float:
    """The moment kernels' undecided target value: ``value``, or NaN (equal to no pixel) for None."""
    return math.nan if value is None else float(value)


# ------------------------------------------------------------------------ checked boundary

class _Operands:
    """Checks the tensors of one call into C against one set of named dimensions.

    Every tensor must have its documented shape (names bound by an earlier tensor of the
    same call must agree), live on the CPU, and have its dtype: the call's real dtype
    (float32 or float64, taken from the first real tensor) unless one is given. The
    tensor handed on is detached and contiguous (a copy where it was not).
    """

    def __init__(self, **dims: int):
        self.dims: Dict[str, int] = dict(dims)
        self.real: Optional[torch.dtype] = None
        self.real_from = ""  # the argument the real dtype was taken from

    def take(self, t: torch.Tensor, shape: Sequence[str], name: str, dtype: Optional[torch.dtype] = None) \
            -> torch.Tensor:
        if not self._bind(t, shape):  # check_shape says why, in its words
            check_shape(t, [str(self.dims[d]) if d in self.dims else d for d in shape], name)
        if t.device.type != "cpu":
            raise TorchconicError(f"{name}: the torchconic CPU kernel takes CPU tensors, got one on {t.device}")
        if dtype is None:
            if self.real is None:
                if t.dtype not in (torch.float32, torch.float64):
                    raise TorchconicError(f"{name}: the torchconic CPU kernel takes float32 or float64, got {t.dtype}")
                self.real, self.real_from = t.dtype, name
            elif t.dtype != self.real:
                raise TorchconicError(f"{name}: expected dtype {self.real} (the dtype of {self.real_from}), "
                                      f"got {t.dtype}")
            dtype = self.real
        if t.dtype != dtype:
            raise TorchconicError(f"{name}: expected dtype {dtype}, got {t.dtype}")
        # The C reads the memory: a dense tensor is handed on as it is (these run every solver iteration).
        return t if not t.requires_grad and t.is_contiguous() else t.detach().contiguous()

    def _bind(self, t, shape: Sequence[str]) -> bool:
        """Whether ``t`` (a tensor) has ``shape`` (sizes as digits, or names bound here or by it), binding
        its new names: :func:`~torchconic.check.check_shape`'s rule without building its strings."""
        if not isinstance(t, torch.Tensor) or t.dim() != len(shape):
            return False
        new: Dict[str, int] = {}
        for want, got in zip(shape, t.shape):
            if want.isdigit():
                if int(want) != got:
                    return False
                continue
            have = self.dims.get(want, new.get(want))
            if have is None:
                new[want] = got
            elif have != got:
                return False
        self.dims.update(new)
        return True


def _image_size(image_size: Tuple[int, int]) -> Tuple[int, int]:
    try:
        H, W = (int(s) for s in image_size)
        ok = (H, W) == tuple(image_size) and H > 0 and W > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise TorchconicError(f"image_size: expected two positive integers (H, W), got {image_size!r}")
    return H, W


def _hard_settings(settings: "RenderSettings") -> "RenderSettings":
    from .raster import check_settings  # raster imports this module: no cycle at import time

    if not check_settings(settings).hard:
        raise TorchconicError(f"settings: the CPU kernel renders the hard min only (tau = 0), got tau = {settings.tau}")
    return settings


# ------------------------------------------------------------------------- moment layout

# pixel_features' psi = [du^2, 2 du dv, dv^2, du, dv] (torchconic.jacobian): per feature the
# powers of du and dv and the integer factor.
_FEATURE_TERMS = ((2, 0, 1), (1, 1, 2), (0, 2, 1), (1, 0, 1), (0, 1, 1))
_C2, _CR = 0, 1  # weights of a sum: c^2 (monomials of the moments M) or c r (the gradient g)


def sum_layout() -> torch.Tensor:
    """What each per-conic sum accumulates over a conic's winning pixels: (S, 4) int64 rows.

    Row ``k`` is ``[weight, a, b, factor]``: sum k is ``factor * sum w du^a dv^b`` with
    ``w = c^2`` (weight 0) or ``w = c r`` (weight 1), ``c`` the pixel's profile slope and
    ``r = target - image``. First the monomials, indexed as in
    :data:`torchconic.jacobian._MOMENT_TERMS` (the monomial of a feature pair is the product
    of the two features' monomials), then the 5 features of
    :func:`~torchconic.jacobian.pixel_features`: the layout
    :func:`~torchconic.jacobian.moments_from_sums` reads.
    """
    from .jacobian import _MOMENT_TERMS

    monomials: Dict[int, Tuple[int, int]] = {}
    for (i, j), (m, _) in _MOMENT_TERMS.items():
        (ai, bi, _), (aj, bj, _) = _FEATURE_TERMS[i], _FEATURE_TERMS[j]
        monomials[m] = (ai + aj, bi + bj)
    assert sorted(monomials) == list(range(len(monomials))), "monomial indices must be 0..n-1"
    rows: List[List[int]] = [[_C2, *monomials[m], 1] for m in range(len(monomials))]
    rows += [[_CR, a, b, f] for a, b, f in _FEATURE_TERMS]
    return torch.tensor(rows, dtype=torch.int64)


_LAYOUT: Optional[torch.Tensor] = None


def _layout() -> torch.Tensor:
    global _LAYOUT
    if _LAYOUT is None:
        layout = sum_layout()
        if int(layout[:, 1:3].max()) > _lib().sum_layout_max_power():
            raise RuntimeError("the moment layout needs higher powers than the C kernel accumulates")
        _LAYOUT = layout
    return _LAYOUT


# ------------------------------------------------------------------------------ rendering

def _check_conic_count(count: int, name: str) -> None:
    """The kernel indexes conics with int32 (each pixel's winner): a TorchconicError naming ``name``
    for 2**31 conics or more."""
    if count >= 2 ** 31:
        raise TorchconicError(f"{name}: too many conics for the CPU kernel ({count})")


def _moments(center, precision, valid, image_size, settings, target, threads,
             undecided: Optional[float] = None) -> Tuple[torch.Tensor, ...]:
    """The body of :func:`hard_moments`: image (B, C, H, W); winner (B * C * H * W) int32, the index of each
    pixel's winning conic in the flattened (B * C * E) conics, -1 where none covers it (the first to reach
    the max, as the torch path); sums (B * C * E, 17) and cost (B * C,) float64."""
    _lib()
    settings = _hard_settings(settings)
    H, W = _image_size(image_size)
    ops = _Operands(H=H, W=W)
    c = ops.take(center, ["B", "C", "E", "2"], "center")
    A = ops.take(precision, ["B", "C", "E", "2", "2"], "precision")
    ok = ops.take(valid, ["B", "C", "E"], "valid", torch.bool)
    t = ops.take(target, ["B", "C", "H", "W"], "target")
    B, C, E = (ops.dims[d] for d in "BCE")
    _check_conic_count(B * C * E, "center")
    image = torch.empty(B, C, H, W, dtype=c.dtype)
    winner = torch.empty(B * C * H * W, dtype=torch.int32)  # each pixel's winning conic: the kernel's work space
    layout = _layout()
    sums = torch.empty(B * C * E, layout.shape[0], dtype=torch.float64)
    cost = torch.empty(B * C, dtype=torch.float64)
    _call("hard_raster", c.dtype, B * C, E, H, W, c.data_ptr(), A.data_ptr(), ok.data_ptr(),
          1.0 + settings.edge_width, settings.edge_width, settings.saturation, _undecided(undecided), t.data_ptr(),
          image.data_ptr(), winner.data_ptr(), layout.shape[0], layout.data_ptr(), sums.data_ptr(), cost.data_ptr(),
          moment_threads(B * C) if threads is None else max(1, int(threads)))
    return image, winner, sums, cost


def hard_raster(center: torch.Tensor, precision: torch.Tensor, valid: torch.Tensor, image_size: Tuple[int, int],
                settings: "RenderSettings") -> torch.Tensor:
    """Hard-min render of normalised conics (the loop form of ``rasterize_culled`` with tau = 0).

    Args:
        center: (B, C, E, 2) float32 or float64; precision: (B, C, E, 2, 2), same dtype;
            valid: (B, C, E) bool.
        image_size: (H, W).
        settings: a hard :class:`~torchconic.raster.RenderSettings` (its ``edge_width`` and
            ``saturation``; ``tau`` must be 0).

    Returns:
        image (B, C, H, W) in the inputs' dtype.

    Raises:
        ShapeError: a tensor of the wrong shape (naming it). TorchconicError: a tensor not on
        the CPU or of another dtype, bad ``image_size`` or soft ``settings``.
    """
    return field_raster(center, precision, valid, image_size, _hard_settings(settings)).image


def hard_moments(center: torch.Tensor, precision: torch.Tensor, valid: torch.Tensor, image_size: Tuple[int, int],
                 settings: "RenderSettings", target: torch.Tensor, threads: Optional[int] = None,
                 undecided: Optional[float] = None) -> HardMoments:
    """Hard-min render, the winners' moment sums and the cost against ``target``.

    Args:
        center, precision, valid, image_size, settings: as :func:`hard_raster`.
        target: (B, C, H, W) in the inputs' dtype.
        threads: None: :func:`moment_threads`. The work is split by tiles of rows, and every sum
            is its tiles' sums added in a fixed order: the result does not depend on the count.
        undecided: pixels whose target equals it add nothing to the sums and the cost (as
            :func:`torchconic.jacobian.normal_equations`); None: every pixel counts.

    Returns:
        :class:`HardMoments` ``(image (B, C, H, W), sums (B * C * E, 17) float64, cost (B,) float64)``.

    Raises:
        as :func:`hard_raster`, for ``target`` too.
    """
    if target is None:
        raise TorchconicError("target: expected a tensor, got None (hard_raster renders without one)")
    image, _, sums, cost = _moments(center, precision, valid, image_size, settings, target, threads, undecided)
    return HardMoments(image, sums, cost.view(image.shape[0], -1).sum(1))


_MAP: Optional[torch.Tensor] = None


def _moment_map() -> torch.Tensor:
    """(12, 25) float64: the first 12 moment sums -> the flattened 5x5 moments (jacobian._MOMENT_MAP)."""
    global _MAP
    if _MAP is None:
        from .jacobian import _MOMENT_MAP  # jacobian imports this module: no cycle at import time

        if _layout().shape[0] != 17:
            raise RuntimeError("moment_equations: the moment layout is not the 12 + 5 sums moments_from_sums reads")
        _MAP = torch.tensor(_MOMENT_MAP, dtype=torch.float64)
    return _MAP


def moment_equations(sums: torch.Tensor, tangents: torch.Tensor, directions: torch.Tensor
                     ) -> Tuple[torch.Tensor, torch.Tensor]:
    """``J^T J`` and ``J^T r`` from :func:`hard_moments`' sums, as loops in double.

    The same values (to rounding; in double instead of the tangents' dtype) as
    :func:`~torchconic.jacobian.moments_from_sums` followed by
    :func:`~torchconic.jacobian.reduced_normal_equations`, for a tenth of the time at batch 1 (the
    torch ops' fixed cost: a 3-camera hand's 138 tiny matrix products per call). Only the
    directions' columns that are not all zero enter each ellipsoid's sum, and ``J^T J`` is
    exactly symmetric.

    Args:
        sums: (B * C * E, 17) float64 from :func:`hard_moments`.
        tangents: (B, C, E, T, 5) field tangents (:func:`project_twists`), float32 or float64.
        directions: (B, E, T, D) in the tangents' dtype: each parameter's derivative in the T
            directions (the hand's twists).

    Returns:
        JtJ (B, D, D) and Jtr (B, D), float64.
    """
    _lib()
    ops = _Operands()
    W = ops.take(tangents, ["B", "C", "E", "T", "5"], "tangents")
    V = ops.take(directions, ["B", "E", "T", "D"], "directions")
    B, C, E, T, D = (ops.dims[d] for d in "BCETD")
    S = ops.take(sums, [str(B * C * E), "17"], "sums", torch.float64)
    JtJ = torch.empty(B, D, D, dtype=torch.float64)
    Jtr = torch.empty(B, D, dtype=torch.float64)
    work = torch.empty(E * T * (T + 1) + T * D, dtype=torch.float64)
    columns = torch.empty(max(D, 1), dtype=torch.int64)
    _call("moment_equations", W.dtype, B, C, E, T, D, 17, S.data_ptr(), _moment_map().data_ptr(), W.data_ptr(),
          V.data_ptr(), JtJ.data_ptr(), Jtr.data_ptr(), work.data_ptr(), columns.data_ptr())
    return JtJ, Jtr


def lm_step(JtJ: torch.Tensor, Jtr: torch.Tensor, free: Optional[torch.Tensor], lam: torch.Tensor,
            diag_floor: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """The solver's Levenberg-Marquardt step (:mod:`torchconic.solvers`: ``_Method.step`` with its
    ``_lm_shift``) as loops, in double: the same step to the rounding of the inputs' dtype, for a
    tenth of the time at batch 1 (the torch version is some twenty small ops).

    Args:
        JtJ: (B, n, n) float32 or float64; Jtr: (B, n), lam: (B,), same dtype.
        free: (B, n) bool, the parameters that may move; None: all.
        diag_floor: the damping's floor relative to the largest diagonal entry.

    Returns:
        delta (B, n) in the inputs' dtype (0 outside ``free`` and where the factorisation failed)
        and ok (B,) bool (the factorisation succeeded and the step is finite).
    """
    _lib()
    ops = _Operands()
    A = ops.take(JtJ, ["B", "n", "n"], "JtJ")
    g = ops.take(Jtr, ["B", "n"], "Jtr")
    f = None if free is None else ops.take(free, ["B", "n"], "free", torch.bool)
    lam = ops.take(lam, ["B"], "lam")
    B, n = ops.dims["B"], ops.dims["n"]
    delta = torch.empty(B, n, dtype=A.dtype)
    ok = torch.empty(B, dtype=torch.bool)
    work = torch.empty(n * n + n, dtype=torch.float64)
    _call("lm_step", A.dtype, B, n, A.data_ptr(), g.data_ptr(), _ptr(f), lam.data_ptr(),
          float(diag_floor), delta.data_ptr(), ok.data_ptr(), work.data_ptr())
    return delta, ok


def lm_trial(JtJ: torch.Tensor, Jtr: torch.Tensor, x: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
             mask: Optional[torch.Tensor], running: torch.Tensor, lam: torch.Tensor, diag_floor: float,
             bounded: bool) -> Tuple[torch.Tensor, torch.Tensor]:
    """One trial state of the solver's LM loop (:func:`torchconic.solvers.fit`: its active set, its
    :func:`lm_step` and the projection into the bounds) as loops: the same values as the loop's torch
    ops around the same step (:func:`torchconic.solvers._trial`, tested), in one call.

    Args:
        JtJ: (B, n, n) float32 or float64; Jtr, x, lower, upper: (B, n), lam: (B,), same dtype.
        mask: (B, n) bool, the parameters that may move; None: all.
        running: (B,) bool, the problems still iterating (the others keep ``x``).
        diag_floor: as :func:`lm_step`.
        bounded: whether the fit has bounds (parameters on one are held where the step pushes out).

    Returns:
        x_trial (B, n) in the inputs' dtype and ok (B,) bool (a running problem's step succeeded).
    """
    _lib()
    ops = _Operands()
    A = ops.take(JtJ, ["B", "n", "n"], "JtJ")
    g, xc = ops.take(Jtr, ["B", "n"], "Jtr"), ops.take(x, ["B", "n"], "x")
    lo, hi = ops.take(lower, ["B", "n"], "lower"), ops.take(upper, ["B", "n"], "upper")
    m = None if mask is None else ops.take(mask, ["B", "n"], "mask", torch.bool)
    run, lam = ops.take(running, ["B"], "running", torch.bool), ops.take(lam, ["B"], "lam")
    B, n = ops.dims["B"], ops.dims["n"]
    x_trial = torch.empty(B, n, dtype=A.dtype)
    ok = torch.empty(B, dtype=torch.bool)
    work = torch.empty(n * n + 3 * n, dtype=torch.float64)  # lm_step's, then the step and the free set
    _call("lm_trial", A.dtype, B, n, A.data_ptr(), g.data_ptr(), xc.data_ptr(), lo.data_ptr(), hi.data_ptr(),
          _ptr(m), run.data_ptr(), lam.data_ptr(), float(diag_floor), int(bool(bounded)),
          x_trial.data_ptr(), ok.data_ptr(), work.data_ptr())
    return x_trial, ok


# ------------------------------------------------------------------- the learning path

class FieldRaster(NamedTuple):
    """:func:`field_raster`'s result: the image and what its VJP (:func:`field_vjp`) reads.

    Hard mode needs nothing but the image: the VJP finds each pixel's winner again (the first
    conic whose alpha, recomputed by the same operations, equals the pixel's max).

    Attributes:
        image: (B, C, H, W) alpha in the inputs' dtype.
        top: soft mode: (B, C, H, W) each pixel's largest alpha (the soft-min weights' shift); else None.
        den: soft mode: (B, C, H, W) the sum of the pixel's weights ``a^2 exp((a - top) / tau)``; else None.
    """

    image: torch.Tensor
    top: Optional[torch.Tensor]
    den: Optional[torch.Tensor]


_MIN_IMAGES_PER_THREAD = 2  # fewer images per thread: the thread start costs more than it saves


def render_threads(num_images: int) -> int:
    """Threads the field kernels use for ``num_images`` (= B * C) images.

    :func:`get_threads` (by default ``torch.get_num_threads()``, the process's CPU budget, as
    torch's own ops use it), at most one per ``_MIN_IMAGES_PER_THREAD`` images (a single small
    render stays on one thread: a thread start costs about what a quarter of a 320x240 camera
    image does), and 1 off the main thread (a caller that already splits a batch over threads,
    as ``tc.fit_multistart``'s workers, has spent the budget). Results do not depend on it
    (each image is one thread's).
    """
    if _budget_spent():
        return 1
    return max(1, min(get_threads(), num_images // _MIN_IMAGES_PER_THREAD, int(_lib().threads_supported())))


def moment_threads(num_images: int) -> int:
    """Threads :func:`hard_moments` uses for ``num_images`` (= B * C) images: :func:`get_threads`, and 1 off
    the main thread or within :func:`one_thread` (as :func:`render_threads`). Its work is split by
    tiles of rows, so even one 3-camera frame (the tracker's normal equations) shares out over two
    threads; results do not depend on the count."""
    if _budget_spent():
        return 1
    return max(1, min(get_threads(), int(_lib().threads_supported())))


_threads: Optional[int] = None  # set_threads(); None: torch.get_num_threads()
_local = threading.local()  # .single: this thread's share of a batch another thread also works on


def _budget_spent() -> bool:
    """Whether this thread's kernel calls stay on one thread: off the main thread, or within :func:`one_thread`."""
    return threading.current_thread() is not threading.main_thread() or getattr(_local, "single", False)


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Within it, this thread's kernel calls use one thread (as off the main thread): for a caller that
    works on one share of a batch itself while other threads work on the others."""
    saved = getattr(_local, "single", False)
    _local.single = True
    try:
        yield
    finally:
        _local.single = saved


def set_threads(count: Optional[int]) -> None:
    """The C kernels' thread budget for this process (:func:`render_threads`, :func:`moment_threads`):
    ``count`` >= 1 threads, or None to follow ``torch.get_num_threads()`` (the default).

    The kernels start their threads per call and join them before returning (none spin between
    calls), so unlike torch's own pool a budget of two costs nothing while the kernels are idle:
    ``torchconic fit`` runs torch's small tensor ops on one thread and gives the kernels the
    machine's idle cores (``--kernel-threads``).
    """
    global _threads
    if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
        raise TorchconicError(f"threads: expected a count >= 1 or None, got {count!r}")
    _threads = count


def threads_setting() -> Optional[int]:
    """:func:`set_threads`'s count as set (None: following ``torch.get_num_threads()``), to restore it later."""
    return _threads


def get_threads() -> int:
    """The C kernels' thread budget: :func:`set_threads`'s count, else ``torch.get_num_threads()``."""
    return torch.get_num_threads() if _threads is None else _threads


def soft_margin(tau: float, dtype: torch.dtype) -> float:
    """How far below a pixel's largest alpha a soft-min weight still counts: ``tau ln(1 / u)``.

    The weight ``a^2 exp((a - top) / tau)`` of a conic with ``a < top - margin`` is below ``u``
    (the dtype's unit roundoff, 2^-24 for float32, 2^-53 for float64) times the top conic's
    own ``top^2``, so leaving it out changes the pixel's alpha by less than ``u |a - alpha| <= u``
    per conic left out, and its derivative ``d alpha / d a`` by less than ``u (3 + 1 / tau)``: within
    the rounding of the blend. For ``tau <= 1 / ln(1 / u)`` (0.060 in float32, 0.027 in float64)
    the margin is below 1, so deeply covered pixels skip the exp of the conics underneath.
    """
    return tau * math.log(2.0 / torch.finfo(dtype).eps)


def _field_operands(center, precision, valid, image_size, settings):
    from .raster import check_settings  # raster imports this module: no cycle at import time

    _lib()
    check_settings(settings)
    H, W = _image_size(image_size)
    ops = _Operands(H=H, W=W)
    c = ops.take(center, ["B", "C", "E", "2"], "center")
    A = ops.take(precision, ["B", "C", "E", "2", "2"], "precision")
    ok = ops.take(valid, ["B", "C", "E"], "valid", torch.bool)
    B, C, E = (ops.dims[d] for d in "BCE")
    _check_conic_count(B * C * E, "center")
    scalars = (1.0 + settings.edge_width, settings.edge_width, settings.saturation, settings.tau,
               soft_margin(settings.tau, c.dtype))
    return ops, c, A, ok, (B, C, E, H, W), scalars


def field_raster(center: torch.Tensor, precision: torch.Tensor, valid: torch.Tensor, image_size: Tuple[int, int],
                 settings: "RenderSettings", threads: Optional[int] = None) -> FieldRaster:
    """Hard or soft render of normalised conics (the loop form of ``rasterize_culled``), threaded over images.

    Soft mode blends in one pass per pair and leaves out the weights below
    :func:`soft_margin` (within rounding of the torch path's blend).

    Args:
        center: (B, C, E, 2) float32 or float64; precision: (B, C, E, 2, 2), same dtype;
            valid: (B, C, E) bool.
        image_size: (H, W).
        settings: a :class:`~torchconic.raster.RenderSettings` (tau, edge_width, saturation).
        threads: None: :func:`render_threads`.

    Returns:
        :class:`FieldRaster`.

    Raises:
        ShapeError: a tensor of the wrong shape (naming it). TorchconicError: a tensor not on
        the CPU or of another dtype, bad ``image_size`` or ``settings``.
    """
    _, c, A, ok, (B, C, E, H, W), scalars = _field_operands(center, precision, valid, image_size, settings)
    image = torch.empty(B, C, H, W, dtype=c.dtype)
    top, den = (None, None) if settings.hard else (torch.empty_like(image), torch.empty_like(image))
    _call("field_raster", c.dtype, B * C, E, H, W, c.data_ptr(), A.data_ptr(), ok.data_ptr(), *scalars,
          render_threads(B * C) if threads is None else max(1, int(threads)), image.data_ptr(), _ptr(top), _ptr(den))
    return FieldRaster(image, top, den)


def field_vjp(center: torch.Tensor, precision: torch.Tensor, valid: torch.Tensor, image_size: Tuple[int, int],
              settings: "RenderSettings", raster: FieldRaster, grad_image: torch.Tensor,
              threads: Optional[int] = None) -> torch.Tensor:
    """The reverse-mode product of :func:`field_raster` as five sums per conic.

    ``out[k] = sum_p g_p coeff_p psi(d)`` over conic k's pairs, with ``g`` = ``grad_image``,
    ``coeff = d alpha / d s`` (eqs 22-23; hard: the winner's profile slope) and
    ``psi(d) = [du^2, 2 du dv, dv^2, du, dv]`` (docs/model.md section 6). Then
    ``d loss / d m0 = 2 A out[3:5]``, ``d loss / d A = -[[out0, out1 / 2], [out1 / 2, out2]]``, and any
    field tangents ``W`` (``ds/dx = psi . W[x]``) give ``d loss / dx = W out``. Summed in double.

    Args:
        center, precision, valid, image_size, settings: those of the forward.
        raster: the forward's :class:`FieldRaster`.
        grad_image: (B, C, H, W) in the inputs' dtype.
        threads: None: :func:`render_threads`.

    Returns:
        (B, C, E, 5) in the inputs' dtype.

    Raises:
        as :func:`field_raster`, for ``grad_image`` and ``raster`` too.
    """
    ops, c, A, ok, (B, C, E, H, W), scalars = _field_operands(center, precision, valid, image_size, settings)
    g = ops.take(grad_image, ["B", "C", "H", "W"], "grad_image")
    image = ops.take(raster.image, ["B", "C", "H", "W"], "raster.image")
    if settings.hard:
        if raster.top is not None or raster.den is not None:
            raise TorchconicError("raster: a soft render (with top and den) given to a hard render's VJP")
        extra = [None, None]
    else:
        if raster.top is None or raster.den is None:
            raise TorchconicError("raster.top: a soft render's VJP needs top and den (render with tau > 0)")
        extra = [ops.take(raster.top, ["B", "C", "H", "W"], "raster.top"),
                 ops.take(raster.den, ["B", "C", "H", "W"], "raster.den")]
    out = torch.empty(B, C, E, 5, dtype=c.dtype)
    fn = getattr(_lib(), "field_vjp" + ("_f32" if c.dtype == torch.float32 else "_f64"))
    status = fn(B * C, E, H, W, c.data_ptr(), A.data_ptr(), ok.data_ptr(), *scalars,
                render_threads(B * C) if threads is None else max(1, int(threads)), image.data_ptr(),
                *(_ptr(t) for t in extra), g.data_ptr(), out.data_ptr())
    _image_status("field_vjp", status, H, W)
    return out


def silhouette_overlap(center: torch.Tensor, precision: torch.Tensor, valid: torch.Tensor,
                       image_size: Tuple[int, int], settings: "RenderSettings", target: torch.Tensor,
                       above: float, band: Optional[float], threads: Optional[int] = None) -> torch.Tensor:
    """How the hard render's silhouette (alpha > 0) of normalised conics overlaps the data's, per image,
    without the image: the pixels :func:`field_raster` would make positive, found by its own operations
    (the same pixels to the bit), counted against ``target > above``.

    Args:
        center, precision, valid, image_size: as :func:`field_raster`; settings: hard (tau = 0).
        target: (B, C, H, W) in the conics' dtype.
        above: the data's silhouette is ``target > above``.
        band: pixels with ``|target - 1/2| <= band`` are undecided (counted in neither union);
            None: every pixel is decided.
        threads: None: :func:`render_threads`.

    Returns:
        (B, C, 2) int64: the pixels in both silhouettes, and the decided pixels in either.

    Raises:
        as :func:`field_raster`, for ``target`` too; TorchconicError for soft settings.
    """
    ops, c, A, ok, (B, C, E, H, W), scalars = _field_operands(center, precision, valid, image_size,
                                                              _hard_settings(settings))
    t = ops.take(target, ["B", "C", "H", "W"], "target")
    counts = torch.empty(B, C, 2, dtype=torch.int64)
    fn = getattr(_lib(), "silhouette_overlap" + ("_f32" if c.dtype == torch.float32 else "_f64"))
    status = fn(B * C, E, H, W, c.data_ptr(), A.data_ptr(), ok.data_ptr(), *scalars[:3], t.data_ptr(), float(above),
                -1.0 if band is None else float(band), render_threads(B * C) if threads is None else max(1, int(threads)),
                counts.data_ptr())
    _image_status("silhouette_overlap", status, H, W)
    return counts


def _image_status(fn_name: str, status: int, H: int, W: int) -> None:
    """A field kernel's status: 2, its H x W byte work buffer could not be allocated (MemoryError); any
    other nonzero status is an internal error (the checks missed it)."""
    if status == 2:
        raise MemoryError(f"torchconic CPU kernel {fn_name}: no memory for a {H}x{W} byte work buffer")
    if status != 0:
        raise RuntimeError(f"torchconic CPU kernel {fn_name} refused its arguments (status {status})")


def tangent_vjp(v: torch.Tensor, tangents: torch.Tensor, directions: Optional[torch.Tensor] = None) -> torch.Tensor:
    """:func:`field_vjp`'s sums through field tangents: the gradient of the tangents' parameters.

    Per conic ``W v`` (``W`` the tangents, ``ds/dt = psi . W[t]``), summed over the cameras, and
    with ``directions`` mapped to the batch item's shared parameters; as loops (these small
    products cost more as torch ops than the render's VJP itself). Summed in double.

    Args:
        v: (B, C, E, 5) from :func:`field_vjp`.
        tangents: (B, C, E, T, 5) in ``v``'s dtype.
        directions: optional (B, E, T, D): each parameter's derivative in the T directions
            (the hand's twists).

    Returns:
        (B, D) with ``directions``, else (B, E, T), in ``v``'s dtype.
    """
    _lib()
    ops = _Operands(F="5")
    v = ops.take(v, ["B", "C", "E", "5"], "v")
    W = ops.take(tangents, ["B", "C", "E", "T", "5"], "tangents")
    V = None if directions is None else ops.take(directions, ["B", "E", "T", "D"], "directions")
    B, C, E, T = (ops.dims[d] for d in "BCET")
    D = ops.dims.get("D", 0)
    out = torch.empty((B, D) if V is not None else (B, E, T), dtype=v.dtype)
    work = torch.empty(E * T + D, dtype=torch.float64)
    _call("tangent_vjp", v.dtype, B, C, E, T, D, v.data_ptr(), W.data_ptr(), _ptr(V),
          out.data_ptr(), work.data_ptr())
    return out


# ----------------------------------------------------------------------------- geometry

def project_twists(centers: torch.Tensor, shapes: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                   t: torch.Tensor) -> ProjectedTwists:
    """Conics and their field tangents under the 6 world twists, as loops.

    Equal (to rounding) to :func:`~torchconic.projection.project_ellipsoid_twists` followed by
    :func:`~torchconic.jacobian.field_tangents`.

    Args:
        centers: (B, E, 3) float32 or float64; shapes: (B, E, 3, 3); K, R: (C, 3, 3); t: (C, 3);
            all in one dtype.

    Returns:
        :class:`ProjectedTwists` ``(center (B, C, E, 2), precision (B, C, E, 2, 2), valid (B, C, E)
        bool, tangents (B, C, E, 6, 5))``.

    Raises:
        ShapeError, TorchconicError: as :func:`hard_raster`.
    """
    return ProjectedTwists(*_project(centers, shapes, K, R, t, tangents=True))


def project_conics(centers: torch.Tensor, shapes: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                   t: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`project_twists` without the tangents (for a render): the same conics to the bit, for a
    fifth of the work. Returns ``(center (B, C, E, 2), precision (B, C, E, 2, 2), valid (B, C, E) bool)``."""
    return _project(centers, shapes, K, R, t, tangents=False)


def _project(centers, shapes, K, R, t, tangents: bool) -> Tuple[torch.Tensor, ...]:
    _lib()
    ops = _Operands()
    inputs = [ops.take(centers, ["B", "E", "3"], "centers"), ops.take(shapes, ["B", "E", "3", "3"], "shapes"),
              ops.take(K, ["C", "3", "3"], "K"), ops.take(R, ["C", "3", "3"], "R"), ops.take(t, ["C", "3"], "t")]
    B, C, E = (ops.dims[d] for d in "BCE")
    dtype = ops.real
    out = (torch.empty(B, C, E, 2, dtype=dtype), torch.empty(B, C, E, 2, 2, dtype=dtype),
           torch.empty(B, C, E, dtype=torch.bool))
    W = torch.empty(B, C, E, 6, 5, dtype=dtype) if tangents else None
    _call("project_twists", dtype, B, C, E, *(v.data_ptr() for v in inputs), _MIN_KAPPA,
          *(v.data_ptr() for v in out), _ptr(W))
    return out if W is None else (*out, W)


def _index(t: torch.Tensor, name: str, low: int, high: int) -> None:
    """Integer buffer entries must lie in [low, high): C indexes memory with them."""
    if t.numel() and not (int(t.min()) >= low and int(t.max()) < high):
        raise TorchconicError(f"{name}: entries must lie in [{low}, {high}), got [{int(t.min())}, {int(t.max())}]")


# The hand buffers the kernel reads: (name, shape, dtype or None for the state's real dtype).
_HAND_BUFFERS = (
    ("rest_rotations", ["NB", "3"], None), ("lengths", ["NB"], None),
    ("ellipsoid_translation", ["E", "3"], None), ("ellipsoid_local_shape", ["E", "3", "3"], None),
    ("_mobile", ["Dr"], torch.int64), ("parents", ["NB"], torch.int64), ("ellipsoid_bone", ["E"], torch.int64),
    ("_ellipsoid_moves", ["E", "D"], torch.bool),
)
_checked_hands: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()  # hand -> (key, checked buffers)


def _hand_operands(hand: "HandModel", x: torch.Tensor) -> List[torch.Tensor]:
    """The hand's buffers in :data:`_HAND_BUFFERS` order, checked (shapes, dtypes, device, index ranges).

    The real ones are taken in ``x``'s dtype. The result is remembered per hand until a buffer is
    replaced or written in place (the key holds each buffer's storage and version) or the dtype
    changes: a solver calls this every iteration with the same hand.
    """
    buffers = hand._buffers  # the module's own dict: nn.Module.__getattr__ costs a microsecond a name
    raw = [buffers[name] if name in buffers else getattr(hand, name) for name, _, _ in _HAND_BUFFERS]
    key = (x.dtype, *((b.data_ptr(), b._version, b.shape, b.dtype, b.device) for b in raw))
    cached = _checked_hands.get(hand)
    if cached is not None and cached[0] == key:
        return cached[1]
    NB, E, D = hand.num_bones, hand.num_ellipsoids, hand.num_dof
    ops = _Operands(NB=NB, E=E, D=D, Dr=D - 3)
    ops.real, ops.real_from = x.dtype, "state"
    checked = [ops.take(hand._cast(name, x) if dtype is None else buf, shape, f"hand.{name}", dtype)
               for (name, shape, dtype), buf in zip(_HAND_BUFFERS, raw)]
    mobile, parents, ebone = checked[4:7]
    _index(mobile, "hand._mobile", 0, 3 * NB)
    _index(ebone, "hand.ellipsoid_bone", 0, NB)
    if NB and not bool(((parents < torch.arange(NB)) & (parents >= -1)).all()):
        raise TorchconicError("hand.parents: every bone's parent must be -1 or an earlier bone")
    _checked_hands[hand] = (key, checked)
    return checked


def hand_twists(hand: "HandModel", x: torch.Tensor) -> HandTwists:
    """The hand's ellipsoids and per-parameter twists, as loops.

    Equal (to rounding) to :meth:`~torchconic.hand.HandModel.ellipsoid_twists`.

    Args:
        hand: a :class:`~torchconic.hand.HandModel` (its buffers are checked like the state).
        x: (B, D) float32 or float64 states.

    Returns:
        :class:`HandTwists` ``(centers (B, E, 3), shapes (B, E, 3, 3), twists (B, E, 6, D))``.

    Raises:
        ShapeError, TorchconicError: as :func:`hard_raster`, for ``x`` and the hand's buffers.
    """
    return HandTwists(*_hand(hand, x, twists=True))


def hand_ellipsoids(hand: "HandModel", x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """:func:`hand_twists` without the twists (for a render): the same ellipsoids to the bit, without
    writing the (B, E, 6, D) twists. Returns ``(centers (B, E, 3), shapes (B, E, 3, 3))``."""
    return _hand(hand, x, twists=False)


def _hand(hand: "HandModel", x: torch.Tensor, twists: bool) -> Tuple[torch.Tensor, ...]:
    lib = _lib()
    NB, E, D = hand.num_bones, hand.num_ellipsoids, hand.num_dof
    xc = _Operands(D=D).take(x, ["B", "D"], "state")
    rest, lengths, etrans, eshape, mobile, parents, ebone, moves = _hand_operands(hand, xc)
    series = _series()
    B, dtype = xc.shape[0], xc.dtype
    out = (torch.empty(B, E, 3, dtype=dtype), torch.empty(B, E, 3, 3, dtype=dtype))
    directions = torch.empty(B, E, 6, D, dtype=dtype) if twists else None
    work = torch.empty(lib.hand_twists_work_size(NB, D), dtype=dtype)
    _call("hand_twists", dtype, B, NB, D, E, xc.data_ptr(), rest.data_ptr(), mobile.data_ptr(), parents.data_ptr(),
          lengths.data_ptr(), ebone.data_ptr(), etrans.data_ptr(), eshape.data_ptr(), moves.data_ptr(),
          _SERIES_BELOW, series.data_ptr(), series.shape[0], *(v.data_ptr() for v in out), _ptr(directions),
          work.data_ptr(), work.numel())
    return out if directions is None else (*out, directions)


_SERIES_TENSOR: Optional[torch.Tensor] = None


def _series() -> torch.Tensor:
    """:data:`torchconic.rotations._SERIES` as a (terms, 3) float64 tensor (made once)."""
    global _SERIES_TENSOR
    if _SERIES_TENSOR is None:
        _SERIES_TENSOR = torch.tensor(_SERIES, dtype=torch.float64)
    return _SERIES_TENSOR


# ------------------------------------------------------------------ the tracker's one call

def hand_equations(hand: "HandModel", x: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                   image_size: Tuple[int, int], settings: "RenderSettings", target: torch.Tensor,
                   threads: Optional[int] = None,
                   undecided: Optional[float] = None) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A hand's normal equations on hard-min silhouettes, as one call into C.

    :func:`hand_twists`, :func:`project_twists`, :func:`hard_moments` and :func:`moment_equations`
    in turn, inside the C (``hand_equations`` in ``csrc/hard_raster_impl.h``), with the
    intermediates in one work buffer: the same values to the bit as those four calls
    (``tests/test_cpu_kernel.py``), without their Python round trips (about a tenth of a solver
    iteration of a 3-camera 320x240 frame).

    Args:
        hand: a :class:`~torchconic.hand.HandModel` (its buffers are checked as :func:`hand_twists` does).
        x: (B, D) float32 or float64 states.
        K, R: (C, 3, 3); t: (C, 3) the cameras, in ``x``'s dtype.
        image_size, settings: as :func:`hard_raster` (hard settings only).
        target: (B, C, H, W) in ``x``'s dtype.
        threads, undecided: as :func:`hard_moments`.

    Returns:
        JtJ (B, D, D), Jtr (B, D) and cost (B,) ``sum (target - image)^2``, float64.

    Raises:
        ShapeError, TorchconicError: as :func:`hand_twists` and :func:`hard_moments`.
    """
    lib = _lib()
    settings = _hard_settings(settings)
    H, W = _image_size(image_size)
    NB, E, D = hand.num_bones, hand.num_ellipsoids, hand.num_dof
    ops = _Operands(D=D, H=H, W=W)
    xc = ops.take(x, ["B", "D"], "state")
    cams = [ops.take(K, ["C", "3", "3"], "K"), ops.take(R, ["C", "3", "3"], "R"), ops.take(t, ["C", "3"], "t")]
    tc = ops.take(target, ["B", "C", "H", "W"], "target")
    B, C = ops.dims["B"], ops.dims["C"]
    _check_conic_count(B * C * E, "state")
    rest, lengths, etrans, eshape, mobile, parents, ebone, moves = _hand_operands(hand, xc)
    series, layout, dtype = _series(), _layout(), xc.dtype
    suffix = "_f32" if dtype == torch.float32 else "_f64"
    size = getattr(lib, "hand_equations_work_size" + suffix)(B, C, E, NB, D, layout.shape[0])
    work = torch.empty(size, dtype=torch.uint8)  # torch aligns CPU storage to 64 bytes
    JtJ, Jtr = torch.empty(B, D, D, dtype=torch.float64), torch.empty(B, D, dtype=torch.float64)
    cost = torch.empty(B, C, dtype=torch.float64)  # per image
    _call("hand_equations", dtype, B, NB, D, E, xc.data_ptr(), rest.data_ptr(), mobile.data_ptr(),
          parents.data_ptr(), lengths.data_ptr(), ebone.data_ptr(), etrans.data_ptr(), eshape.data_ptr(),
          moves.data_ptr(), _SERIES_BELOW, series.data_ptr(), series.shape[0], C, *(v.data_ptr() for v in cams),
          _MIN_KAPPA, H, W, 1.0 + settings.edge_width, settings.edge_width, settings.saturation, _undecided(undecided),
          tc.data_ptr(), layout.shape[0], layout.data_ptr(), _moment_map().data_ptr(),
          moment_threads(B * C) if threads is None else max(1, int(threads)),
          JtJ.data_ptr(), Jtr.data_ptr(), cost.data_ptr(), work.data_ptr(), size)
    return JtJ, Jtr, cost.sum(1)


def hand_equations_in_parts(hand: "HandModel", x: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                            image_size: Tuple[int, int], settings: "RenderSettings", target: torch.Tensor,
                            threads: Optional[int] = None,
                            undecided: Optional[float] = None) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`hand_equations` as its four calls from Python (the same arguments, the same results to the
    bit): the reference it is tested against, and the benchmark's path before the one call."""
    centers, shapes, twists = hand_twists(hand, x)
    center, precision, valid, tangents = project_twists(centers, shapes, K, R, t)
    _, sums, cost = hard_moments(center, precision, valid, image_size, settings, target, threads, undecided)
    JtJ, Jtr = moment_equations(sums, tangents, twists)
    return JtJ, Jtr, cost
