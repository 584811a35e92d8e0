"""Pipeline: segment, analyze and run write valid layers over their inputs, on synthetic and sample stages."""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import pytest
from numpy.testing import assert_allclose
from pxr import Sdf, Usd, UsdGeom, Vt

from conftest import SAMPLES, hinged_boxes, write_mesh_stage
from usd_retarget import pipeline
from usd_retarget.usd import schema
from usd_retarget.cli import main
from usd_retarget.usd.reading import read_animation, read_subset_family
from usd_retarget.usd.writing import validate


def _digest(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


@pytest.fixture
def hinge_stage(tmp_path):
    pts, counts, idx, truth = hinged_boxes(frames=12)
    return write_mesh_stage(tmp_path / "hinge.usda", pts, counts, idx), truth


def test_segment_writes_partition_over_the_stage(hinge_stage, tmp_path):
    path, truth = hinge_stage
    before = _digest(path)
    out = tmp_path / "seg.usda"
    assert main(["segment", str(path), "-o", str(out), "--report", str(tmp_path / "r.json"), "--quiet"]) == 0
    assert _digest(path) == before
    names, labels = read_subset_family(out, "/Root/Mesh", schema.SEGMENT_FAMILY)
    assert len(names) == 2
    # the split runs at the hinge: faces away from it are in their half's segment
    near = np.flatnonzero(truth == 0)[:-6]  # all but the last ring of faces before the hinge
    assert len(set(labels[near])) == 1 and labels[-1] != labels[near[0]]
    assert np.mean(labels == labels[-1]) == pytest.approx(np.mean(truth == 1), abs=0.15)
    stage = Usd.Stage.Open(str(out))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Mesh"))
    colors = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("displayColor")
    assert colors.GetInterpolation() == UsdGeom.Tokens.uniform and len(colors.ComputeFlattened()) == len(truth)
    assert colors.IsIndexed() and len(colors.Get()) == 2                  # a colour per segment, indexed per face
    assert np.array_equal(np.asarray(colors.GetIndices()), labels)
    sub = stage.GetPrimAtPath(f"/Root/Mesh/{names[0]}")
    assert sub.HasAPI(schema.SEGMENT_API)
    assert [str(t) for t in sub.GetRelationship(schema.ADJACENT_SEGMENTS).GetTargets()] == [f"/Root/Mesh/{names[1]}"]
    assert validate(out) == []
    report = json.load(open(tmp_path / "r.json"))
    assert report["segments"]["count"] == 2 and report["segments"]["rigid_fit_residual"] < 0.01


def _authored_family(indices_a, indices_b):
    def extra(stage, mesh):
        for name, idx in (("front", indices_a), ("back", indices_b)):
            sub = UsdGeom.Subset.Define(stage, mesh.GetPath().AppendChild(name))
            sub.CreateElementTypeAttr("face")
            sub.CreateFamilyNameAttr(schema.SEGMENT_FAMILY)
            sub.CreateIndicesAttr(Vt.IntArray(list(map(int, idx))))
        UsdGeom.Subset.SetFamilyType(mesh, schema.SEGMENT_FAMILY, UsdGeom.Tokens.partition)
    return extra


def test_authored_family_is_used_as_given(tmp_path):
    pts, counts, idx, truth = hinged_boxes()
    # a deliberately different (but valid) user partition: faces 0..3 vs the rest
    path = write_mesh_stage(tmp_path / "a.usda", pts, counts, idx,
                            extra=_authored_family(range(4), range(4, len(truth))))
    out = tmp_path / "o.usda"
    assert main(["segment", str(path), "-o", str(out), "--quiet"]) == 0
    names, labels = read_subset_family(out, "/Root/Mesh", schema.SEGMENT_FAMILY)
    assert names == ["front", "back"] and labels.tolist() == [0] * 4 + [1] * (len(truth) - 4)
    out2 = tmp_path / "o2.usda"
    assert main(["segment", str(path), "-o", str(out2), "--resegment", "--quiet"]) == 0
    names2, labels2 = read_subset_family(out2, "/Root/Mesh", schema.SEGMENT_FAMILY)
    assert labels2[0] != labels2[-1]
    # the old subsets are deactivated, so the family stays a partition
    assert validate(out2) == []


def test_invalid_authored_family_exit_2(tmp_path, capsys):
    pts, counts, idx, _ = hinged_boxes()
    path = write_mesh_stage(tmp_path / "bad.usda", pts, counts, idx,
                            extra=_authored_family(range(5), range(4, 34)))  # face 4 twice
    out = tmp_path / "o.usda"
    assert main(["segment", str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "not a valid partition" in err and "bad.usda" in err and err.count("\n") == 1
    assert not out.exists()


def test_segment_bad_requests_exit_2(hinge_stage, tmp_path, capsys):
    path, _ = hinge_stage
    out = tmp_path / "o.usda"
    assert main(["segment", str(path), "-o", str(out), "--segments", "50"]) == 2
    assert "only 34 faces" in capsys.readouterr().err and not out.exists()
    static = np.broadcast_to(hinged_boxes()[0][:1], (6, 36, 3))
    spath = write_mesh_stage(tmp_path / "still.usda", static, *hinged_boxes()[1:3])
    assert main(["segment", str(spath), "-o", str(out)]) == 2
    assert "does not deform" in capsys.readouterr().err and not out.exists()


def test_existing_output_needs_force(hinge_stage, tmp_path, capsys):
    path, _ = hinge_stage
    out = tmp_path / "o.usda"
    out.write_text("#usda 1.0\n")
    assert main(["segment", str(path), "-o", str(out)]) == 2
    assert "--force" in capsys.readouterr().err and out.read_text() == "#usda 1.0\n"
    assert main(["segment", str(path), "-o", str(out), "--force", "--quiet"]) == 0
    assert main(["segment", str(path), "-o", str(path), "--force"]) == 2  # never over an input


def test_analyze_sample_stage(quadruped, tmp_path):
    out = tmp_path / "an.usda"
    res = pipeline.analyze_stage(str(quadruped), str(out), k=12)
    mass = res.report["mass"]
    seg_masses = [s["mass"] for s in mass["segments"].values()]
    assert abs(sum(seg_masses) - mass["total_mass"]) <= 1e-9 * mass["total_mass"]
    assert abs(mass["voxel_volume_error"]) < 0.01
    assert mass["periodic"] is True
    stage = Usd.Stage.Open(str(out))
    body = stage.GetPrimAtPath("/Quadruped/Mesh")
    assert body.GetAttribute(schema.TOTAL_MASS).Get() == pytest.approx(mass["total_mass"])
    assert body.GetAttribute("physics:mass").Get() == pytest.approx(mass["total_mass"], rel=1e-6)
    com = body.GetAttribute(schema.COM)
    assert len(com.GetTimeSamples()) == 48
    curves = [p for p in stage.Traverse() if p.IsA(UsdGeom.BasisCurves)]
    assert len(curves) == 13  # one per segment plus the body
    c = UsdGeom.BasisCurves(curves[0])
    assert all(UsdGeom.Imageable(p).ComputePurpose() == UsdGeom.Tokens.guide for p in curves)   # a visual aid
    assert c.GetBasisAttr().Get() == "bspline" and c.GetTypeAttr().Get() == "cubic"
    assert c.GetWrapAttr().Get() == "periodic"
    sphere = [p for p in stage.Traverse() if p.IsA(UsdGeom.Sphere)][0]
    assert UsdGeom.Xformable(sphere).TransformMightBeTimeVarying()
    assert validate(out) == []


def test_analyze_com_option_writes_the_rule_it_names(quadruped, tmp_path, capsys):
    """`analyze --com`: the default body COM is the solid's; --com rigid is the rigid model's."""
    from usd_retarget.geometry.com import body_moments

    anim = read_animation(quadruped)
    _, solid = body_moments(anim.points_m, anim.topology.triangles)
    bodies = {}
    for rule in ("carried", "rigid"):
        out = tmp_path / f"{rule}.usda"
        report = tmp_path / f"{rule}.json"
        assert main(["analyze", str(quadruped), "-o", str(out), "--segments", "12", "--com", rule,
                     "--report", str(report), "--quiet"]) == 0
        assert json.loads(report.read_text())["mass"]["com_method"] == rule
        stage = Usd.Stage.Open(str(out))
        attr = stage.GetPrimAtPath("/Quadruped/Mesh").GetAttribute(schema.COM)
        bodies[rule] = np.array([attr.Get(t) for t in anim.time_codes]) * anim.meters_per_unit
    height = float(np.ptp(anim.points_m[0][:, anim.up_index]))
    assert np.abs(bodies["carried"] - solid).max() <= 1e-6 * height     # float32 storage
    assert np.abs(bodies["rigid"] - solid).max() > 1e-4 * height        # the rigid model is not the solid


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory, quadruped):
    """The demo's run on the sample stages: transfer onto the camel rest mesh, then optimise."""
    folder = tmp_path_factory.mktemp("run")
    rest, markers = SAMPLES / "camel_rest.usdc", SAMPLES / "quadruped_camel_markers.json"
    digests = {p: _digest(p) for p in (quadruped, rest, markers)}
    out = folder / "camel.usda"
    result = pipeline.retarget(str(quadruped), None, str(out), target_rest=str(rest),
                               source_rest=str(SAMPLES / "quadruped_rest.usdc"), markers=str(markers),
                               progress=False, plots=str(folder / "plots"))
    return result, out, digests


@pytest.mark.xdist_group("sample_run")
def test_run_writes_the_plots(sample_run):
    """The run's plots: with the target's ground its contact timeline, and the flight height only
    when the ground has flight frames. The sample camel gallops with a foot down at every frame
    (ground.flight_frames 0), so it has a contact timeline and no flight height (it would be the
    COM curves with no flight to compare against free fall)."""
    result, out, _ = sample_run
    plots = result.report["plots"]
    assert result.report["ground"]["flight_frames"] == 0
    assert set(plots) == {"total_momentum", "segment_momentum_error", "com_trajectories", "overlay", "motion",
                          "contact_timeline"}
    folder = os.path.dirname(plots["motion"])
    assert sorted(os.listdir(folder)) == sorted(f"{name}.png" for name in plots)
    for path in plots.values():
        with open(path, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.xdist_group("sample_run")
def test_run_improves_momentum_within_constraints(sample_run):
    result, out, _ = sample_run
    r = result.report
    assert r["objective"]["success"] and r["objective"]["final"] < r["objective"]["initial"]
    assert r["momentum"]["after"]["total_rms"] <= 0.5 * r["momentum"]["before"]["total_rms"]
    assert r["constraints"]["max_length_violation"] <= 1e-2
    assert r["constraints"]["max_speed_violation"] <= 1e-2
    assert np.isfinite(result.points).all()
    assert r["deformation"]["max_edge_change"] < 0.10
    # the paper's observation: the heavier, larger camel moves its COMs more slowly than initially
    assert r["motion"]["optimised_target"]["mean_com_speed"] < r["motion"]["initial_target"]["mean_com_speed"]


@pytest.mark.xdist_group("sample_run")
def test_run_layer_composes_over_target_and_leaves_inputs(sample_run):
    result, out, digests = sample_run
    for path, digest in digests.items():
        assert _digest(path) == digest
    target = out.with_suffix(".target.usdc")
    target_digest = _digest(target)
    composed = read_animation(out)
    assert_allclose(composed.points, result.points, atol=1e-4)
    layer = Sdf.Layer.FindOrOpen(str(out))
    assert list(layer.subLayerPaths) == [target.name]
    assert layer.customLayerData["objective"]["success"] is True
    stage = Usd.Stage.Open(str(out))
    body = stage.GetPrimAtPath(composed.prim_path)
    src_body = body.GetRelationship(schema.SOURCE_BODY).GetTargets()[0]
    assert stage.GetPrimAtPath(src_body).IsA(UsdGeom.Mesh)
    names, _ = read_subset_family(out, composed.prim_path, schema.SEGMENT_FAMILY)
    for name in names:
        sub = stage.GetPrimAtPath(f"{composed.prim_path}/{name}")
        src = sub.GetRelationship(schema.SOURCE_SEGMENT).GetTargets()
        assert len(src) == 1 and stage.GetPrimAtPath(src[0]).HasAPI(schema.SEGMENT_API)
        assert len(sub.GetAttribute(schema.INITIAL_COM).GetTimeSamples()) == 48
        assert len(sub.GetAttribute(schema.COM).GetTimeSamples()) == 48
    assert validate(out) == []
    assert _digest(target) == target_digest


@pytest.mark.xdist_group("sample_run")
def test_run_segment_match_follows_the_bones(sample_run):
    """Each target segment is matched to the source segment of the same ground-truth bone."""
    result, out, _ = sample_run
    src_truth = read_subset_family(SAMPLES / "quadruped_gallop.usdc", "/Quadruped/Mesh", "groundTruthParts")
    tgt_truth = read_subset_family(out.with_suffix(".target.usdc"), "/Camel/Mesh", "groundTruthParts")

    def bone_of(seg, truth):
        names, labels = truth
        return [names[np.bincount(labels[seg.face_labels == k]).argmax()] for k in range(seg.count)]

    src_bones = bone_of(result.source.segmentation, src_truth)
    tgt_bones = bone_of(result.initial.segmentation, tgt_truth)
    matched = [src_bones[j] for j in result.match.target_to_source]
    assert np.mean([a == b for a, b in zip(tgt_bones, matched)]) >= 0.9


@pytest.mark.xdist_group("sample_run")
def test_unconverged_run_writes_nothing(tmp_path, quadruped, sample_run):
    result, out, _ = sample_run
    target = out.with_suffix(".target.usdc")
    dest = tmp_path / "x.usda"
    stop = pipeline.RetargetOptions(solver={"max_iter": 1})
    r = pipeline.retarget(str(quadruped), str(target), str(dest), stop)
    assert r.report["objective"]["success"] is False and r.output is None and not dest.exists()
    r2 = pipeline.retarget(str(quadruped), str(target), str(dest), stop.replace(allow_unconverged=True))
    assert r2.output and dest.exists()
    assert Sdf.Layer.FindOrOpen(str(dest)).customLayerData["objective"]["success"] is False


def test_unconverged_shortcut_leaves_no_transfer_behind(tmp_path, quadruped):
    dest = tmp_path / "x.usda"
    r = pipeline.retarget(str(quadruped), None, str(dest), target_rest=str(SAMPLES / "camel_rest.usdc"),
                          markers=str(SAMPLES / "quadruped_camel_markers.json"), progress=False,
                          options=pipeline.RetargetOptions(solver={"max_iter": 1}))
    assert r.output is None
    assert not dest.exists() and not dest.with_suffix(".target.usdc").exists()


@pytest.mark.xdist_group("sample_run")
def test_mapping_file_overrides_match_and_weights(tmp_path, quadruped, sample_run):
    result, out, _ = sample_run
    tgt, src = result.initial.segmentation.names, result.source.segmentation.names
    mapping = tmp_path / "map.json"
    mapping.write_text(json.dumps({tgt[1]: src[0], tgt[2]: {"source": src[3], "weight": 0.5}}))
    r = pipeline.retarget(str(quadruped), str(out.with_suffix(".target.usdc")), str(tmp_path / "m.usda"),
                          pipeline.RetargetOptions(mapping=str(mapping)))
    assert r.report["segments"]["match"][tgt[1]] == src[0]
    assert r.report["segments"]["match"][tgt[2]] == src[3]
    assert r.report["mass"]["weights"][tgt[2]] == 0.5
    share = result.initial.mass.masses[0] / result.initial.mass.total_mass
    assert r.report["mass"]["weights"][tgt[0]] == pytest.approx(share)     # the others keep the default
    stage = Usd.Stage.Open(str(tmp_path / "m.usda"))
    sub = stage.GetPrimAtPath(f"{result.initial.animation.prim_path}/{tgt[2]}")
    assert sub.GetAttribute(schema.WEIGHT).Get() == 0.5
    assert str(sub.GetRelationship(schema.SOURCE_SEGMENT).GetTargets()[0]).endswith(src[3])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"nope": src[0]}))
    assert main(["run", str(quadruped), str(out.with_suffix(".target.usdc")), "-o", str(tmp_path / "b.usda"),
                 "--mapping", str(bad), "--quiet"]) == 2
    assert not (tmp_path / "b.usda").exists()


