"""
Process-wide glibc ``malloc`` tuning for the world-model update (issue 15).

One update at the benchmark configuration allocates and frees dozens of full-size activation buffers (16 MB each at
64 px and batch 16 x 16). glibc serves allocations above its mmap threshold (dynamic, at most 32 MB) with fresh
``mmap`` pages, and returns the top of the heap to the kernel beyond its trim threshold, so every update faults the
same memory in again: about 20 000 minor page faults and 60 ms of system time per update on a 2-core machine
(``benchmarks/results/world_model_speed.md``). :func:`retain_freed_memory` raises both thresholds once per process
(``mallopt``), so the freed buffers are reused. It changes no computation (results are bit-identical) and, measured,
not the peak memory either; between updates the process keeps the memory of its peak instead of returning it.
"""

import ctypes
import ctypes.util
import os
import sys

__all__ = ["MALLOC_ENV_VARS", "retain_freed_memory"]

#: glibc's own settings: where the user set one of them, it is left alone
MALLOC_ENV_VARS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 1 << 28  # 256 MiB: larger blocks still come from mmap
TRIM_THRESHOLD = 1 << 30  # 1 GiB of free heap top is kept before it is returned to the kernel

_applied: bool | None = None


def retain_freed_memory() -> bool:
    """
    Raise glibc's mmap and trim thresholds for this process, once (later calls return the first answer).

    :return: whether the thresholds were set (``False`` off Linux/glibc, where ``mallopt`` fails, or where one of
        :data:`MALLOC_ENV_VARS` is set in the environment)
    """
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if not sys.platform.startswith("linux") or any(name in os.environ for name in MALLOC_ENV_VARS):
        return _applied
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return _applied
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    _applied = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _applied
