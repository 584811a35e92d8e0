"""glibc's heap kept by a process the tool owns while a command runs, and handed back at its end.

glibc's malloc serves every block of 128 KB or more (32 MB once its threshold has adapted) with
its own mmap and gives it back with munmap when freed. A command on a long, dense clip makes and
frees arrays of hundreds of megabytes many times (deformation, segmentation, mass), so each new
one is fresh pages again: a page fault and zeroing per 4 KB, and on a virtual machine whose
freed memory goes back to the host (virtio free page reporting), a fault on the host too
(docs/scale.md, "The heap kept while a command runs", has the measurements).

`retained_heap` serves large blocks from the heap instead (M_MMAP_MAX = 0) and stops glibc from
trimming it (M_TRIM_THRESHOLD = -1), so a freed array's pages are reused by the next. The peak
is the same or a little higher (fragmentation).

It changes the whole process's allocator, so only the entry points that own their process use
it (usd_retarget.cli.process: the CLI's main and a batch shot's process), never a library call.
What it puts back:

* glibc has no getter for mallopt's parameters, so what was in force before cannot be read. At
  the end of the outermost block it sets glibc's documented defaults again (M_MMAP_MAX 65536,
  M_TRIM_THRESHOLD 128 KiB), and malloc_trim(0) returns the free memory to the system. Those
  are what a process starts with; if something in it had called mallopt first, or glibc's
  dynamic rule had raised the trim threshold, they are not what it had.
* Per mallopt(3), setting any of these parameters turns glibc's dynamic mmap threshold off for
  the rest of the process: after the block the mmap threshold stays where it was and no longer
  adapts. In a command's own process, which ends with the command, that does not matter.
* Any MALLOC_*_ tunable or GLIBC_TUNABLES in the environment is the user's choice: then it sets
  nothing at all. Elsewhere (not glibc) it does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import os
import platform
import threading

__all__ = ["retained_heap", "active"]

# mallopt parameters (malloc.h) and glibc's defaults
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
DEFAULT_TRIM_THRESHOLD, DEFAULT_MMAP_MAX = 128 * 1024, 65536
TUNABLES = ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_",
            "GLIBC_TUNABLES")

_lock = threading.Lock()
_depth = 0


@functools.lru_cache(maxsize=1)
def _libc():
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    if not (hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim")):
        return None
    libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
    return libc


def active() -> bool:
    """Whether a retained_heap block is running (and does something here)."""
    return _depth > 0


@contextlib.contextmanager
def retained_heap():
    """Within the block, freed large arrays stay in the process for reuse (module docstring).
    Blocks nest: the outermost one sets the parameters and puts the defaults back."""
    global _depth
    libc = None if any(name in os.environ for name in TUNABLES) else _libc()
    if libc is None:
        yield
        return
    with _lock:
        if _depth == 0:
            libc.mallopt(M_MMAP_MAX, 0)
            libc.mallopt(M_TRIM_THRESHOLD, -1)
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                libc.mallopt(M_MMAP_MAX, DEFAULT_MMAP_MAX)
                libc.mallopt(M_TRIM_THRESHOLD, DEFAULT_TRIM_THRESHOLD)
                libc.malloc_trim(0)

