"""Process-wide switches only at the entry points (usd_retarget.cli.process).

A library call (pipeline.retarget and what it calls) leaves glibc's heap and NumPy's huge-page
hint as it found them, during the call and after; the CLI's main and a batch shot's process
keep the heap while they run; USD_RETARGET_TUNE_PROCESS=0 turns that off.
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import SAMPLES
from usd_retarget import batch, heap, pipeline
from usd_retarget.cli import main, process

try:
    from numpy._core import multiarray
except ImportError:                                      # NumPy < 2
    from numpy.core import multiarray

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIG = 256 * 1024 * 1024          # above any mmap threshold glibc's dynamic rule reaches (32 MB)


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
                 "fordblks", "keepcost")]


def _mallinfo2():
    libc = heap._libc()
    if libc is None or not hasattr(libc, "mallinfo2"):
        return None
    libc.mallinfo2.restype = _MallInfo2
    return libc.mallinfo2


def big_block_is_mmapped() -> bool | None:
    """Whether glibc serves a large block with its own mmap, as it does by default (the retained
    heap serves it from the heap); None where mallinfo2 is missing. The block is not touched."""
    info = _mallinfo2()
    if info is None:
        return None
    before = info().hblkhd
    a = np.empty(BIG // 8)
    during = info().hblkhd
    del a
    return during - before >= BIG


def hint() -> bool | None:
    """NumPy's current huge-page hint (its private getter; only tests read it)."""
    getter = getattr(multiarray, "_get_madvise_hugepage", None)
    return None if getter is None else bool(getter())


needs_mallinfo = pytest.mark.skipif(_mallinfo2() is None, reason="glibc's mallinfo2 is not available here")


@pytest.fixture
def no_tunables(monkeypatch):
    for name in heap.TUNABLES + (process.ENV, "NUMPY_MADVISE_HUGEPAGE"):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def hint_on():
    """NumPy's hint on for the test (so that a call turning it off would show), restored after."""
    setter = getattr(multiarray, "_set_madvise_hugepage", None)
    if setter is None:
        yield
        return
    previous = setter(True)
    try:
        yield
    finally:
        setter(previous)


@needs_mallinfo
def test_the_probe_sees_the_retained_heap(no_tunables):
    assert big_block_is_mmapped() is True
    with heap.retained_heap():
        assert big_block_is_mmapped() is False
    assert big_block_is_mmapped() is True


@needs_mallinfo
def test_retarget_changes_nothing_process_wide(tmp_path, monkeypatch, no_tunables, hint_on):
    """pipeline.retarget with the transfer and the articulated model (the calls that used to
    switch): at every stage's end, inside the reader and inside the articulated solve, large
    blocks are mmapped as glibc does by default and NumPy's hint is what the caller had; after
    the call too."""
    from usd_retarget.solvers import nonlinear
    from usd_retarget.pipeline.stages import Timer
    from usd_retarget.usd import reading

    expected_hint = hint()
    seen = []

    def probe(where):
        seen.append((where, big_block_is_mmapped(), hint()))

    monkeypatch.setattr(Timer, "observer", lambda name, t0, t1: probe(f"stage {name}"))
    for module, name in ((reading, "read_topology"), (nonlinear, "levenberg_marquardt")):
        inner = getattr(module, name)

        def wrapped(*args, _inner=inner, _name=name, **kwargs):
            probe(_name)
            return _inner(*args, **kwargs)
        monkeypatch.setattr(module, name, wrapped)

    result = pipeline.retarget(str(SAMPLES / "quadruped_gallop.usdc"), None, str(tmp_path / "camel.usda"),
                               pipeline.RetargetOptions(model="articulated"),
                               target_rest=str(SAMPLES / "camel_rest.usdc"),
                               source_rest=str(SAMPLES / "quadruped_rest.usdc"),
                               markers=str(SAMPLES / "quadruped_camel_markers.json"), progress=False)
    assert result.output
    places = {where for where, _, _ in seen}
    assert {"read_topology", "levenberg_marquardt", "stage transfer", "stage read"} <= places
    assert [where for where, mmapped, _ in seen if not mmapped] == []
    assert [where for where, _, h in seen if h != expected_hint] == []
    assert big_block_is_mmapped() is True and hint() == expected_hint
    assert not heap.active()


