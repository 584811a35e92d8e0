"""CLI: subcommands, JSON output, and bad input as one line on stderr with exit status 2."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import pytest

from conftest import SAMPLES

from test_reading import BAD, _bad_stages
from usd_retarget.usd import schema
from usd_retarget.cli import main


def _digest(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest() if path.exists() else None


def test_inspect_json_on_shared_horse(shared_stages, capsys):
    assert main(["inspect", str(shared_stages / "horse_gallop.usdc"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 48 and info["vertices"] == 8431
    assert info["prim"] == "/Horse/Mesh" and info["up_axis"] == "Y"
    assert info["time_codes"] == [1.0, 48.0] and info["time_codes_per_second"] == 24.0


def test_inspect_text_on_rest_mesh(shared_stages, capsys):
    assert main(["inspect", str(shared_stages / "camel_reference.usdc")]) == 0
    out = capsys.readouterr().out
    assert "static (rest mesh)" in out and "21887" in out


def test_plugin_path(capsys):
    assert main(["plugin-path"]) == 0
    assert capsys.readouterr().out.strip() == schema.plugin_path()


@pytest.mark.parametrize("name", [b for b in BAD if b != "static"])  # inspect reads a static mesh as rest
def test_bad_input_exit_status_2_one_line(tmp_path, capsys, name):
    path, kwargs, fragment, _ = _bad_stages(tmp_path)[name]
    before = _digest(path)
    argv = ["inspect", str(path)] + (["--prim", kwargs["prim"]] if "prim" in kwargs else [])
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("usd-retarget: error: ")
    assert path.name in err and fragment in err
    assert "Traceback" not in err
    assert _digest(path) == before


def test_console_entry_point_no_traceback(tmp_path):
    res = subprocess.run([sys.executable, "-m", "usd_retarget.cli", "inspect", str(tmp_path / "none.usda")],
                         capture_output=True, text=True)
    assert res.returncode == 2
    assert res.stderr.strip().endswith("none.usda: no such file")
    assert "Traceback" not in res.stderr


WRITERS = ["segment", "analyze", "run"]


@pytest.mark.parametrize("command", WRITERS)
@pytest.mark.parametrize("name", ["missing", "garbage", "no mesh", "static", "few frames", "nan", "topology"])
def test_writing_commands_leave_no_output_on_bad_input(tmp_path, capsys, command, name):
    path, kwargs, fragment, _ = _bad_stages(tmp_path)[name]
    before = _digest(path)
    out = tmp_path / "out" / "result.usda"
    out.parent.mkdir()
    argv = [command, str(path)] + ([str(path)] if command == "run" else []) + ["-o", str(out),
                                                                               "--report", str(tmp_path / "out" / "r.json")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("usd-retarget: error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert path.name in err
    assert list(out.parent.iterdir()) == []          # nothing written, not even a temporary file
    assert _digest(path) == before


@pytest.fixture
def transfer_inputs(tmp_path):
    from conftest import box, write_mesh_stage
    import numpy as np

    pts, counts, idx = box()
    frames = pts[None] * (1 + 0.05 * np.arange(5))[:, None, None]
    anim = write_mesh_stage(tmp_path / "anim.usda", frames, counts, idx)
    rest = write_mesh_stage(tmp_path / "rest.usda", pts, counts, idx, static=True)
    big, bc, bi = box(size=(2, 1, 1))
    other = write_mesh_stage(tmp_path / "other.usda", np.vstack([big, big.mean(0)]), bc, bi, static=True)
    return anim, rest, other


def _transfer(tmp_path, anim, rest, target, markers=None):
    argv = ["transfer", str(anim), "--source-rest", str(rest), "--target-rest", str(target),
            "-o", str(tmp_path / "t.usda"), "--quiet", "--no-cache"]
    return main(argv + (["--markers", str(markers)] if markers else []))


def test_transfer_same_topology_needs_no_markers(tmp_path, transfer_inputs):
    from numpy.testing import assert_allclose

    from usd_retarget.usd.reading import read_animation

    anim, rest, _ = transfer_inputs
    assert _transfer(tmp_path, anim, rest, rest) == 0
    assert_allclose(read_animation(tmp_path / "t.usda").points, read_animation(anim).points, atol=1e-5)


@pytest.mark.parametrize("case,fragment", [
    ("malformed", "JSON"), ("out of range", "out of range"), ("too few", "marker"), ("rest count", "points"),
])
def test_transfer_bad_markers_exit_2(tmp_path, capsys, transfer_inputs, case, fragment):
    anim, rest, other = transfer_inputs
    markers = tmp_path / "m.json"
    target = other
    if case == "malformed":
        markers.write_text("[[0, 1], [2")
    elif case == "out of range":
        markers.write_text(json.dumps([[0, 0], [1, 1], [2, 2], [4, 99]]))
    elif case == "too few":
        markers.write_text(json.dumps([[0, 0], [1, 1]]))
    else:
        markers = None
        rest, target = other, other      # a 9-point rest for an 8-point animation
    assert _transfer(tmp_path, anim, rest, target, markers) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment.lower() in err.lower() and "Traceback" not in err
    assert not (tmp_path / "t.usda").exists()


def test_run_that_cannot_finish_says_why_even_when_quiet(tmp_path, capsys):
    """--quiet silences progress, not failure: the message names the constraint, the segment,
    the frames and the option; nothing is written; exit status 1."""
    from usd_retarget.cli import main

    out = tmp_path / "camel.usda"
    rc = main(["run", str(SAMPLES / "quadruped_gallop.usdc"), "--target-rest", str(SAMPLES / "camel_rest.usdc"),
               "--source-rest", str(SAMPLES / "quadruped_rest.usdc"),
               "--markers", str(SAMPLES / "quadruped_camel_markers.json"), "-o", str(out),
               "--time-limit", "1e-6", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and not out.exists() and not out.with_suffix(".target.usdc").exists()
    assert "nothing written" in err and "relax it with --" in err and "frame" in err
    import re
    named = re.search(r"on '([a-z_0-9-]+)", err)                    # a segment (pair) by its body-part name
    assert named and any(part in named.group(1) for part in ("trunk", "head", "neck", "tail", "upper", "foot"))


@pytest.mark.parametrize("option", [["--travel", "sideways"], ["--speed-factors", "2", "1"]])
def test_run_refuses_bad_travel_and_speed_factors(tmp_path, capsys, option):
    from usd_retarget.cli import main

    try:
        rc = main(["run", str(SAMPLES / "quadruped_gallop.usdc"), str(SAMPLES / "camel_gallop.usdc"),
                   "-o", str(tmp_path / "x.usda"), "--quiet"] + option)
    except SystemExit as exc:            # argparse refuses an unknown choice itself, with status 2
        rc = exc.code
    assert rc == 2 and not (tmp_path / "x.usda").exists()
    assert "Traceback" not in capsys.readouterr().err
