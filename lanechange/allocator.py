"""The C allocator told to keep the memory a process frees (glibc).

:func:`keep_freed_memory` raises glibc's ``mmap`` threshold to ``MMAP_THRESHOLD`` (blocks below it
come from the heap) and its trim threshold to ``TRIM_THRESHOLD`` (the heap keeps up to that much
free memory instead of returning it to the system), so that blocks freed and allocated again, as a
batched solve's megabyte temporaries are at every iteration, are not faulted in page by page each
time. The values computed are unchanged; a process may keep up to ``TRIM_THRESHOLD`` of memory it
has freed. Elsewhere than on glibc (macOS, musl), and with the environment variable
``LANECHANGE_KEEP_FREED_MEMORY=0``, it does nothing. Measurements: docs/performance.md.
"""

from __future__ import annotations

import ctypes
import functools
import os
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's largest allowed value on 64-bit systems
TRIM_THRESHOLD = 256 * 1024 * 1024
ENV = "LANECHANGE_KEEP_FREED_MEMORY"


@functools.cache
def keep_freed_memory() -> bool:
    """Set this process's glibc ``mmap`` and trim thresholds (see the module), once per process; True
    where they were set."""
    if os.environ.get(ENV, "") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library the interpreter runs on
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
