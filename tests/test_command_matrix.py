"""Every command runs on every command's output, its own included: exit 0, or exit 2 with one
line (issue 28)."""

from __future__ import annotations

import pytest

from conftest import SAMPLES
from usd_retarget.cli import main

REST, CAMEL, MARKERS = SAMPLES / "quadruped_rest.usdc", SAMPLES / "camel_rest.usdc", SAMPLES / "quadruped_camel_markers.json"
PRODUCERS = ("segment", "analyze", "ground", "transfer", "run")
COMMANDS = ("inspect", "segment", "analyze", "ground", "transfer", "run")


def _command(name: str, stage, out, camel) -> list:
    common = ["-o", str(out), "--quiet"]
    if name == "inspect":
        return ["inspect", str(stage)]
    if name == "transfer":
        return ["transfer", str(stage), "--source-rest", str(REST), "--target-rest", str(CAMEL), "--markers",
                str(MARKERS), *common]
    if name == "run":
        return ["run", str(stage), str(camel), *common]
    return [name, str(stage), *common]


@pytest.fixture(scope="module")
def outputs(tmp_path_factory, quadruped):
    """Each producing command's output on the sample gallop (run: onto the transferred camel)."""
    folder = tmp_path_factory.mktemp("matrix")
    made = {}
    camel = folder / "transfer.usdc"
    for name in PRODUCERS:
        out = folder / f"{name}.usdc"
        assert main(_command(name, quadruped, out, camel)) == 0, name
        made[name] = out
    return made, camel


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("producer", PRODUCERS)
def test_every_command_on_every_output(outputs, tmp_path, capsys, producer, command):
    made, camel = outputs
    out = tmp_path / f"{command}.usdc"
    status = main(_command(command, made[producer], out, camel))
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if status == 2:
        lines = [line for line in err.strip().splitlines() if line.strip() and "warning" not in line]
        assert len(lines) == 1 and lines[0].startswith("usd-retarget"), err
        assert not out.exists()
    else:
        assert status == 0, err
        assert command == "inspect" or out.exists()
