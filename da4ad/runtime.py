"""Process-level settings for the CPU hot loops: glibc malloc keeps freed memory for reuse.

Each DA4AD frame allocates and frees tens of MB of tensor temporaries (the LFE's activations,
the (B, D, M, N) cost-volume samples). glibc serves blocks above its mmap threshold with fresh
mappings and returns freed memory at the heap top to the OS, so every frame touches new pages
again: about 7000-8500 minor page faults per one-camera frame on the 2-core machine, a quarter
of its CPU time (README, "The LFE in bfloat16, and the latency per frame"). Raising the two
thresholds keeps that memory in the process and the faults go to about 30 per frame.

The CLI calls :func:`retain_freed_memory` once at start. A host stack embedding the library
decides for its own process: call it, or set ``MALLOC_MMAP_THRESHOLD_`` and
``MALLOC_TRIM_THRESHOLD_`` in the environment (which this function then leaves alone).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

# mallopt parameter numbers of glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 64 << 20  # blocks up to this come from the heap (reused), not fresh mappings
TRIM_THRESHOLD_BYTES = 256 << 20  # free memory at the heap top kept up to this before returning it
_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def retain_freed_memory(mmap_threshold_bytes: int = MMAP_THRESHOLD_BYTES,
                        trim_threshold_bytes: int = TRIM_THRESHOLD_BYTES) -> bool:
    """Set glibc's mmap and trim thresholds for this process (see the module docstring).

    Returns True when set; False where the C library is not glibc, or where the environment
    already sets either threshold (the user's choice wins). The resident memory stays near the
    peak of one frame's temporaries instead of falling back between frames.
    """
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    if any(name in os.environ for name in _ENV):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold_bytes))) and \
        bool(libc.mallopt(_M_TRIM_THRESHOLD, int(trim_threshold_bytes)))