def test_analyze_honours_stage_units(tmp_path):
    """A bar modelled in centimetres on a stage measured in grams: kg and m/s in our attributes,
    the stage's own units in physics:mass and physics:density."""
    from pxr import UsdPhysics

    pts, counts, idx, _ = hinged_boxes(frames=12)

    def grams(stage, mesh):
        UsdPhysics.SetStageKilogramsPerUnit(stage, 0.001)

    path = write_mesh_stage(tmp_path / "cm.usda", pts * 100.0, counts, idx, meters_per_unit=0.01, extra=grams)
    res = pipeline.analyze_stage(str(path), str(tmp_path / "an.usda"), k=2)
    mass = res.report["mass"]
    assert mass["exact_volume"] == pytest.approx(0.5, rel=1e-6)           # 2 m x 0.5 m x 0.5 m
    assert mass["total_mass"] == pytest.approx(500.0, rel=0.01)            # kg at 1000 kg/m^3
    stage = Usd.Stage.Open(str(tmp_path / "an.usda"))
    body = stage.GetPrimAtPath("/Root/Mesh")
    assert body.GetAttribute(schema.TOTAL_MASS).Get() == pytest.approx(mass["total_mass"])
    assert body.GetAttribute("physics:mass").Get() == pytest.approx(mass["total_mass"] * 1000.0, rel=1e-6)
    assert body.GetAttribute("physics:density").Get() == pytest.approx(1000.0 * 0.01 ** 3 / 0.001, rel=1e-6)
    assert UsdPhysics.GetStageKilogramsPerUnit(stage) == pytest.approx(0.001)
    # COM positions stay in stage units (cm), velocities are m/s
    com = np.array(body.GetAttribute(schema.COM).Get(1))
    assert 40.0 < com[0] < 160.0
    speed = np.linalg.norm(np.array([body.GetAttribute(schema.COM_VELOCITY).Get(t) for t in range(1, 13)]), axis=1)
    assert speed.max() < 5.0


