"""NumPy's huge-page hint is NumPy's: neither a library call nor an entry point changes it
(docs/scale.md, "The kernel's huge pages", says why), and NumPy's own NUMPY_MADVISE_HUGEPAGE reaches the command.
tests/test_process.py checks it inside a whole pipeline.retarget, the articulated solve included."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from conftest import SAMPLES

try:
    from numpy._core import multiarray
except ImportError:                                      # NumPy < 2
    from numpy.core import multiarray

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
getter = getattr(multiarray, "_get_madvise_hugepage", None)      # private: only tests read it
setter = getattr(multiarray, "_set_madvise_hugepage", None)
pytestmark = pytest.mark.skipif(getter is None or setter is None, reason="this NumPy does not say its huge-page setting")

PROBE = """
import json
import usd_retarget.cli as cli
from usd_retarget.cli import plugin_path

def hint():
    try:
        from numpy._core import multiarray
    except ImportError:
        from numpy.core import multiarray
    return bool(multiarray._get_madvise_hugepage())

seen = {}
plugin_path.run = lambda args: seen.update(inside=hint()) or 0
seen["rc"] = cli.main(["plugin-path"])
seen["after"] = hint()
print(json.dumps(seen))
"""


def _cli(**env) -> dict:
    """`usd-retarget plugin-path` in a fresh process, as the console script starts it: NumPy's
    hint inside the command and after main."""
    full = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    full.update(env, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=full, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _numpy_default() -> bool:
    """NumPy's own choice in a fresh process (on for Linux 4.6 and later)."""
    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    code = PROBE[:PROBE.index("seen = {}")] + "print(json.dumps(hint()))"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**env, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")})
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_the_cli_leaves_numpys_hint_as_numpy_sets_it():
    default = _numpy_default()
    assert _cli() == {"rc": 0, "inside": default, "after": default}


@pytest.mark.parametrize("value, hint", [("0", False), ("1", True)])
def test_numpys_own_switch_reaches_the_command(value, hint):
    assert _cli(NUMPY_MADVISE_HUGEPAGE=value) == {"rc": 0, "inside": hint, "after": hint}


@pytest.mark.parametrize("on", [True, False])
def test_reading_keeps_the_callers_hint(monkeypatch, on):
    """read_animation used to turn the hint off while it ran; now it is the caller's inside too."""
    from usd_retarget.usd import reading

    seen = []
    inner = reading.read_topology
    monkeypatch.setattr(reading, "read_topology", lambda *a, **k: seen.append(bool(getter())) or inner(*a, **k))
    previous = setter(on)
    try:
        reading.read_animation(SAMPLES / "quadruped_gallop.usdc")
        assert seen == [on] and bool(getter()) is on
    finally:
        setter(previous)
