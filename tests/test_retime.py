"""Froude retiming (issue 26): `--retime froude` plays a bigger or smaller body at its own
dynamically similar cadence, k = sqrt(L_target / L_source), with the goal to match.

The shared horse's variants (0.5x, 2x, 4x, each with its mass scaled by the cube: one density)
are made in fixtures; every figure is measured on the written files by tests/physics_check.py
(plain pxr reads, the divergence-theorem COM), not by the package's own measures.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib

import numpy as np
import pytest
from numpy.testing import assert_allclose

from conftest import SAMPLES, horse_variant
from physics_check import angular_momentum_error, height_period, momentum_error, read_world_points
from usd_retarget import pipeline
from usd_retarget.cli import main as cli_main
from usd_retarget.motion.retime import Retime, froude_numbers, retime_of, stride_period
from usd_retarget.usd.reading import read_animation

HEADING = np.array([0.0, 0.0, 1.0])       # the horse faces +Z


def _sha(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


# ------------------------------------------------------------------ the rule, on known curves

def test_stride_period_and_froude_numbers_of_a_known_curve():
    """A COM height bouncing at 2 Hz has a 0.5 s period; played sqrt(4) = 2 times slower by a body
    4 times as long, its stride Froude number f sqrt(L/g) is the same."""
    t = np.arange(48) / 24.0
    com = np.zeros((48, 3))
    com[:, 1] = 1.0 + 0.05 * np.sin(2 * np.pi * 2.0 * t) + 0.01 * np.sin(2 * np.pi * 4.0 * t)
    assert stride_period(com[:, 1], t, periodic=True) == pytest.approx(0.5, rel=1e-3)
    a = froude_numbers(com, t, 1, 1.0, 0.0, periodic=True)
    b = froude_numbers(com * 4.0, 2.0 * t, 1, 4.0, 0.0, periodic=True)
    assert a["kind"] == b["kind"] == "stride"
    assert a["froude"] == pytest.approx(2.0 * np.sqrt(1.0 / 9.80665), rel=1e-3)
    assert b["froude"] == pytest.approx(a["froude"], rel=1e-6)
    moving = froude_numbers(com, t, 1, 1.0, 3.0, periodic=True)       # 3 m/s on 1 m: v²/(gL)
    assert moving["kind"] == "speed" and moving["froude"] == pytest.approx(9.0 / 9.80665)


def test_retime_maps_times_about_the_start_and_the_layer_offset_agrees():
    r = Retime("froude", 1.0, 4.0, 2.0, start_code=1.0, start_seconds=1.0 / 24)
    assert np.allclose(r.codes([1.0, 2.0, 48.0]), [1.0, 3.0, 95.0])
    offset = r.layer_offset()
    assert [offset * c for c in (1.0, 2.0, 48.0)] == [1.0, 3.0, 95.0]
    assert Retime().codes([3.0]) == [3.0] and Retime().animation("anything") == "anything"


def test_usd_core_composes_a_sublayer_through_a_scaling_layer_offset(tmp_path):
    """The composed timing the output relies on: a sublayer's sample at time t is read at
    offset + scale t through the stage, and in between USD interpolates linearly."""
    from pxr import Sdf, Usd

    inner = Usd.Stage.CreateNew(str(tmp_path / "inner.usda"))
    attr = inner.DefinePrim("/P").CreateAttribute("v", Sdf.ValueTypeNames.Double)
    for t in range(1, 5):
        attr.Set(float(t * t), Usd.TimeCode(t))
    inner.GetRootLayer().Save()
    outer = Sdf.Layer.CreateNew(str(tmp_path / "outer.usda"))
    outer.subLayerPaths.append("inner.usda")
    outer.subLayerOffsets[0] = Retime("froude", k=1.5, start_code=1.0).layer_offset()
    outer.Save()
    stage = Usd.Stage.Open(str(tmp_path / "outer.usda"))
    v = stage.GetAttributeAtPath("/P.v")
    for t in range(1, 5):
        assert v.Get(Usd.TimeCode(1.0 + 1.5 * (t - 1))) == pytest.approx(t * t)
    assert v.Get(Usd.TimeCode(1.75)) == pytest.approx(2.5)          # halfway between 1 and 4
    assert sorted(v.GetTimeSamples()) == pytest.approx([1.0, 2.5, 4.0, 5.5])


def test_froude_length_needs_retime_froude_and_bad_lengths_are_refused(tmp_path):
    from usd_retarget.errors import OptionError

    with pytest.raises(OptionError, match="--froude-length needs --retime froude"):
        pipeline.RetargetOptions(froude_length=(1.0, 2.0))
    with pytest.raises(OptionError, match="delta-only"):
        pipeline.RetargetOptions(retime="froude", delta_only=True)
    anim = read_animation(SAMPLES / "quadruped_gallop.usdc")
    with pytest.raises(OptionError, match="above 0"):
        retime_of("froude", anim, anim, (1.0, 0.0))


# ------------------------------------------------------------------ the shared horse, resized

SIZES = (0.5, 2.0, 4.0)
#: the tests of one size in one xdist group (pyproject: --dist loadgroup): one worker runs it once
SIZE_PARAMS = [pytest.param(size, marks=pytest.mark.xdist_group(f"resized-{size}")) for size in SIZES]


@pytest.fixture(scope="module")
def resized(tmp_path_factory):
    """run(size) -> (source, initial target, output, report, target sha256 before the run):
    the gallop onto the horse scaled by `size` and phase-shifted by 6 frames (a quarter cycle),
    with --retime froude, each run once."""
    from conftest import SHARED

    if not SHARED.is_dir():
        pytest.skip("../shared/stages is absent")
    done = {}

    def run(size, travel=(0.0, 0.0, 0.0), model="com"):
        key = (size, tuple(travel), model)
        if key not in done:
            base = read_animation(SHARED / "horse_gallop.usdc")
            folder = tmp_path_factory.mktemp(f"size{size}")
            src = horse_variant(folder / "source.usdc", base, prim="/Source/Mesh", travel=travel)
            tgt = horse_variant(folder / "target.usdc", base, prim="/Target/Mesh", scale=size, roll=6,
                                travel=size * np.asarray(travel))
            sha = _sha(tgt)
            out = folder / f"out_{model}.usdc"
            res = pipeline.retarget(str(src), str(tgt), str(out),
                                    pipeline.RetargetOptions(retime="froude", model=model), progress=False)
            done[key] = (src, tgt, out, res.report, sha)
        return done[key]
    return run


@pytest.mark.parametrize("size", SIZE_PARAMS)
def test_resized_horse_plays_at_its_froude_cadence(resized, size):
    src, tgt, out, r, sha = resized(size)
    k = np.sqrt(size)
    assert r["objective"]["success"], r["objective"]["message"]
    assert r["periodic"] is True                                     # the loop still loops
    assert r["retime"]["k"] == pytest.approx(k, rel=1e-3)           # heights in the ratio of the sizes
    sp, stri, s_sec = read_world_points(str(src))
    op, otri, o_sec = read_world_points(str(out))
    dt_s = np.median(np.diff(s_sec))
    assert (o_sec[-1] - o_sec[0] + k * dt_s) == pytest.approx(k * (s_sec[-1] - s_sec[0] + dt_s), rel=0.03)
    assert height_period(op, otri, o_sec) == pytest.approx(k * height_period(sp, stri, s_sec), rel=0.05)
    f = r["retime"]
    assert f["froude_output"]["froude"] == pytest.approx(f["froude_source"]["froude"], rel=0.05)


@pytest.mark.parametrize("size", SIZE_PARAMS)
def test_resized_horse_meets_the_physical_truth_rule_against_the_froude_goal(resized, size):
    """P (and L) measured outside at the retimed times against the Froude goal: the initial target
    (the scaled, phase-shifted gallop) measured as if retimed, then the output."""
    src, tgt, out, r, _ = resized(size)
    k = np.sqrt(size)
    before = momentum_error(str(src), str(tgt), True, froude=k, retime_target=True)
    after = momentum_error(str(src), str(out), True, froude=k)
    assert before["error_rms"] > 0.05 * before["source_rms"]          # the phase shift is far from it
    assert after["error_rms"] <= 0.5 * before["error_rms"], (before["error_rms"], after["error_rms"])
    lb = angular_momentum_error(str(src), str(tgt), True, froude=k, retime_target=True)
    la = angular_momentum_error(str(src), str(out), True, froude=k)
    assert la["error_rms"] <= lb["error_rms"] * 1.01                  # the COM model keeps L (issue 25's is lower)


def test_articulated_model_halves_both_momenta_against_the_froude_goal(resized):
    """The angular goal follows the Froude rule too (L_s (M_t/M_s) k³ at t' = k t): on the 2x horse
    the articulated model halves the outside L error as well as P (issue 25's rule for L)."""
    src, tgt, out, r, _ = resized(2.0, model="articulated")
    k = np.sqrt(2.0)
    assert r["objective"]["success"], r["objective"]["message"]
    before = momentum_error(str(src), str(tgt), True, froude=k, retime_target=True)
    after = momentum_error(str(src), str(out), True, froude=k)
    assert after["error_rms"] <= 0.5 * before["error_rms"]
    lb = angular_momentum_error(str(src), str(tgt), True, froude=k, retime_target=True)
    la = angular_momentum_error(str(src), str(out), True, froude=k)
    assert lb["error_rms"] > 0.05 * lb["goal_rms"]
    assert la["error_rms"] <= 0.5 * lb["error_rms"], (lb["error_rms"], la["error_rms"])


@pytest.mark.xdist_group("resized-2.0")
def test_retimed_loop_closes_as_smoothly_as_before(resized, tmp_path):
    """The output's closing step (last frame to first, less the travel) against its median step
    is what the same run gives without retiming (within 10 %): the seam is retimed with the rest."""
    src, tgt, out, r, _ = resized(2.0)
    plain = tmp_path / "plain.usdc"
    assert pipeline.retarget(str(src), str(tgt), str(plain), pipeline.RetargetOptions(), progress=False).output

    def closing(path):
        p = read_world_points(str(path))[0]
        steps = np.linalg.norm(np.diff(p, axis=0), axis=2).mean(axis=1)
        return float(np.linalg.norm(p[0] - p[-1], axis=1).mean() / np.median(steps))

    assert closing(out) == pytest.approx(closing(plain), rel=0.10)


@pytest.mark.xdist_group("resized-2.0")
def test_retimed_output_composes_over_an_untouched_target(resized):
    """The target's bytes are unchanged; the output sublayers it through the layer offset, so that
    its own samples play on the new timeline; our samples sit at the retimed codes."""
    from pxr import Usd, UsdGeom

    src, tgt, out, r, sha = resized(2.0)
    assert _sha(tgt) == sha
    k = r["retime"]["k"]
    stage = Usd.Stage.Open(str(out))
    layer = stage.GetRootLayer()
    assert layer.subLayerOffsets[0].scale == pytest.approx(k)
    codes = read_animation(tgt).time_codes
    retimed = codes[0] + k * (codes - codes[0])
    points = UsdGeom.Mesh(stage.GetPrimAtPath("/Target/Mesh")).GetPointsAttr()
    assert np.allclose(points.GetTimeSamples(), retimed)
    assert stage.GetStartTimeCode() == pytest.approx(retimed[0])
    assert stage.GetEndTimeCode() == pytest.approx(retimed[-1])
    ours = Usd.Stage.Open(layer, Usd.Stage.LoadAll).GetRootLayer()
    spec = ours.GetAttributeAtPath("/Target/Mesh.points")
    for i in (0, 7, len(codes) - 1):
        written = np.asarray(spec.GetInfo("timeSamples")[float(retimed[i])])
        assert np.array_equal(np.asarray(points.Get(Usd.TimeCode(float(retimed[i])))), written)
    # the target's own samples: its mesh's points seen through the sublayer alone, retimed
    target_only = Usd.Stage.Open(str(tgt))
    inner = UsdGeom.Mesh(target_only.GetPrimAtPath("/Target/Mesh")).GetPointsAttr()
    extent = UsdGeom.Mesh(stage.GetPrimAtPath("/Target/Mesh")).GetExtentAttr()
    assert extent.GetNumTimeSamples() == len(codes)
    assert inner.Get(Usd.TimeCode(float(codes[5]))) is not None
    src_ref = stage.GetPrimAtPath("/RetargetSource").GetMetadata("references").GetAddedOrExplicitItems()[0]
    assert src_ref.layerOffset.scale == pytest.approx(k)               # the source plays on it too


def test_travelling_double_horse_gets_root_two_times_the_speed(resized):
    """A source travelling at 2 units/s onto the horse twice the size: sqrt(2) times the speed."""
    src, tgt, out, r, _ = resized(2.0, travel=2.0 * HEADING)
    assert r["objective"]["success"], r["objective"]["message"]
    after = momentum_error(str(src), str(out), True, froude=np.sqrt(2.0))
    speed = float(np.linalg.norm(after["target_travel"]))
    assert speed == pytest.approx(2.0 * np.sqrt(2.0), rel=0.02)
    f = r["retime"]
    assert f["froude_source"]["kind"] == f["froude_output"]["kind"] == "speed"
    assert f["froude_output"]["froude"] == pytest.approx(f["froude_source"]["froude"], rel=0.05)


# ------------------------------------------------------------------ the sample pair, both commands

def test_retimed_transfer_then_run_retimes_once_and_none_refuses_it(tmp_path):
    """`transfer --retime froude` writes the camel on its timeline; `run --retime froude` on it
    sees it is retimed already (k, not k²); `run` without it refuses with one line, exit 2."""
    base = [str(SAMPLES / "quadruped_gallop.usdc"), "--source-rest", str(SAMPLES / "quadruped_rest.usdc"),
            "--target-rest", str(SAMPLES / "camel_rest.usdc"), "--markers",
            str(SAMPLES / "quadruped_camel_markers.json"), "--quiet"]
    camel = tmp_path / "camel.usdc"
    assert cli_main(["transfer", *base, "-o", str(camel), "--retime", "froude", "--report",
                     str(tmp_path / "t.json")]) == 0
    t = json.load(open(tmp_path / "t.json"))["retime"]
    source, target = read_animation(SAMPLES / "quadruped_gallop.usdc"), read_animation(camel)
    assert t["mode"] == "froude" and t["k"] > 1.1                   # the camel is the taller
    assert np.allclose(target.time_codes, source.time_codes[0] + t["k"] * (source.time_codes - source.time_codes[0]))
    out = tmp_path / "out.usdc"
    assert cli_main(["run", str(SAMPLES / "quadruped_gallop.usdc"), str(camel), "-o", str(out), "--retime", "froude",
                     "--report", str(tmp_path / "r.json"), "--quiet"]) == 0
    r = json.load(open(tmp_path / "r.json"))
    assert r["retime"]["k"] == pytest.approx(t["k"], rel=1e-3)
    assert np.allclose(read_animation(out).time_codes, target.time_codes)     # retimed once
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(str(out))
    assert layer.subLayerOffsets[0].scale == 1.0                     # the camel's samples are retimed
    refused = tmp_path / "refused.usdc"
    assert cli_main(["run", str(SAMPLES / "quadruped_gallop.usdc"), str(camel), "-o", str(refused), "--quiet"]) == 2
    assert not refused.exists()


def test_retime_none_writes_what_a_run_without_the_option_writes(tmp_path):
    """--retime none is today's run: the same bytes, and no retime in the stamp."""
    from pxr import Sdf

    src, tgt = SAMPLES / "quadruped_gallop.usdc", tmp_path / "target.usdc"
    anim = read_animation(src)
    horse_variant(tgt, anim, scale=1.3, roll=3, prim="/Target/Mesh")
    a, b = tmp_path / "a.usdc", tmp_path / "b.usdc"
    assert cli_main(["run", str(src), str(tgt), "-o", str(a), "--quiet", "--no-ground"]) == 0
    assert cli_main(["run", str(src), str(tgt), "-o", str(b), "--quiet", "--no-ground", "--retime", "none"]) == 0
    assert _sha(a) == _sha(b)
    layer = Sdf.Layer.FindOrOpen(str(a))
    data = layer.customLayerData
    assert "retime" not in data and "retime" not in dict(data.get("options", {}))


# ------------------------------------------------------------------ another client: Blender

BLENDER_PYTHON = os.environ.get("USD_RETARGET_BLENDER_PYTHON")


@pytest.mark.skipif(not BLENDER_PYTHON, reason="set USD_RETARGET_BLENDER_PYTHON to a Python with bpy")
def test_blender_plays_a_retimed_output_over_its_retimed_frame_range(tmp_path):
    """Blender's USD importer on a retimed run: its scene spans the retimed frames, and the points
    it plays at whole frames are usd-core's composed points there (1e-4 m)."""
    import subprocess

    from pxr import Usd, UsdGeom

    src, tgt = SAMPLES / "quadruped_gallop.usdc", tmp_path / "target.usdc"
    horse_variant(tgt, read_animation(src), scale=2.0, roll=3, prim="/Target/Mesh")
    out = tmp_path / "out.usda"
    res = pipeline.retarget(str(src), str(tgt), str(out), pipeline.RetargetOptions(retime="froude", ground=False),
                            progress=False)
    played = tmp_path / "played.npz"
    script = pathlib.Path(__file__).with_name("clients") / "blender_points.py"
    subprocess.run([BLENDER_PYTHON, str(script), str(out), "Mesh", str(played)], check=True,
                   capture_output=True, timeout=600)
    data = np.load(played)
    stage = Usd.Stage.Open(str(out))
    first, last = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    assert res.report["retime"]["k"] == pytest.approx(np.sqrt(2.0), rel=1e-3)
    assert list(data["frame_range"]) == [int(np.floor(first)), int(np.ceil(last))] or \
        list(data["frame_range"]) == [round(first), round(last)]
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Target/Mesh"))
    frames = np.arange(int(data["frame_range"][0]), int(data["frame_range"][1]) + 1)
    for i in np.linspace(0, len(frames) - 1, 5).astype(int):
        usd = np.asarray(mesh.GetPointsAttr().Get(Usd.TimeCode(float(frames[i]))), dtype=np.float64)
        z_up = np.stack([usd[:, 0], -usd[:, 2], usd[:, 1]], axis=-1)
        assert_allclose(data["points"][i], z_up, atol=1e-4)