def _rule_holds(before: dict, after: dict) -> bool:
    """The physical-truth rule on the outside measure (tests/physics_check.py)."""
    b, a, scale = before["error_rms"], after["error_rms"], before["source_rms"]
    return a <= 0.5 * b if b > 0.05 * scale else a <= b + 0.01 * scale


@pytest.mark.xdist_group("sample_run")
def test_samples_rule_on_the_written_mesh(sample_run):
    """Measured on the files by the outside path: the demo's error at least halves (≤ 0.5×)."""
    from physics_check import momentum_error

    result, out, _ = sample_run
    before = momentum_error(str(SAMPLES / "quadruped_gallop.usdc"), str(out.with_suffix(".target.usdc")), True)
    after = momentum_error(str(SAMPLES / "quadruped_gallop.usdc"), str(out), True)
    assert after["error_rms"] <= 0.5 * before["error_rms"] and _rule_holds(before, after)
    r = result.report
    assert r["momentum"]["agreement"]["agree"]
    assert r["deformation"]["body_com_error_relative_to_height"] <= 1e-3
    assert r["deformation"]["segment_com_error_relative_to_height"] <= 5e-3
    assert r["segments"]["pairing"].startswith("carried")
    assert max(r["segments"]["pair_distance"].values()) <= 0.2



