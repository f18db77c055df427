"""`retain_heap(mib)`: keep freed frame-sized buffers in the process heap (glibc) instead of
returning them to the kernel after every request.

Each frame request allocates and frees buffers of a frame's size (the body, its chunks joined, the
decoded planes, the answer). glibc serves a block over its mmap threshold (128 KiB, raised on the
fly only up to the largest block freed) with a fresh ``mmap`` and gives it back with ``munmap``,
and it trims the top of the heap once more than twice that threshold is free: so each request of
a 640x360 float frame (11 MiB) faulted its pages in again, one by one: ~5800 page faults (23 MiB)
per request in the front end, measured on this project's 2-core test machine, where that was about
half of a raw request's HTTP time (``benchmarks/server_load.py``: ``http x1 raw`` 30-39 ms of HTTP
per frame without it, 15-21 ms with it, in three interleaved pairs of runs).

`retain_heap` sets a fixed mmap threshold (blocks up to 32 MiB, glibc's largest, come from the
heap) and a trim threshold of `mib` MiB (up to that much freed memory stays mapped for the next
request). 0 leaves glibc's defaults. It is a no-op, returning False, where the C library is not
glibc (musl, macOS, Windows).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import platform

log = logging.getLogger("svgf.server")

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's largest mmap threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX)


def retain_heap(mib: int) -> bool:
    """Tune this process's glibc malloc to keep up to `mib` MiB of freed memory (see the module);
    True when applied."""
    if mib <= 0 or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    limit = min(int(mib), 2**31 - 1 >> 20) << 20
    ok = mallopt(M_MMAP_THRESHOLD, min(MMAP_THRESHOLD_BYTES, limit)) == 1
    ok = mallopt(M_TRIM_THRESHOLD, limit) == 1 and ok
    if not ok:
        log.warning("heap_retain_mib=%d: glibc's mallopt refused it; its defaults stay", mib)
    return ok
