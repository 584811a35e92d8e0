"""Process-wide switches, applied only at the entry points that own their process.

A switch that changes the whole process rather than a call is never made by the library: a host
application calling the API (usdview, a DCC, a farm worker) keeps its allocator as it is.
`tuned_process` makes it, and only two places call it: the CLI's `main` (usd_retarget.cli) and a
batch shot's own process (usd_retarget.batch._main).

The one switch is glibc's heap, kept while the command runs (usd_retarget.heap.retained_heap):
freed large arrays are reused instead of going back to the system and coming back as fresh
pages. At the end glibc's documented defaults are set again and the free memory is trimmed.
What was in force before cannot be read (glibc has no getter for mallopt's parameters), and any
mallopt call ends glibc's dynamic mmap threshold for the rest of the process, so in a process
that goes on after the command the thresholds stay fixed. Any MALLOC_*_ tunable or
GLIBC_TUNABLES in the environment is the user's choice: then nothing is set at all.

USD_RETARGET_TUNE_PROCESS=0 (or "false", "no", "off") turns it off: the command then runs with
the process as it found it. Child processes inherit the variable, so a batch's shots follow it.

NumPy's huge-page hint is not switched (docs/scale.md, "The kernel's huge pages", says why); NumPy's own
NUMPY_MADVISE_HUGEPAGE=0 turns it off for a whole process.
"""

from __future__ import annotations

import contextlib
import os

__all__ = ["ENV", "enabled", "tuned_process"]

ENV = "USD_RETARGET_TUNE_PROCESS"
OFF = ("0", "false", "no", "off")


def enabled() -> bool:
    """Whether the entry points tune their process (USD_RETARGET_TUNE_PROCESS is not 0)."""
    return os.environ.get(ENV, "1").strip().lower() not in OFF


@contextlib.contextmanager
def tuned_process():
    """Within the block, the process keeps its heap (module docstring), unless turned off."""
    if not enabled():
        yield
        return
    from ..heap import retained_heap

    with retained_heap():
        yield