@pytest.mark.xdist_group("sample_run")
def test_samples_outside_ground_figures(sample_run):
    """The run's ground.outside block (every vertex near the initial target's ground) has finite
    figures for the initial and the written mesh, and the same figures measured on the files
    (physics_check, the ground re-found on the initial file) agree where they depend only on that
    ground's height and belt."""
    import math

    from physics_check import outside_figures_of_files

    result, out, _ = sample_run
    g = result.report["ground"]
    o = g["outside"]
    assert o["tolerance_m"] > 0 and o["ground"]["height_m"] == pytest.approx(g["height"])
    assert o["ground"]["belt_velocity_m_s"] == pytest.approx(g["belt_velocity"])
    for which in ("initial", "after"):
        f = o[which]
        assert f["slide_pairs"] > 0 and f["stance_frames"] == g["contact_frames"]
        assert f["flight_frames"] == g["flight_frames"]
        for key in ("slide_p50_mm", "slide_p90_mm", "penetration_p95_mm", "stance_float_p95_mm"):
            assert math.isfinite(f[key]) and f[key] >= 0.0, (which, key)
        assert f["support_inside"] is None or 0.0 <= f["support_inside"] <= 1.0
        if g["flight_frames"]:
            assert math.isfinite(f["flight_residual_max_g"])
    files = outside_figures_of_files(str(out.with_suffix(".target.usdc")), str(out))
    assert files["ground"]["height_m"] == pytest.approx(g["height"], abs=1e-5)
    for which in ("initial", "after"):
        for key in ("slide_p50_mm", "slide_p90_mm", "penetration_p95_mm"):
            assert files[which][key] == pytest.approx(o[which][key], rel=0.02, abs=0.05), (which, key)


