"""Keep freed heap memory in the process (glibc): a setting for applications, not the library.

A solver iteration allocates and frees a few MB of temporaries (full-image buffers of
B * C * H * W pixels). With glibc's default, dynamically adjusted thresholds, that memory
is handed back to the OS at every free and page-faulted in again at the next allocation;
measured on the 2-core benchmark machine, a 3-camera 320x240 iteration of the torch path
took 12.3 ms instead of 10.0 ms for it (the CPU kernel's 1.7 ms was unaffected). :func:`keep_freed_memory` fixes the
thresholds (``mallopt``) so that the memory stays in the process. The ``torchconic``
command and the benchmark call it; importing the package never does (it changes the
whole process).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def keep_freed_memory(trim_threshold: int = 256 << 20, mmap_threshold: int = 32 << 20) -> bool:
    """Keep up to ``trim_threshold`` bytes of freed heap, and serve blocks below ``mmap_threshold`` from it.

    Returns:
        True if glibc took the settings; False where there is no glibc (macOS, Windows, musl).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_TRIM_THRESHOLD, trim_threshold)) and bool(mallopt(_M_MMAP_THRESHOLD, mmap_threshold))
