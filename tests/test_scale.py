"""Production scale (issue 13): the blocked and subsampled code paths give the unblocked answers."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.testing import assert_allclose

from conftest import hinged_boxes
from usd_retarget.geometry import com, deformation
from usd_retarget.geometry.mesh import Topology, tetra_moments, unique_edges
from usd_retarget.geometry.rigid import vertex_labels_from_triangles
from usd_retarget.segmentation.segment import motion_frames, segment
from usd_retarget.usd.writing import stored_precision


def _tiled_hinge(cycle=12, repeats=4):
    pts, counts, idx, truth = hinged_boxes(frames=cycle)
    topo = Topology.from_faces(counts, idx, pts.shape[1])
    return np.concatenate([pts] * repeats), topo, truth


def test_motion_frames_takes_every_distinct_pose_before_a_repeat():
    pts, topo, _ = _tiled_hinge(cycle=12, repeats=4)                  # 48 frames, 12 distinct poses
    chosen = motion_frames(pts, topo, 12)
    assert chosen[0] == 0 and np.all(np.diff(chosen) > 0)
    assert sorted(set(chosen % 12)) == list(range(12))                   # each pose once
    small, big = hinged_boxes(frames=12, angle=0.2)[0], hinged_boxes(frames=12, angle=0.5)[0]
    clip = np.stack([small[0], small[3], big[3], small[3]])              # rest, bends of 0.2, 0.5, 0.2
    assert motion_frames(clip, topo, 2).tolist() == [0, 2]               # the peak after the reference
    assert np.array_equal(motion_frames(pts, topo, 12), chosen)          # deterministic


def test_subsampled_segmentation_matches_the_whole_clip_and_reports_every_frame():
    pts, topo, truth = _tiled_hinge(cycle=12, repeats=4)
    whole = segment(pts, topo, 2, frames=None)
    part = segment(pts, topo, 2, frames=12)
    assert part.frames_used.size == 12 and whole.frames_used.size == 0
    assert np.array_equal(part.face_labels, whole.face_labels)
    assert np.array_equal(part.face_labels == part.face_labels[0], truth == truth[0])
    # the residuals are measured on all 48 frames, not the 12 seen: equal to the whole clip's
    assert_allclose(part.rigid_residual, whole.rigid_residual, rtol=1e-9, atol=1e-15)
    assert_allclose(part.segment_residuals, whole.segment_residuals, rtol=1e-9, atol=1e-15)
    noisy = pts + 1e-3 * np.random.default_rng(0).normal(size=pts.shape)  # every frame differs now
    part = segment(noisy, topo, 2, frames=12)
    whole = segment(noisy, topo, 2, frames=None)
    assert np.array_equal(part.face_labels, whole.face_labels)
    assert_allclose(part.rigid_residual, whole.rigid_residual, rtol=1e-9)


def _sphere_clip(frames=9, seed=0):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.create_sphere(radius=0.5, subdiv=3)
    rest = ms.current_mesh().vertex_matrix()
    tri = ms.current_mesh().face_matrix().astype(np.int64)
    rng = np.random.default_rng(seed)
    pts = rest[None] * (1.0 + 0.2 * rng.random((frames, 1, 3))) + rng.normal(size=(frames, 1, 3))
    return pts + 0.01 * rng.normal(size=pts.shape), tri


@pytest.mark.parametrize("block", [1, 500, 10**9])
def test_body_moments_every_block_size_against_tetrahedra(block):
    pts, tri = _sphere_clip()
    vol, centre = com.body_moments(pts.astype(np.float32), tri, block_elements=block)
    for f in range(len(pts)):
        v, centroid = tetra_moments(pts[f].astype(np.float32).astype(np.float64), tri)
        assert_allclose(vol[f], abs(v.sum()), rtol=1e-10)
        assert_allclose(centre[f], (v[:, None] * centroid).sum(axis=0) / v.sum(), atol=1e-10)


def test_smooth_solver_basis_is_the_kkt_solution_per_frame():
    pts, tri = _sphere_clip(frames=5)
    v = pts.shape[1]
    labels = (pts[0, :, 0] > np.median(pts[0, :, 0])).astype(np.int64) + 2 * (pts[0, :, 1] > np.median(pts[0, :, 1]))
    solver = deformation.SmoothSolver(pts, tri, labels, 4)
    disp = np.random.default_rng(3).normal(size=(5, 4, 3))
    got = solver.solve(disp)
    # the system written out and solved frame by frame, coordinate by coordinate
    edges, _ = unique_edges(tri)
    length = np.linalg.norm(pts[:, edges[:, 0]] - pts[:, edges[:, 1]], axis=-1).min(axis=0)
    w = np.median(length) / np.maximum(length, 1e-3 * np.median(length))
    adj = sp.coo_matrix((np.r_[w, w], (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])),
                        shape=(v, v)).tocsr()
    lap = sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
    counts = np.bincount(labels, minlength=4)
    rows = sp.csr_matrix((1.0 / counts[labels], (labels, np.arange(v))), shape=(4, v))
    kkt = sp.bmat([[lap, rows.T], [rows, None]]).tocsc()
    for f in range(5):
        for c in range(3):
            want = spla.spsolve(kkt, np.r_[np.zeros(v), disp[f, :, c]])[:v]
            assert_allclose(got[f, :, c], want, atol=1e-9)
    assert_allclose(rows @ got[2], disp[2], atol=1e-9)                  # every segment mean moves as asked


@pytest.mark.parametrize("method", ["smooth", "blend"])
def test_deform_to_coms_in_frame_blocks_and_in_float32(method):
    """Any block of frames gives the same deformed clip, and a float32 clip gets the float64
    answer rounded once (so a float32 run writes what a float64 run would)."""
    pts, tri = _sphere_clip(frames=7)
    labels = (pts[0, :, 0] > np.median(pts[0, :, 0])).astype(np.int64)
    tri_lab = labels[tri].max(axis=1)
    masses = np.array([2.0, 3.0])
    closed = tri

    def measure(p):
        c = com.carried_segment_coms(p, cubes)
        return type("M", (), {"com": c, "body_com": com.body_moments(p, closed)[1]})

    from usd_retarget.geometry.mass import segment_masses
    mass = segment_masses(pts[0], Topology.from_faces(np.full(len(tri), 3), tri.ravel(), pts.shape[1]), tri_lab,
                          voxel_size=0.1)
    cubes = com.carried_cubes(mass, pts[0], labels)
    goal = measure(pts).com + np.random.default_rng(5).normal(scale=0.01, size=(7, 2, 3))
    runs = {}
    for name, clip, block in (("whole", pts, 1 << 30), ("blocks", pts, 2 * 3 * pts.shape[1]),
                              ("float32", pts.astype(np.float32), 3 * pts.shape[1])):
        runs[name] = deformation.deform_to_coms(clip, tri, labels, 2, goal, masses, measure,
                                                lambda p: com.body_moments(p, closed)[1], method=method,
                                                block_elements=block).points
    assert runs["whole"].dtype == np.float64 and runs["float32"].dtype == np.float32
    scale = np.abs(pts).max()
    assert np.abs(runs["whole"] - runs["blocks"]).max() <= 1e-13 * scale       # summation order only
    assert np.abs(runs["float32"] - runs["whole"]).max() <= 2e-7 * scale
    assert np.abs(runs["float32"] - runs["whole"]).max() > 0                # it did round


@pytest.mark.parametrize("block", [1, 1000, 1 << 22])
def test_edge_change_figures_are_numpys_max_and_percentile(block):
    pts, tri = _sphere_clip(frames=11)
    other = pts + 0.02 * np.random.default_rng(5).normal(size=pts.shape)
    other[4] = pts[4]                                                     # a frame without change
    change = deformation.edge_length_changes(pts, other, tri)
    largest, p99 = deformation.edge_change_figures(pts, other.astype(np.float32), tri, block=block)
    change32 = deformation.edge_length_changes(pts, other.astype(np.float32).astype(np.float64), tri)
    assert largest == pytest.approx(change32.max(), rel=1e-12)
    assert p99 == pytest.approx(np.percentile(change32, 99), rel=1e-12)
    assert p99 == pytest.approx(np.percentile(change, 99), rel=1e-4)


def test_stored_precision_in_blocks_and_in_place():
    pts, _ = _sphere_clip(frames=6)
    want = (pts / 0.01).astype(np.float32).astype(np.float64) * 0.01
    assert np.array_equal(stored_precision(pts, 0.01, block=1), want)
    same = pts.copy()
    assert stored_precision(same, 0.01, out=same) is same and np.array_equal(same, want)


def test_carried_segment_coms_do_not_depend_on_the_frame_block(monkeypatch):
    from usd_retarget.geometry.mass import segment_masses

    pts, tri = _sphere_clip(frames=7)
    tri_lab = (pts[0][tri].mean(axis=1)[:, 0] > pts[0, :, 0].mean()).astype(np.int64)
    topo = Topology.from_triangles(tri, pts.shape[1])
    model = segment_masses(pts[0], topo, tri_lab, segment_count=2)
    cubes = com.carried_cubes(model, pts[0], vertex_labels_from_triangles(tri, tri_lab, pts.shape[1]))
    whole = com.carried_segment_coms(pts, cubes)
    monkeypatch.setattr(com, "BLOCK_ELEMENTS", 1)                        # one frame a block
    assert_allclose(com.carried_segment_coms(pts, cubes), whole, atol=1e-12)
    assert_allclose(whole[0], model.coms, atol=1e-9)                      # the mass step's COMs at frame 0


def test_the_stage_bar_shows_after_a_second_and_never_on_a_quick_error(capsys, monkeypatch):
    import time

    from usd_retarget.pipeline import stages
    from usd_retarget.pipeline.stages import Timer

    monkeypatch.setattr(stages, "_terminal", lambda: True)                  # as on a terminal
    timer = Timer(True, ("read", "segment"), "run")
    with timer("read"):
        time.sleep(1.6)
    with timer("segment"):
        pass
    timer.close()
    err = capsys.readouterr().err
    assert "run: " in err and "stages" in err and "read" in err
    timer = Timer(True, ("read",), "run")
    with pytest.raises(ValueError):
        with timer("read"):
            raise ValueError("bad input")
    assert capsys.readouterr().err == ""                                   # the error's line stays alone
    assert Timer(False, ("read",))._bar is None
    monkeypatch.setattr(stages, "_terminal", lambda: False)                 # a log: no bar, no escape codes
    assert Timer(True, ("read",))._bar is None


def test_float32_clips_give_the_float64_run_exactly(tmp_path, monkeypatch):
    """The reader keeps stored float32 clips as float32. Every measure widens a block at a time, so
    `run` (ground, travel, deformation, figures) writes the same points as from float64 clips."""
    import functools

    from conftest import SAMPLES, horse_variant
    from usd_retarget import pipeline
    from usd_retarget.usd import reading

    base = reading.read_animation(SAMPLES / "quadruped_gallop.usdc")
    assert base.points.dtype == np.float32
    source = horse_variant(tmp_path / "source.usdc", base, prim="/Source/Mesh")
    target = horse_variant(tmp_path / "target.usdc", base, prim="/Target/Mesh", scale=1.5, roll=6,
                           travel=(0.0, 0.0, 3.0))
    runs = {}
    for name, dtype in (("float32", None), ("float64", np.float64)):
        monkeypatch.setattr(reading, "read_animation", functools.partial(reading.read_animation, dtype=dtype)
                            if dtype else reading.read_animation)
        out = tmp_path / f"{name}.usdc"
        runs[name] = (pipeline.retarget(str(source), str(target), str(out), progress=False).report,
                      reading.read_animation(out, dtype=np.float64).points)
        monkeypatch.undo()
    (r32, p32), (r64, p64) = runs["float32"], runs["float64"]
    assert r32["objective"]["success"] and r32["ground"]
    assert np.array_equal(p32, p64)
    for key in ("momentum", "deformation", "ground", "segments", "mass", "constraints", "motion", "travel"):
        assert r32[key] == r64[key], key


def test_block_edge_lengths_are_numpys_norm_exactly():
    """The blocked edge lengths (one temporary a block) are np.linalg.norm's values to the bit,
    for float64 and float32 frames, so the smooth solver's stiffness and the edge figures are
    unchanged by the blocking."""
    pts, tri = _sphere_clip(frames=5)
    edges, _ = deformation.unique_edges(tri)
    for p in (pts, pts.astype(np.float32)):
        ref = np.linalg.norm(p[:, edges[:, 0]].astype(np.float64) - p[:, edges[:, 1]], axis=-1)
        assert np.array_equal(deformation._block_lengths(p, edges), ref)
    whole = np.linalg.norm(pts[:, edges[:, 0]] - pts[:, edges[:, 1]], axis=-1).min(axis=0)
    assert np.array_equal(deformation.shortest_lengths(pts, edges, block=7), whole)