def test_horse_to_camel_end_to_end(tmp_path, shared_stages):
    """The paper's case on Sumner's data: transfer the gallop onto the camel, then optimise; the
    physical-truth rule holds on the written mesh by the outside measure."""
    from physics_check import momentum_error

    inputs = [shared_stages / n for n in ("horse_gallop.usdc", "camel_reference.usdc", "horse_reference.usdc",
                                          "horse_camel_markers.json")]
    digests = {p: _digest(p) for p in inputs}
    out = tmp_path / "camel.usda"
    res = pipeline.retarget(str(inputs[0]), None, str(out), target_rest=str(inputs[1]),
                            source_rest=str(inputs[2]), markers=str(inputs[3]), progress=False,
                            options=pipeline.RetargetOptions(segments=14))
    r = res.report
    assert r["objective"]["success"] and r["objective"]["final"] < r["objective"]["initial"]
    # the transfer is placed by one constant offset, so the camel starts within 4 % of the goal's
    # RMS: the rule asks no more than 1 % worse by the report's measure (it is 0.44 -> 0.53: the
    # ballistic term's free fall costs that on the spline; outside, below, it is 0.41 -> 0.26)
    m = r["momentum"]
    assert m["before"]["total_relative"] <= 0.05
    assert m["after"]["total_relative"] <= m["before"]["total_relative"] + 0.01
    assert m["after"]["segment_rms"] < m["before"]["segment_rms"]
    assert m["agreement"]["agree"]
    assert max(r["constraints"][k] for k in ("max_length_violation", "max_offset_violation")) <= 1e-3
    assert r["constraints"]["max_speed_violation"] <= 1e-2
    assert np.isfinite(res.points).all() and res.points.shape == (48, 21887, 3)
    assert r["deformation"]["max_edge_change"] <= 0.06           # issue 10: horse -> camel within 6 %
    assert r["deformation"]["body_com_error_relative_to_height"] <= 1e-3
    assert r["deformation"]["segment_com_error_relative_to_height"] <= 5e-3
    # every segment pair lies in the same place on both bodies
    assert r["segments"]["pairing"].startswith("carried")
    assert max(r["segments"]["pair_distance"].values()) <= 0.2
    assert all(_digest(p) == d for p, d in digests.items())
    target = out.with_suffix(".target.usdc")
    before_digest = _digest(target)
    assert_allclose(read_animation(out).points, res.points, atol=1e-4)
    assert validate(out) == []
    assert _digest(target) == before_digest
    before = momentum_error(str(inputs[0]), str(target), True)
    after = momentum_error(str(inputs[0]), str(out), True)
    assert after["error_rms"] <= before["error_rms"]                # never less physical than the input
    assert _rule_holds(before, after)


