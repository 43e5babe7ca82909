"""Process-level settings for the CPU hot loops, applied only where the CLI or a host asks:
:func:`configure_process` (OpenMP's wait policy, glibc malloc keeping freed memory for reuse,
torch's CPU thread count). Importing the library changes none of them.

OpenMP wait policy: PASSIVE (unless the environment says otherwise) lets torch's worker threads
sleep at barriers instead of spinning; on a shared machine, with another process holding a core,
spinning threads fight over it. OpenMP reads it when torch loads, so it is set before torch is
imported (the CLI imports torch lazily, after :func:`configure_process`).

Malloc: each DA4AD frame allocates and frees tens of MB of tensor temporaries (the LFE's
activations, the (B, D, M, N) cost-volume samples). With its default, self-adjusting thresholds
glibc returns the freed memory at the heap top to the OS between frames, so every frame faults
its pages in again, a large share of a frame's CPU time (docs/latency.md). Fixing the two
thresholds keeps that memory in the process, and the page faults go away.

The CLI calls :func:`configure_process` once at start, before torch starts its threads
(mallopt is not thread-safe), and again with a stage's configured ``num_threads``. A host
stack embedding the library decides for its own process: call it early, or set the thresholds
itself (``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` or ``GLIBC_TUNABLES=glibc.malloc.*``),
which this function then leaves alone, as it leaves a preloaded jemalloc or tcmalloc alone.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys

# mallopt parameter numbers of glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks up to this come from the heap (and are reused) instead of fresh mappings; 32 MiB is the
# largest value every glibc accepts on 64-bit (older ones refuse more).
MMAP_THRESHOLD_BYTES = 32 << 20
TRIM_THRESHOLD_BYTES = 256 << 20  # free memory at the heap top kept up to this before returning it
_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
_TUNABLES = ("glibc.malloc.mmap_threshold", "glibc.malloc.trim_threshold")
_OTHER_ALLOCATORS = ("jemalloc", "tcmalloc", "mimalloc")


def retain_freed_memory(mmap_threshold_bytes: int = MMAP_THRESHOLD_BYTES,
                        trim_threshold_bytes: int = TRIM_THRESHOLD_BYTES) -> bool:
    """Set glibc's mmap and trim thresholds for this process (see the module docstring).

    Returns True when both are set. False, changing nothing: not Linux with glibc; the user set
    either threshold (environment or GLIBC_TUNABLES) or preloaded another allocator; glibc
    refused the mmap threshold. The resident memory then stays near the peak of one frame's
    temporaries instead of falling back between frames.
    """
    for value in (mmap_threshold_bytes, trim_threshold_bytes):
        if not 0 < int(value) < 2 ** 31:
            raise ValueError(f"retain_freed_memory: thresholds must be in (0, 2^31) bytes, got {value}")
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    preload = os.environ.get("LD_PRELOAD", "")
    if any(n in os.environ for n in _ENV) or any(t in tunables for t in _TUNABLES) \
            or any(a in preload for a in _OTHER_ALLOCATORS):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library already loaded into this process
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # the trim threshold only after the mmap threshold took: a trim threshold alone would also
    # freeze glibc's self-adjusting mmap threshold at its 128 KiB start
    if not mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold_bytes)):
        return False
    return bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold_bytes)))


_malloc_configured = False


def configure_process(num_threads: int | None = None, malloc: bool = True) -> None:
    """The process-wide settings the CLI (or a host that wants them) asks for: OpenMP's wait
    policy PASSIVE unless ``OMP_WAIT_POLICY`` is set (effective when torch is not imported yet),
    glibc's malloc thresholds once per process (:func:`retain_freed_memory`; ``malloc`` False
    leaves them alone), and, when ``num_threads`` is given, torch's CPU thread count (a stage
    config's ``num_threads``)."""
    global _malloc_configured
    if num_threads is not None and int(num_threads) < 1:
        raise ValueError(f"configure_process: num_threads must be >= 1, got {num_threads}")
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if malloc and not _malloc_configured:
        retain_freed_memory()
        _malloc_configured = True
    if num_threads is not None:
        import torch

        torch.set_num_threads(int(num_threads))
