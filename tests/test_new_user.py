"""What a new user hits first: every failure one line in our words, no traceback, commands that
run on their own output (issue 28)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import SAMPLES
from usd_retarget.cli import main

GALLOP = SAMPLES / "quadruped_gallop.usdc"


def _one_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_a_reader_that_stops_early_ends_the_command_quietly():
    for extra in ([], ["--json"]):
        res = subprocess.run(f"{sys.executable} -m usd_retarget.cli inspect {GALLOP} {' '.join(extra)} | head -1",
                             shell=True, capture_output=True, text=True)
        assert res.returncode == 0 and res.stdout.strip() and "Error" not in res.stderr, res.stderr


@pytest.mark.parametrize("name", ["out.txt", "out", "out.usdz"])
def test_an_output_usd_cannot_write_is_refused_before_any_work(tmp_path, capsys, name):
    out = tmp_path / name
    assert main(["segment", str(GALLOP), "-o", str(out), "--quiet"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(out) in line and (".usdc" in line)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("text", ["hello world\n", '#usda 1.0\ndef Foo "x" (\n'])
def test_a_file_that_is_not_usd_is_said_so_in_our_words(tmp_path, capsys, text):
    fake = tmp_path / "fake.usda"
    fake.write_text(text)
    assert main(["inspect", str(fake)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"usd-retarget: error: {fake}: cannot be read as USD: ")
    assert "pxrInternal" not in line and ".cpp" not in line and line.count("'") % 2 == 0


def test_a_bad_option_value_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["run", str(GALLOP), str(SAMPLES / "camel_gallop.usdc"), "-o", str(tmp_path / "o.usdc"),
              "--epsilon", "-1"])
    assert stop.value.code == 2
    line = _one_line(capsys.readouterr().err)
    assert "--epsilon" in line and "o.usdc" not in line and "usage" not in line


def test_the_same_stage_as_source_and_target_is_nothing_to_retarget(tmp_path, capsys):
    out = tmp_path / "same.usdc"
    assert main(["run", str(GALLOP), str(GALLOP), "-o", str(out), "--quiet"]) == 2
    assert "nothing to retarget" in _one_line(capsys.readouterr().err) and not out.exists()


@pytest.mark.parametrize("command", ["ground", "analyze"])
def test_a_command_runs_on_its_own_output(tmp_path, command):
    first, second = tmp_path / "first.usda", tmp_path / "second.usda"
    assert main([command, str(GALLOP), "-o", str(first), "--quiet"]) == 0
    assert main([command, str(first), "-o", str(second), "--quiet"]) == 0
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(second))
    guides = [p for p in stage.Traverse() if p.GetName() in ("groundPlane", "bodyCom")]
    assert guides
    for prim in guides:                                   # one transform each, replaced not added to
        assert list(UsdGeom.Xformable(prim).GetXformOpOrderAttr().Get()) == ["!resetXformStack!", "xformOp:translate"]


def test_progress_is_the_clis_and_log_lines_are_plain(tmp_path, capfd):
    """The Python API is silent by default; the CLI's log lines carry no escape codes when stderr
    is not a terminal."""
    import inspect

    from usd_retarget import pipeline

    for fn in (pipeline.retarget, pipeline.transfer_stage, pipeline.segment_stage, pipeline.analyze_stage,
               pipeline.ground_stage):
        assert inspect.signature(fn).parameters["progress"].default is False, fn.__name__
    out = tmp_path / "seg.usda"
    assert main(["segment", str(GALLOP), "-o", str(out)]) == 0
    err = capfd.readouterr().err
    assert err.strip() and "\x1b" not in err and "\r" not in err


def test_every_option_has_help_that_shows_its_default():
    import argparse

    from usd_retarget.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    missing, no_default = [], []
    for command, parser in sub.choices.items():
        for action in parser._actions:
            if not action.option_strings or isinstance(action, argparse._HelpAction):
                continue
            flag = f"{command} {action.option_strings[-1]}"
            if not action.help:
                missing.append(flag)
            elif action.default not in (None, False, True, argparse.SUPPRESS) and "default" not in action.help:
                no_default.append(flag)
    assert missing == [] and no_default == []


def test_the_readme_python_example_runs_as_written(tmp_path, monkeypatch):
    """The README's Python block, run as written from a folder laid out as the repository is after
    the quick start (sample_stages/ and the demo's demo_output/)."""
    import pathlib
    import re
    import shutil

    readme = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", readme, re.S).group(1)
    shutil.copytree(SAMPLES, tmp_path / "sample_stages")
    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--no-plots", "--quiet"]) == 0
    exec(compile(code, "README.md", "exec"), {})
    assert (tmp_path / "camel_in_place.usdc").exists()


def test_swapped_source_and_target_get_a_warning(tmp_path, capsys):
    camel = tmp_path / "camel.usdc"
    assert main(["transfer", str(GALLOP), "--source-rest", str(SAMPLES / "quadruped_rest.usdc"), "--target-rest",
                 str(SAMPLES / "camel_rest.usdc"), "--markers", str(SAMPLES / "quadruped_camel_markers.json"),
                 "-o", str(camel), "--quiet"]) == 0
    import warnings

    with pytest.warns(UserWarning, match="source and target look swapped"):
        main(["run", str(camel), str(GALLOP), "-o", str(tmp_path / "swapped.usdc"), "--quiet"])
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        main(["run", str(GALLOP), str(camel), "-o", str(tmp_path / "right.usdc"), "--quiet"])
    assert not [w for w in seen if "swapped" in str(w.message)]


def test_ctrl_c_exits_130_with_one_line_and_leaves_nothing(tmp_path, capsys, monkeypatch):
    from usd_retarget.pipeline import stages

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(stages, "write_segmentation", interrupted)      # inside the layer's write
    out = tmp_path / "seg.usdc"
    assert main(["segment", str(GALLOP), "-o", str(out), "--quiet"]) == 130
    assert _one_line(capsys.readouterr().err) == "usd-retarget: interrupted"
    assert list(tmp_path.iterdir()) == []


def test_verbose_adds_usds_own_text_after_the_line(tmp_path, capsys):
    fake = tmp_path / "fake.usda"
    fake.write_text("hello world\n")
    assert main(["inspect", str(fake)]) == 2
    assert "pxrInternal" not in capsys.readouterr().err
    assert main(["inspect", str(fake), "--verbose"]) == 2
    first, *rest = capsys.readouterr().err.strip().splitlines()
    assert first.startswith(f"usd-retarget: error: {fake}: cannot be read as USD: ") and "not a valid usda" in "".join(rest)