def test_horse_onto_scaled_rolled_copy_rule(tmp_path, shared_stages):
    """A pair with a real mismatch: the horse onto a 1.5x copy of itself rolled by 6 frames.
    The same faces: segments are carried by identity; the error at least halves on the mesh."""
    from conftest import write_mesh_stage
    from physics_check import momentum_error

    anim = read_animation(shared_stages / "horse_gallop.usdc")
    tri = anim.topology.triangles
    target = write_mesh_stage(tmp_path / "variant.usdc", np.roll(anim.points * 1.5, 6, axis=0),
                              np.full(len(tri), 3), tri.reshape(-1), times=anim.time_codes,
                              prim="/Variant/Mesh")
    out = tmp_path / "variant_physics.usda"
    res = pipeline.retarget(str(shared_stages / "horse_gallop.usdc"), str(target), str(out), progress=False)
    r = res.report
    assert r["objective"]["success"] and r["segments"]["pairing"] == "carried (same faces)"
    before = momentum_error(str(shared_stages / "horse_gallop.usdc"), str(target), True)
    after = momentum_error(str(shared_stages / "horse_gallop.usdc"), str(out), True)
    assert after["error_rms"] <= 0.5 * before["error_rms"]
    assert r["momentum"]["agreement"]["agree"]


def test_plot_of_a_clip_with_flight(tmp_path):
    """contact_timeline and flight_height on a clip with a flight phase (the sample camel has none):
    both write a PNG; the timeline's legend names the flight and its frame count."""
    pytest.importorskip("matplotlib")
    from usd_retarget.viz import plots

    t = np.arange(24, dtype=np.float64)
    contact = np.zeros((24, 3), dtype=bool)
    contact[:8, 0] = contact[16:, 1] = True          # segment "c" never touches the ground
    flight = ~contact.any(axis=1)
    seconds = t / 24.0
    com = np.zeros((24, 3))
    com[:, 1] = 1.0 + 0.05 * np.sin(np.pi * seconds)
    for path in (plots.contact_timeline(t, contact, ["a", "b", "c"], flight, str(tmp_path / "timeline.png")),
                 plots.flight_height(seconds, com, com + 0.01, flight, 1, str(tmp_path / "flight.png"))):
        with open(path, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
