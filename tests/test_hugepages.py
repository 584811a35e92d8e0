"""usd_retarget.hugepages: NumPy's huge-page hint is off inside the tool's calls and restored after."""

from __future__ import annotations

import pytest

from usd_retarget import hugepages
from usd_retarget.hugepages import no_hugepage_hint, without_hugepage_hint

setter = hugepages._setter()
pytestmark = pytest.mark.skipif(setter is None, reason="this NumPy has no huge-page switch")


def test_off_inside_restored_after(monkeypatch):
    monkeypatch.delenv("NUMPY_MADVISE_HUGEPAGE", raising=False)
    original = setter(True)
    try:
        with no_hugepage_hint():
            inside = setter(False)                     # returns the state it replaces
        assert inside is False or inside == 0
        assert setter(True) in (True, 1)               # restored
        seen = []
        without_hugepage_hint(lambda: seen.append(setter(False)))()
        assert seen[0] in (False, 0) and setter(True) in (True, 1)
    finally:
        setter(original)


def test_an_explicit_environment_choice_is_left_alone(monkeypatch):
    monkeypatch.setenv("NUMPY_MADVISE_HUGEPAGE", "1")
    original = setter(True)
    try:
        with no_hugepage_hint():
            assert setter(True) in (True, 1)
    finally:
        setter(original)