def _run_probe(env: dict, argv=("plugin-path",)) -> dict:
    """`usd-retarget plugin-path` in a fresh process, started as the console script starts it,
    with a probe inside the command and another after main; returns what they saw."""
    script = f"""
import json, sys
sys.path.insert(0, {os.path.join(ROOT, "tests")!r})
import usd_retarget.cli as cli
from usd_retarget.cli import plugin_path
seen = {{}}
def probe():
    import test_process as t
    return {{"mmapped": t.big_block_is_mmapped(), "hint": t.hint()}}
plugin_path.run = lambda args: seen.update(inside=probe()) or 0
seen["rc"] = cli.main({list(argv)!r})
seen["after"] = probe()
print(json.dumps(seen))
"""
    full = {k: v for k, v in os.environ.items() if k not in heap.TUNABLES + (process.ENV, "NUMPY_MADVISE_HUGEPAGE")}
    full.update(env, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=full, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def numpy_default_hint() -> bool | None:
    """NumPy's own choice in a fresh process without NUMPY_MADVISE_HUGEPAGE (on by default on
    Linux 4.6 and later); None where this NumPy does not say."""
    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    code = ("import numpy\ntry:\n    from numpy._core import multiarray as m\nexcept ImportError:\n"
            "    from numpy.core import multiarray as m\n"
            "g = getattr(m, '_get_madvise_hugepage', None)\nprint('?' if g is None else int(g()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True).stdout.strip()
    return None if out == "?" else out == "1"


@needs_mallinfo
def test_the_cli_entry_point_keeps_the_heap_while_it_runs():
    seen = _run_probe({})
    assert seen["rc"] == 0
    assert seen["inside"] == {"mmapped": False, "hint": numpy_default_hint()}
    assert seen["after"] == {"mmapped": True, "hint": numpy_default_hint()}     # glibc's defaults again


@needs_mallinfo
@pytest.mark.parametrize("value", ["0", "off"])
def test_the_environment_variable_turns_the_switch_off(value):
    seen = _run_probe({process.ENV: value})
    assert seen["inside"]["mmapped"] is True and seen["after"]["mmapped"] is True


@needs_mallinfo
def test_an_explicit_malloc_tunable_is_left_alone():
    seen = _run_probe({"MALLOC_TRIM_THRESHOLD_": "131072"})
    assert seen["inside"]["mmapped"] is True


@needs_mallinfo
def test_main_in_a_process_that_has_numpy_keeps_its_hint(no_tunables, hint_on, monkeypatch):
    """main() called in-process (NumPy already imported): the heap is kept inside and given back
    after, NumPy's hint is not touched."""
    from usd_retarget.cli import plugin_path

    seen = []
    monkeypatch.setattr(plugin_path, "run", lambda args: seen.append((big_block_is_mmapped(), hint())) or 0)
    expected = hint()
    assert main(["plugin-path"]) == 0
    assert seen == [(False, expected)]
    assert big_block_is_mmapped() is True and hint() == expected and not heap.active()


@needs_mallinfo
def test_a_batch_shot_process_is_tuned(no_tunables, monkeypatch):
    """The shot's own process (batch._main, `python -m usd_retarget.batch`) is an entry point."""
    seen = []
    monkeypatch.setattr(batch, "_run_job", lambda argv: seen.append(big_block_is_mmapped()) or 0)
    assert batch._main(["job.json", "row.json"]) == 0
    monkeypatch.setenv(process.ENV, "0")
    assert batch._main(["job.json", "row.json"]) == 0
    assert seen == [False, True]
    assert big_block_is_mmapped() is True
