"""Tests of the sample stages: regenerated copies match the committed ones, and they are what
the later stages assume (closed manifold meshes, a looping 48-frame gallop, ground truth, markers)."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from pxr import Usd, UsdGeom, UsdPhysics

from usd_retarget.usd import reading, schema, writing
from usd_retarget.geometry.mesh import boundary_and_nonmanifold_edges, signed_volume
from usd_retarget.geometry.rigid import rigid_fit_residual

SAMPLES = pathlib.Path(__file__).resolve().parents[1] / "sample_stages"
ANIMATED = {"quadruped_gallop.usdc": "/Quadruped/Mesh", "camel_gallop.usdc": "/Camel/Mesh"}
REST = {"quadruped_rest.usdc": "/Quadruped/Mesh", "camel_rest.usdc": "/Camel/Mesh"}
WALK = {"quadruped_walk.usdc": "/Quadruped/Mesh"}
STAGES = {**ANIMATED, **REST, **WALK}
MARKERS = "quadruped_camel_markers.json"


from usd_retarget import samples as generate  # noqa: E402  (the generator sample_stages/generate.py runs)


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    out = tmp_path_factory.mktemp("sample_stages")
    built = generate.generate(out)
    return out, built


def _points_by_time(path: pathlib.Path, prim: str) -> dict:
    stage = Usd.Stage.Open(str(path))
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr()
    times = attr.GetTimeSamples()
    if not times:
        return {"default": np.asarray(attr.Get())}
    return {t: np.asarray(attr.Get(t)) for t in times}


# ------------------------------------------------------------------ determinism

@pytest.mark.parametrize("name", sorted(STAGES))
def test_regenerated_stage_matches_committed(regenerated, name):
    out, _ = regenerated
    prim = STAGES[name]
    new, old = _points_by_time(out / name, prim), _points_by_time(SAMPLES / name, prim)
    assert new.keys() == old.keys()
    for t in new:
        assert_allclose(new[t], old[t], rtol=0, atol=1e-6, err_msg=f"{name} points at {t}")
    new_stage, old_stage = Usd.Stage.Open(str(out / name)), Usd.Stage.Open(str(SAMPLES / name))
    new_mesh, old_mesh = (UsdGeom.Mesh(s.GetPrimAtPath(prim)) for s in (new_stage, old_stage))
    for get in ("GetFaceVertexCountsAttr", "GetFaceVertexIndicesAttr"):
        assert_array_equal(np.asarray(getattr(new_mesh, get)().Get()),
                           np.asarray(getattr(old_mesh, get)().Get()), err_msg=f"{name} {get}")
    for family in (schema.GROUND_TRUTH_FAMILY,):
        assert reading.read_subset_family(new_stage, prim, family)[0] == \
            reading.read_subset_family(old_stage, prim, family)[0]
        assert_array_equal(reading.read_subset_family(new_stage, prim, family)[1],
                           reading.read_subset_family(old_stage, prim, family)[1])


def test_regenerated_markers_match_committed(regenerated):
    out, _ = regenerated
    new = json.loads((out / MARKERS).read_text())
    old = json.loads((SAMPLES / MARKERS).read_text())
    assert new == old


# ------------------------------------------------------------------ geometry

@pytest.mark.parametrize("name", sorted(REST))
def test_rest_mesh_is_closed_manifold_outward(name):
    rest = reading.read_rest(SAMPLES / name)
    boundary, nonmanifold = boundary_and_nonmanifold_edges(rest.triangles)
    assert len(boundary) == 0 and len(nonmanifold) == 0
    assert signed_volume(rest.points, rest.triangles) > 0
    # genus 0: Euler characteristic 2
    edges = len(rest.triangles) * 3 // 2
    assert rest.vertex_count - edges + len(rest.triangles) == 2
    # no degenerate triangles
    p = rest.points[rest.triangles]
    area = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1) / 2
    assert area.min() > 1e-6


@pytest.mark.parametrize("name", sorted(ANIMATED))
def test_animation_keeps_volume_and_rest_topology(name):
    anim = reading.read_animation(SAMPLES / name)
    rest = reading.read_rest(SAMPLES / name.replace("_gallop", "_rest"))
    assert anim.topology.same_as(rest.topology)
    volume = signed_volume(anim.points, anim.triangles)
    rest_volume = signed_volume(rest.points, rest.triangles)
    assert_allclose(volume / rest_volume, 1.0, atol=0.02)  # skinning nearly keeps the volume


def test_meshes_differ_and_proportions_differ():
    quad, camel = (reading.read_rest(SAMPLES / n) for n in ("quadruped_rest.usdc", "camel_rest.usdc"))
    assert quad.vertex_count != camel.vertex_count
    assert 2000 <= quad.vertex_count <= 4000 and 2000 <= camel.vertex_count <= 4000
    size = quad.points.max(axis=0) - quad.points.min(axis=0)
    assert 1.3 < size[2] < 1.7                        # about 1.5 m long, along Z
    for rest in (quad, camel):
        assert abs(rest.points[:, 1].min()) < 0.01   # feet on the ground
    # heavier body: the camel encloses far more volume
    assert signed_volume(camel.points, camel.triangles) > 2 * signed_volume(quad.points, quad.triangles)
    # longer legs and neck relative to the body, measured on the ground-truth parts
    def part_extent(rest, prim, parts):
        names, labels = reading.read_subset_family(rest.stage_path, prim, schema.GROUND_TRUTH_FAMILY)
        tri = rest.triangles[np.isin(labels[rest.topology.triangle_face], [names.index(p) for p in parts])]
        pts = rest.points[np.unique(tri)]
        return np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))
    ratio = {}
    for key, rest, prim in (("quad", quad, "/Quadruped/Mesh"), ("camel", camel, "/Camel/Mesh")):
        body = part_extent(rest, prim, ["body"])
        ratio[key] = (part_extent(rest, prim, ["leg_front_left_upper", "leg_front_left_lower"]) / body,
                      part_extent(rest, prim, ["neck"]) / body)
    assert ratio["camel"][0] > 1.15 * ratio["quad"][0]
    assert ratio["camel"][1] > 1.15 * ratio["quad"][1]


def test_head_points_to_plus_z():
    rest = reading.read_rest(SAMPLES / "quadruped_rest.usdc")
    names, labels = reading.read_subset_family(rest.stage_path, rest.prim_path, schema.GROUND_TRUTH_FAMILY)
    centroid = {n: rest.points[np.unique(rest.triangles[labels == i])].mean(axis=0)
                for i, n in enumerate(names)}
    assert centroid["head"][2] > centroid["body"][2] > centroid["tail"][2]
    assert centroid["head"][1] > centroid["body"][1] > centroid["leg_front_left_lower"][1]
    assert centroid["leg_front_left_lower"][0] > 0 > centroid["leg_front_right_lower"][0]  # left is +X


# ------------------------------------------------------------------ time and units

@pytest.mark.parametrize("name", sorted(STAGES))
def test_stage_metadata(name):
    stage = Usd.Stage.Open(str(SAMPLES / name))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdPhysics.GetStageKilogramsPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 24.0 and stage.GetFramesPerSecond() == 24.0
    assert str(stage.GetDefaultPrim().GetPath()) == STAGES[name].rsplit("/", 1)[0]
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(STAGES[name]))
    assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
    assert mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.rightHanded
    assert mesh.GetPointsAttr().GetTypeName() == "point3f[]"
    data = stage.GetRootLayer().customLayerData
    assert {"generator", "generatorVersion", "seed", "description"} <= set(data)
    assert writing.validate(stage) == []
    if name in ANIMATED or name in WALK:
        assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1.0, 48.0)
        assert mesh.GetExtentAttr().GetNumTimeSamples() == 48
        extent = np.asarray(mesh.GetExtentAttr().Get(10))
        points = np.asarray(mesh.GetPointsAttr().Get(10))
        assert_allclose(extent, [points.min(axis=0), points.max(axis=0)])
    else:
        assert mesh.GetPointsAttr().GetNumTimeSamples() == 0


@pytest.mark.parametrize("name", sorted(ANIMATED))
def test_gallop_has_48_frames_and_loops(name):
    anim = reading.read_animation(SAMPLES / name)
    assert anim.frame_count == 48
    assert_array_equal(anim.time_codes, np.arange(1, 49))
    assert_allclose(anim.seconds, (np.arange(1, 49)) / 24.0)
    step = np.linalg.norm(np.diff(anim.points, axis=0), axis=2).mean(axis=1)   # (47,)
    wrap = np.linalg.norm(anim.points[0] - anim.points[-1], axis=1).mean()
    median = np.median(step)
    assert 0.5 * median < wrap < 2.0 * median
    assert step.min() > 0.2 * median          # it never stands still
    # two identical strides: frame t + 24 equals frame t
    assert_allclose(anim.points[24:], anim.points[:24], atol=1e-5)
    # the body bobs and surges, so the centroid moves
    centroid = anim.points.mean(axis=1)
    assert np.ptp(centroid[:, 1]) > 0.005 and np.ptp(centroid[:, 2]) > 0.01
    assert np.ptp(anim.points[:, :, 0], axis=0).max() > 0.02   # some sideways sway, not planar
    # feet stay near the ground
    lowest = anim.points[:, :, 1].min(axis=1)
    assert np.all(np.abs(lowest) < 0.02)


def test_the_walk_travels_on_planted_feet():
    """The known-contact clip: measured outside (every vertex within 2 % of the body height of its
    ground, tests/physics_check.py) its feet do not slide (p90 ≤ 2 mm per frame, where the gallop's
    slide 50 mm or more: the measure sees a slide), nor sink or float; it travels at the
    generator's speed; its mesh is the quadruped's rest mesh; the foot tips are where the IK put
    them, still through each stance."""
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    from physics_check import outside_figures_of_files
    from usd_retarget.samples import TIME_CODES, quadruped
    from usd_retarget.samples.walk import SPEED, foot_targets, walk_matrices

    path = str(SAMPLES / "quadruped_walk.usdc")
    walk = outside_figures_of_files(path, path)["after"]
    assert walk["slide_p90_mm"] <= 2.0 and walk["penetration_p95_mm"] <= 0.5
    assert walk["stance_float_p95_mm"] <= 1.0 and walk["flight_frames"] == 0
    gallop = str(SAMPLES / "quadruped_gallop.usdc")
    assert outside_figures_of_files(gallop, gallop)["after"]["slide_p90_mm"] >= 50.0
    anim = reading.read_animation(path)
    assert anim.topology.same_as(reading.read_rest(SAMPLES / "quadruped_rest.usdc").topology)
    centroid = anim.points.mean(axis=1)
    speed = (centroid[-1, 2] - centroid[0, 2]) / (anim.seconds[-1] - anim.seconds[0])
    assert speed == pytest.approx(SPEED, rel=0.02)
    character = quadruped()
    world = walk_matrices(character, TIME_CODES)
    for leg, (target, stance) in foot_targets(character, TIME_CODES).items():
        bone = generate.BONE_INDEX[f"leg_{leg}_lower"]
        tip = next(c for c in character.capsules if c.bone == f"leg_{leg}_lower").b
        got = (world[:, bone] @ np.append(tip, 1.0))[:, :3]
        assert_allclose(got, target, atol=1e-12)
        still = stance[1:] & stance[:-1]
        assert np.abs(np.diff(got, axis=0)[still]).max() <= 1e-12 and stance.mean() == pytest.approx(0.625)


def test_gait_is_periodic_beyond_the_last_frame():
    """Frame 49 (not stored) would equal frame 1: the 48 -> 1 wrap is an ordinary step."""
    character = generate.quadruped()
    m = generate.bone_matrices(character, np.array([1.0, 25.0, 49.0]))
    assert_allclose(m[1], m[0], atol=1e-12)
    assert_allclose(m[2], m[0], atol=1e-12)


# ------------------------------------------------------------------ ground truth

@pytest.mark.parametrize("name", sorted(STAGES))
def test_ground_truth_is_a_partition_of_near_rigid_parts(name):
    stage = Usd.Stage.Open(str(SAMPLES / name))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(STAGES[name]))
    ok, why = UsdGeom.Subset.ValidateFamily(mesh, UsdGeom.Tokens.face, schema.GROUND_TRUTH_FAMILY)
    assert ok, why
    assert UsdGeom.Subset.GetFamilyType(mesh, schema.GROUND_TRUTH_FAMILY) == UsdGeom.Tokens.partition
    names, labels = reading.read_subset_family(stage, STAGES[name], schema.GROUND_TRUTH_FAMILY)
    assert sorted(names) == sorted(generate.BONES)
    counts = np.bincount(labels, minlength=len(names))
    assert counts.min() >= 50
    if name in ANIMATED:
        anim = reading.read_animation(stage)
        # each part moves almost rigidly: far below what any segmentation of horse_gallop reaches
        residual = rigid_fit_residual(anim.points, anim.triangles, labels[anim.topology.triangle_face])
        assert residual < 0.002


# ------------------------------------------------------------------ markers

def test_markers_in_range_and_json_matches_stages():
    quad = reading.read_markers(SAMPLES / "quadruped_rest.usdc")
    camel = reading.read_markers(SAMPLES / "camel_rest.usdc")
    assert quad is not None and camel is not None
    (q_names, q_idx), (c_names, c_idx) = quad, camel
    assert q_names == c_names and len(set(q_names)) == len(q_names)
    assert 30 <= len(q_names) <= 60
    n_q = reading.read_rest(SAMPLES / "quadruped_rest.usdc").vertex_count
    n_c = reading.read_rest(SAMPLES / "camel_rest.usdc").vertex_count
    assert q_idx.min() >= 0 and q_idx.max() < n_q and len(set(q_idx.tolist())) == len(q_idx)
    assert c_idx.min() >= 0 and c_idx.max() < n_c and len(set(c_idx.tolist())) == len(c_idx)
    data = json.loads((SAMPLES / MARKERS).read_text())
    assert isinstance(data["description"], str)
    assert_array_equal(np.asarray(data["pairs"]), np.stack([q_idx, c_idx], axis=1))
    assert data["names"] == q_names
    # the animated stages carry the same markers as the rest stages
    for anim, rest in (("quadruped_gallop.usdc", "quadruped_rest.usdc"),
                       ("camel_gallop.usdc", "camel_rest.usdc")):
        a, r = reading.read_markers(SAMPLES / anim), reading.read_markers(SAMPLES / rest)
        assert a[0] == r[0]
        assert_array_equal(a[1], r[1])


def test_markers_sit_at_corresponding_places():
    """Paired markers lie on the same side, and extremities at the extremes, on both meshes."""
    quad = reading.read_rest(SAMPLES / "quadruped_rest.usdc")
    camel = reading.read_rest(SAMPLES / "camel_rest.usdc")
    data = json.loads((SAMPLES / MARKERS).read_text())
    names, pairs = data["names"], np.asarray(data["pairs"])
    for i, name in enumerate(names):
        q, c = quad.points[pairs[i, 0]], camel.points[pairs[i, 1]]
        if name.endswith("_left"):
            assert q[0] > 0.02 and c[0] > 0.02, name
        if name.endswith("_right"):
            assert q[0] < -0.02 and c[0] < -0.02, name
        if name.startswith("leg_"):
            sign = 1.0 if "_left_" in name else -1.0
            assert sign * q[0] > 0 and sign * c[0] > 0, name     # on its own side's leg
            if name.endswith("_outer"):
                assert sign * q[0] > 0.12 and sign * c[0] > 0.16, name
            if name.endswith("_inner"):
                assert sign * q[0] < 0.07 and sign * c[0] < 0.10, name
    nose = names.index("nose")
    assert quad.points[pairs[nose, 0], 2] == pytest.approx(quad.points[:, 2].max(), abs=0.02)
    assert camel.points[pairs[nose, 1], 2] == pytest.approx(camel.points[:, 2].max(), abs=0.02)
    for sole in (n for n in names if n.endswith("_sole")):
        j = names.index(sole)
        assert quad.points[pairs[j, 0], 1] < 0.02 and camel.points[pairs[j, 1], 1] < 0.02


# ------------------------------------------------------------------ building blocks

def test_marching_tetrahedra_sphere_known_volume():
    h, r = 0.05, 0.4
    axis = np.arange(-0.6, 0.6 + h / 2, h)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    field = np.sqrt(x * x + y * y + z * z) - r
    vertices, triangles = generate.marching_tetrahedra(field, np.full(3, axis[0]), h)
    boundary, nonmanifold = boundary_and_nonmanifold_edges(triangles)
    assert len(boundary) == 0 and len(nonmanifold) == 0
    assert_allclose(np.linalg.norm(vertices, axis=1), r, atol=h * h / r)  # on the sphere
    assert_allclose(signed_volume(vertices, triangles), 4 / 3 * np.pi * r ** 3, rtol=0.02)


def test_skin_weights_rigid_away_from_joints():
    character = generate.quadruped()
    mid = np.array([[0.0, 0.79 + 0.175, 0.0],      # on the back
                    [0.095 + 0.05, 0.52, 0.33]])   # outside of the front-left upper leg
    w = generate.skin_weights(mid, character)
    assert_allclose(w.sum(axis=1), 1.0)
    assert w[0, generate.BONE_INDEX["body"]] > 0.999
    assert w[1, generate.BONE_INDEX["leg_front_left_upper"]] > 0.999


def test_demo_runs_without_a_checkout(tmp_path, monkeypatch):
    """After a plain `pip install` there is no sample_stages/ folder: the demo generates the
    samples once into the cache (the same bytes as the checked-in ones) and runs on them."""
    from usd_retarget.cli import demo_cmd, main

    monkeypatch.setenv("USD_RETARGET_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(demo_cmd, "_checkouts", lambda: [tmp_path / "no_checkout"])
    monkeypatch.chdir(tmp_path)
    folder = demo_cmd.default_samples()
    assert folder.parent == tmp_path / "cache"
    for name in (*ANIMATED, *REST, MARKERS):
        assert (folder / name).read_bytes() == (SAMPLES / name).read_bytes()
    stamp = (folder / "quadruped_gallop.usdc").stat().st_mtime_ns
    assert demo_cmd.default_samples() == folder                    # made once
    assert (folder / "quadruped_gallop.usdc").stat().st_mtime_ns == stamp
    assert main(["demo", "-o", str(tmp_path / "out"), "--no-plots", "--quiet"]) == 0
    assert (tmp_path / "out" / "camel_retargeted.usdc").exists()


def test_plots_without_matplotlib_fail_before_any_work_and_the_demo_skips_them(tmp_path, monkeypatch, capsys):
    from usd_retarget.cli import main
    from usd_retarget.pipeline import stages

    monkeypatch.setattr(stages, "plotting_available", lambda: False)
    out = tmp_path / "run.usda"
    assert main(["run", str(SAMPLES / "quadruped_gallop.usdc"), str(SAMPLES / "camel_gallop.usdc"), "-o", str(out),
                 "--plots", str(tmp_path / "plots"), "--quiet"]) == 2
    assert "matplotlib" in capsys.readouterr().err and list(tmp_path.iterdir()) == []
    assert main(["demo", "-o", str(tmp_path / "demo"), "--force"]) == 0
    assert "plots skipped" in capsys.readouterr().err
    assert (tmp_path / "demo" / "camel_retargeted.usdc").exists() and not (tmp_path / "demo" / "plots").exists()


def test_regenerated_rig_matches_committed(regenerated):
    """The UsdSkel sample: regenerated and committed copies skin to the same points, and the
    rig skins to its own point cache."""
    out, _ = regenerated
    new, old = (reading.read_animation(folder / "quadruped_skinned.usdc") for folder in (out, SAMPLES))
    assert new.rig == old.rig and new.rig.joints == 12
    assert_allclose(new.points, old.points, rtol=0, atol=1e-6)
    cache = reading.read_animation(SAMPLES / "quadruped_gallop.usdc")
    assert_allclose(old.points, cache.points, rtol=0, atol=1e-5)


def test_demo_from_another_folder_after_a_non_editable_install(tmp_path):
    """`pip install` (not editable) into a bare folder, then `usd-retarget demo` from an unrelated
    folder: the package alone (its data, no checkout) makes the samples and runs on them."""
    import os
    import shutil
    import subprocess
    import sys

    repo = SAMPLES.parent
    source = tmp_path / "src"          # a copy, so the build leaves nothing in the checkout
    shutil.copytree(repo / "usd_retarget", source / "usd_retarget",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(repo / name, source / name)
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site),
                    str(source)], check=True, capture_output=True, timeout=600)
    assert not (site / "sample_stages").exists()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "USD_RETARGET_CACHE": str(tmp_path / "cache")}
    where = subprocess.run([sys.executable, "-c", "import usd_retarget; print(usd_retarget.__file__)"],
                           cwd=elsewhere, env=env, capture_output=True, text=True, check=True)
    assert where.stdout.strip().startswith(str(site))
    run = subprocess.run([sys.executable, "-m", "usd_retarget.cli", "demo", "--no-plots", "--quiet"],
                         cwd=elsewhere, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert (elsewhere / "demo_output" / "camel_retargeted.usdc").exists()
    made = tmp_path / "cache" / "samples-1.0"
    for name in generate.FILES:
        assert (made / name).read_bytes() == (SAMPLES / name).read_bytes(), name
