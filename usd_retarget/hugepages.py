"""NumPy's transparent-huge-page hint, off while the tool works on big arrays.

On Linux, NumPy asks the kernel for transparent huge pages for every array of 4 MB or more
(madvise(MADV_HUGEPAGE)). With the kernel's common setting
/sys/kernel/mm/transparent_hugepage/defrag = madvise, the first touch of such an array may then
stall in direct memory compaction, and a run that allocates many large temporaries stalls again
and again. On the development machine that made the articulated solve's iterations grow faster
than its frames (480 frames: 45.6 s with the hint, 26.3 s without) and `run` at 34k × 480
frames took 100.7 s against 81.6 s (README, "Long and dense shots").

`no_hugepage_hint` turns the hint off for the duration of a call and restores it after, so a
script's own NumPy setting is unchanged. An explicit NUMPY_MADVISE_HUGEPAGE in the environment
(NumPy's documented switch, read at import) is the user's choice and is left alone. Elsewhere
(not Linux, or a NumPy without the switch) it does nothing.
"""

from __future__ import annotations

import contextlib
import functools
import os

__all__ = ["no_hugepage_hint", "without_hugepage_hint"]


def _setter():
    try:
        from numpy._core import multiarray
    except ImportError:                                   # NumPy < 2
        from numpy.core import multiarray
    return getattr(multiarray, "_set_madvise_hugepage", None)


@contextlib.contextmanager
def no_hugepage_hint():
    """Within the block, NumPy does not ask for transparent huge pages (module docstring)."""
    setter = None if "NUMPY_MADVISE_HUGEPAGE" in os.environ else _setter()
    if setter is None:
        yield
        return
    previous = setter(False)
    try:
        yield
    finally:
        setter(previous)


def without_hugepage_hint(func):
    """Decorator: func runs inside no_hugepage_hint."""
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with no_hugepage_hint():
            return func(*args, **kwargs)
    return wrapper
