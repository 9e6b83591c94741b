"""glibc malloc settings for the training process: keep freed memory for reuse instead of handing it back.

Each update allocates tens of MB of tensors (a batch's images in the compute dtype, activations, their
gradients) and frees them again. With glibc's defaults, blocks above its dynamic mmap threshold are mapped
fresh each time and the top of the heap is trimmed after a free, so the next update touches new pages: about
7 000 page faults (~30 MB of zeroed pages) per update. A fixed mmap threshold at glibc's maximum (32 MiB)
and no trimming let every update reuse the previous one's memory. It changes no result (numbers are
computed the same way), only how memory comes from the OS; the process keeps its peak heap. Measured in
``benchmarks/RESULTS.md``. Elsewhere than glibc (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024  # glibc's largest allowed value on 64-bit
TRIM_THRESHOLD_BYTES = 2**31 - 1  # the largest value mallopt takes (an int): in effect, never trim


def reuse_freed_memory() -> bool:
    """Apply the settings to this process's glibc malloc; True if it took them (False: not glibc)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    trimmed = mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    mapped = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
    return bool(trimmed and mapped)
