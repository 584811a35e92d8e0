"""usd_retarget.heap: freed large arrays stay in the process inside a command, and go after.

Only the entry points use it (usd_retarget.cli.process; tests/test_process.py checks that the
library calls do not)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from usd_retarget import heap
from usd_retarget.heap import retained_heap

pytestmark = pytest.mark.skipif(heap._libc() is None or not os.path.exists("/proc/self/statm"),
                                reason="glibc's mallopt is not available here")

SIZE = 256 * 1024 * 1024            # bytes of the array made and freed


def _resident() -> int:
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _made_and_freed() -> int:
    """Resident bytes gained by making, touching and freeing one large array."""
    before = _resident()
    a = np.ones(SIZE // 8)
    del a
    return _resident() - before


@pytest.fixture(autouse=True)
def no_tunables(monkeypatch):
    for name in heap.TUNABLES:
        monkeypatch.delenv(name, raising=False)


def test_freed_arrays_stay_inside_and_go_after():
    assert _made_and_freed() < SIZE // 4                 # glibc's default: munmap on free
    with retained_heap():
        assert heap.active()
        kept = _made_and_freed()
        assert kept > SIZE * 3 // 4                      # the pages stay for the next array
        before = _resident()
        again = np.ones(SIZE // 8)                       # reuses them: no new resident memory
        assert _resident() - before < SIZE // 4
        del again
    assert not heap.active()
    assert _resident() < before - SIZE // 2              # malloc_trim gave them back
    assert _made_and_freed() < SIZE // 4                 # and the defaults are back


def test_nested_blocks_restore_once_at_the_outermost():
    with retained_heap():
        with retained_heap():                           # e.g. the CLI's main called inside a command
            pass
        assert heap.active()
        assert _made_and_freed() > SIZE * 3 // 4         # still retained after the inner block
    assert not heap.active()


def test_an_explicit_malloc_tunable_is_left_alone(monkeypatch):
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    with retained_heap():
        assert not heap.active()
        assert _made_and_freed() < SIZE // 4
