"""CLI: subcommands, JSON output, and bad input as one line on stderr with exit status 2."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import pytest

from test_reading import BAD, _bad_stages
from usd_retarget import schema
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


@pytest.mark.parametrize("name", BAD)
def test_bad_input_exit_status_2_one_line(tmp_path, capsys, name):
    path, kwargs, fragment, _ = _bad_stages(tmp_path)[name]
    before = _digest(path)
    argv = ["inspect", str(path)] + (["--prim", kwargs["prim"]] if "prim" in kwargs else [])
    if name in ("static",):
        pytest.skip("inspect reads a static mesh as a rest mesh; the animation commands refuse it")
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
