"""Writing: override layers over a target, complete stages, atomic saves and validation."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from numpy.testing import assert_allclose
from pxr import Sdf, Usd, UsdGeom, UsdPhysics

from conftest import box, write_mesh_stage
from usd_retarget.errors import OutputError
from usd_retarget.usd.reading import read_animation, read_rest
from usd_retarget.usd.files import atomic_path
from usd_retarget.usd.writing import OverrideLayer, validate, write_animation_stage


def _digest(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


@pytest.fixture
def target(tmp_path):
    pts, counts, idx = box()
    frames = pts[None] * (1 + 0.1 * np.arange(6))[:, None, None]
    shift = np.stack([np.arange(6) * 0.5, np.arange(6) * 0.1, np.zeros(6)], axis=1)
    return write_mesh_stage(tmp_path / "target.usda", frames, counts, idx, parent_translate=shift,
                            meters_per_unit=0.01)


def test_round_trip_through_composed_output(target, tmp_path):
    before = _digest(target)
    anim = read_animation(target)
    new = anim.points + np.array([0.0, 0.3, 0.0]) * np.arange(6)[:, None, None]
    layer = OverrideLayer(target, tmp_path / "out.usda")
    layer.set_metadata(anim)
    layer.stamp({"target": str(target)}, {"test": True})
    layer.set_points(anim, new)
    out = layer.save()
    again = read_animation(out)
    assert_allclose(again.points, new, atol=1e-5)          # float32 storage
    assert again.topology.same_as(anim.topology)
    assert _digest(target) == before                       # target untouched
    stage = Usd.Stage.Open(out)
    root = stage.GetRootLayer()
    assert root.subLayerPaths[0] == "target.usda"          # relative, composes over the target
    assert root.customLayerData["tool"] == "usd-retarget"
    assert root.customLayerData["options"]["test"] is True
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    assert UsdPhysics.GetStageKilogramsPerUnit(stage) == pytest.approx(1.0)
    assert stage.GetStartTimeCode() == 1 and stage.GetEndTimeCode() == 6
    assert root.GetPrimAtPath("/Root/Mesh").specifier == Sdf.SpecifierOver
    extent = UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Mesh")).GetExtentAttr().Get(3)
    local = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Mesh")).GetPointsAttr().Get(3))
    assert_allclose(np.asarray(extent), [local.min(0), local.max(0)], atol=1e-6)
    assert validate(out) == []


def test_delta_only_writes_overrides_without_sublayer(target, tmp_path):
    anim = read_animation(target)
    layer = OverrideLayer(target, tmp_path / "delta.usda", delta_only=True)
    layer.set_points(anim, anim.points * 2)
    out = layer.save()
    delta = Sdf.Layer.FindOrOpen(out)
    assert list(delta.subLayerPaths) == []
    assert delta.GetPrimAtPath("/Root/Mesh").specifier == Sdf.SpecifierOver
    # stacked by hand over the target in a shot, it gives the result
    shot = Sdf.Layer.CreateAnonymous(".usda")
    shot.subLayerPaths = [out, str(target)]
    assert_allclose(read_animation(Usd.Stage.Open(shot)).points, anim.points * 2, atol=1e-5)


def test_refuses_existing_output_and_inputs(target, tmp_path):
    anim = read_animation(target)
    (tmp_path / "exists.usda").write_text("#usda 1.0\n")
    layer = OverrideLayer(target, tmp_path / "exists.usda")
    layer.set_points(anim, anim.points)
    with pytest.raises(OutputError, match="exists already"):
        layer.save()
    assert (tmp_path / "exists.usda").read_text() == "#usda 1.0\n"
    layer.save(force=True)
    assert read_animation(tmp_path / "exists.usda").frame_count == 6
    with pytest.raises(OutputError, match="over an input"):
        OverrideLayer(target, target).save(force=True)


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    final = tmp_path / "x.usda"
    with pytest.raises(RuntimeError):
        with atomic_path(str(final)) as tmp:
            open(tmp, "w").write("partial")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_complete_animation_stage(tmp_path):
    pts, counts, idx = box()
    rest_path = write_mesh_stage(tmp_path / "rest.usda", pts, counts, idx, static=True,
                                 meters_per_unit=0.5)
    rest = read_rest(rest_path)
    frames = pts[None] + np.arange(5)[:, None, None] * 0.1
    out = write_animation_stage(tmp_path / "anim.usdc", str(rest_path), rest.prim_path, frames,
                                np.arange(10, 15, dtype=float), 30.0, 30.0, rest,
                                inputs={"rest": str(rest_path)}, options={})
    anim = read_animation(out)
    assert_allclose(anim.points, frames, atol=1e-6)
    assert anim.time_codes.tolist() == [10, 11, 12, 13, 14]
    assert anim.time_codes_per_second == 30.0 and anim.meters_per_unit == 0.5
    assert validate(out) == []


def test_outputs_get_ordinary_permissions(target, tmp_path):
    import os
    import stat

    anim = read_animation(target)
    old = os.umask(0o022)
    try:
        layer = OverrideLayer(target, tmp_path / "perm.usda")
        layer.set_points(anim, anim.points)
        out = layer.save()
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o644      # not mkstemp's private 0600


@pytest.mark.parametrize("delta_only", [False, True])
def test_a_streamed_crate_layer_holds_what_the_whole_layer_holds(target, tmp_path, monkeypatch, delta_only):
    """A .usdc output is authored in place at a temporary file and saved every STREAM_BYTES of
    samples (issue 13: writing streamed). Saved after every frame here, it holds the same samples,
    metadata and sublayer as the same layer exported whole, and leaves no temporary file."""
    from usd_retarget.usd import writing

    anim = read_animation(target)
    new = anim.points + np.array([0.0, 0.3, 0.0]) * np.arange(6)[:, None, None]
    saves = []
    flush = writing._Streamed.flush
    monkeypatch.setattr(writing._Streamed, "flush", lambda self: (saves.append(1), flush(self)))
    monkeypatch.setattr(writing, "STREAM_BYTES", 1)                  # a save after every frame

    def write(name):
        with OverrideLayer(target, tmp_path / name, delta_only=delta_only) as layer:
            layer.set_metadata(anim)
            layer.stamp({"target": str(target)}, {"test": True})
            layer.set_points(anim, new)
            return layer.save(), layer

    temporaries = []
    monkeypatch.setattr(writing._Streamed, "flush",
                        lambda self: (saves.append(1), temporaries.append(self.tmp), flush(self)))
    streamed, writer = write("streamed.usdc")
    assert len(saves) >= anim.frame_count                            # it did stream
    assert Sdf.Layer.Find(temporaries[-1]) is None and writer.layer is None   # closed, then renamed
    del writer
    monkeypatch.setattr(writing, "streams", lambda path: False)
    whole, _ = write("whole.usdc")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["streamed.usdc", "target.usda", "whole.usdc"]
    a, b = Sdf.Layer.FindOrOpen(streamed), Sdf.Layer.FindOrOpen(whole)
    assert list(a.subLayerPaths) == list(b.subLayerPaths) == ([] if delta_only else ["target.usda"])
    assert dict(a.customLayerData) == dict(b.customLayerData)
    assert (a.startTimeCode, a.endTimeCode, a.timeCodesPerSecond) == (b.startTimeCode, b.endTimeCode,
                                                                      b.timeCodesPerSecond)
    for name in ("points", "extent"):
        path = Sdf.Path("/Root/Mesh." + name)
        times = a.ListTimeSamplesForPath(path)
        assert times == b.ListTimeSamplesForPath(path) and len(times) == anim.frame_count
        for t in times:
            assert np.array_equal(np.asarray(a.QueryTimeSample(path, t)), np.asarray(b.QueryTimeSample(path, t)))
    if not delta_only:
        assert_allclose(read_animation(streamed).points, new, atol=1e-5)
    assert validate(streamed) == []


def test_a_failed_streamed_write_leaves_nothing(target, tmp_path, monkeypatch):
    from usd_retarget.usd import writing

    monkeypatch.setattr(writing, "STREAM_BYTES", 1)
    anim = read_animation(target)
    with pytest.raises(RuntimeError):
        with OverrideLayer(target, tmp_path / "out.usdc") as layer:
            layer.set_points(anim, anim.points)                      # some samples saved already
            raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["target.usda"]

    def fail(*args, **kwargs):
        raise RuntimeError("boom after the points")

    monkeypatch.setattr(writing, "copy_stage_metadata", fail)
    with pytest.raises(RuntimeError):
        write_animation_stage(tmp_path / "anim.usdc", str(target), anim.prim_path, anim.points,
                              anim.time_codes, 24.0, None, read_rest(target), inputs={}, options={})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["target.usda"]
