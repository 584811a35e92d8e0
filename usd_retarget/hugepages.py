"""NumPy's transparent-huge-page hint, off where it costs more than it gives.

On Linux, NumPy asks the kernel for transparent huge pages for every array of 4 MB or more
(madvise(MADV_HUGEPAGE)). With the kernel's common setting
/sys/kernel/mm/transparent_hugepage/defrag = madvise, the first touch of such an array may then
stall in direct memory compaction. Huge pages also save TLB misses on long passes over big
arrays, so the hint is turned off only where the stalls were measured to dominate (README,
"Long and dense shots"; one machine, alternating runs):

* reading (reading.read_animation): one clip-sized array, filled once. `run` at 134 782 × 480
  read in 1.1 s without the hint and 12.5 s with it (33 705 × 480: 0.3 s and 3.4 s).
* the articulated solve (articulated.solve): many large temporaries a Levenberg–Marquardt
  iteration. At 480 frames it took 26.3 s without the hint and 45.6 s with it, and its time per
  iteration grew faster than the frames with it.

The COM model's long passes (segmentation, mass, deformation) ran faster with the hint at
134 782 × 480 (258 s against 288 s for the whole run), so they keep NumPy's default.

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
