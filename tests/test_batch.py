"""usd-retarget batch (issue 14): many shots on a real Dask LocalCluster of two worker processes."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest
from conftest import SAMPLES
from numpy.testing import assert_allclose

from usd_retarget import batch
from usd_retarget import pipeline
from usd_retarget.cli import main as cli_main
from usd_retarget.usd.reading import read_animation

FAST = {"ground": False}          # admm: keeps the shots quick; the batch machinery is the same


def _transfer_shot(name, **options):
    return {"name": name, "source": "quadruped_gallop.usdc", "source_rest": "quadruped_rest.usdc",
            "target_rest": "camel_rest.usdc", "markers": "quadruped_camel_markers.json",
            "options": {**FAST, **options}}


def _manifest(folder, shots):
    """A manifest in the sample folder's terms: its paths are relative to it, so it lies there
    in spirit; written into folder with paths relative to folder (symlinks to the samples)."""
    for name in ("quadruped_gallop.usdc", "quadruped_rest.usdc", "camel_rest.usdc", "camel_gallop.usdc",
                 "quadruped_camel_markers.json"):
        link = folder / name
        if not link.exists():
            link.symlink_to(SAMPLES / name)
    path = folder / "manifest.json"
    path.write_text(json.dumps({"shots": shots}))
    return path


BAD_MANIFESTS = {
    "unknown field": ({"name": "a", "source": "quadruped_gallop.usdc", "target": "camel_gallop.usdc", "colour": 1},
                      "shot 'a': unknown field 'colour'"),
    "missing source": ({"name": "a", "target": "camel_gallop.usdc"}, "shot 'a': field 'source' is missing"),
    "missing file": ({"name": "a", "source": "nope.usdc", "target": "camel_gallop.usdc"},
                     "shot 'a': field 'source': no such file"),
    "both targets": ({"name": "a", "source": "quadruped_gallop.usdc", "target": "camel_gallop.usdc",
                      "target_rest": "camel_rest.usdc"}, "shot 'a': give exactly one of the fields"),
    "unknown option": ({"name": "a", "source": "quadruped_gallop.usdc", "target": "camel_gallop.usdc",
                        "options": {"speed": 3}}, "shot 'a': field 'options': unknown option 'speed'"),
    "bad option value": ({"name": "a", "source": "quadruped_gallop.usdc", "target": "camel_gallop.usdc",
                          "options": {"travel": "sideways"}}, "shot 'a': field 'options': travel must be one of"),
    "bad name": ({"name": "../a", "source": "quadruped_gallop.usdc", "target": "camel_gallop.usdc"},
                 "shot 2: field 'name' must be a folder name"),
}


@pytest.mark.parametrize("case", sorted(BAD_MANIFESTS))
def test_bad_manifest_is_one_line_and_exit_2_before_any_work(tmp_path, capsys, case):
    entry, message = BAD_MANIFESTS[case]
    good = {"name": "ok", "source": "quadruped_gallop.usdc", "target": "camel_gallop.usdc"}
    manifest = _manifest(tmp_path, [good, entry])
    out = tmp_path / "out"
    assert cli_main(["batch", str(manifest), "-o", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and "manifest.json" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()                                          # nothing started


def test_batch_isolates_failures_shares_the_correspondence_and_resumes(tmp_path, capsys):
    manifest = _manifest(tmp_path, [
        _transfer_shot("walk"),
        _transfer_shot("still", travel="none"),
        {"name": "broken", "source": "quadruped_rest.usdc", "target": "camel_gallop.usdc"},   # not animated
    ])
    out, report = tmp_path / "out", tmp_path / "report.json"
    assert cli_main(["batch", str(manifest), "-o", str(out), "--workers", "2", "--report", str(report),
                     "--quiet"]) == 1
    r = json.loads(report.read_text())
    assert r["scheduler"].startswith("tcp://")
    rows = {row["name"]: row for row in r["shots"]}
    assert [row["name"] for row in r["shots"]] == ["walk", "still", "broken"]
    for name in ("walk", "still"):
        assert rows[name]["status"] == "ok" and rows[name]["success"] and rows[name]["error"] is None
        assert os.path.exists(rows[name]["output"]) and (out / name / "report.json").exists()
        assert rows[name]["momentum"]["after"] <= 0.5 * rows[name]["momentum"]["before"]
    assert rows["broken"]["status"] == "failed" and rows["broken"]["output"] is None
    assert "quadruped_rest.usdc" in rows["broken"]["error"] and "time-sampled" in rows["broken"]["error"]
    # one correspondence for the two transfer shots, computed once, reused by both transfers
    assert len(r["correspondences"]) == 1 and r["correspondences"][0]["shots"] == ["walk", "still"]
    assert r["correspondences"][0]["computed"]
    for name in ("walk", "still"):
        shot_report = json.loads((out / name / "report.json").read_text())
        assert shot_report["transfer"]["correspondence_reused"] is True
    summary = (out / "summary.md").read_text()
    assert "| broken | failed |" in summary and "| walk | ok |" in summary
    # the same shot run alone gives the same points
    alone = tmp_path / "alone.usdc"
    pipeline.retarget(str(SAMPLES / "quadruped_gallop.usdc"), None, str(alone), pipeline.RetargetOptions(**FAST),
                      target_rest=str(SAMPLES / "camel_rest.usdc"), source_rest=str(SAMPLES / "quadruped_rest.usdc"),
                      markers=str(SAMPLES / "quadruped_camel_markers.json"), progress=False)
    assert_allclose(read_animation(rows["walk"]["output"]).points, read_animation(alone).points, atol=1e-6)
    # a second call skips the shots whose outputs and stamps match, and tries the failed one again
    stamp = (out / "walk" / "walk.usdc").stat().st_mtime_ns
    assert cli_main(["batch", str(manifest), "-o", str(out), "--report", str(report), "--quiet"]) == 1
    again = {row["name"]: row["status"] for row in json.loads(report.read_text())["shots"]}
    assert again == {"walk": "skipped", "still": "skipped", "broken": "failed"}
    assert (out / "walk" / "walk.usdc").stat().st_mtime_ns == stamp
    # a changed option is a changed stamp: that shot runs again
    manifest.write_text(json.dumps({"shots": [_transfer_shot("walk", c=0.5), _transfer_shot("still", travel="none")]}))
    assert cli_main(["batch", str(manifest), "-o", str(out), "--report", str(report), "--quiet"]) == 0
    assert {row["name"]: row["status"] for row in json.loads(report.read_text())["shots"]} == \
        {"walk": "ok", "still": "skipped"}


def test_batch_survives_a_worker_killed_mid_shot(tmp_path):
    """Kill the worker process running a shot: the scheduler gives the shot to a worker again."""
    from distributed import Client, LocalCluster

    manifest = _manifest(tmp_path, [_transfer_shot("one"), _transfer_shot("two", travel="none")])
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(cluster)
    try:
        result = {}
        runner = threading.Thread(target=lambda: result.update(
            batch.run_batch(manifest, tmp_path / "out", scheduler=cluster.scheduler_address, progress=False)))
        runner.start()
        killed = None
        deadline = time.time() + 60
        while killed is None and time.time() < deadline:
            busy = {w: keys for w, keys in client.processing().items() if any("shot-" in str(k) for k in keys)}
            if busy:
                time.sleep(0.5)                                      # well into the shot
                worker = next(iter(busy))
                pid = client.run(os.getpid, workers=[worker])[worker]
                os.kill(pid, signal.SIGKILL)
                killed = pid
            time.sleep(0.05)
        runner.join(timeout=300)
        assert killed is not None and not runner.is_alive()
        rows = {row["name"]: row for row in result["shots"]}
        assert rows["one"]["status"] == "ok" and rows["two"]["status"] == "ok"
        for row in rows.values():
            assert np.isfinite(read_animation(row["output"]).points).all()
    finally:
        client.close()
        cluster.close()
