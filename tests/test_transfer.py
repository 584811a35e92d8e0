"""Tests for usd_retarget.transfer (deformation transfer) and usd_retarget.preview (contact sheets)."""

from __future__ import annotations

import pathlib
import warnings

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from usd_retarget.errors import MarkerError, TopologyError
from usd_retarget.geometry.mesh import signed_volume, triangle_normals
from usd_retarget.transfer.correspondence import Correspondence, compute_correspondence, correspondence_key
from usd_retarget.transfer.deformation_transfer import transfer_animation
from usd_retarget.transfer.gradients import deformation_gradients

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "stages"


# --------------------------------------------------------------------------- synthetic bars

def bar_mesh(nx: int, nq: int, length: float = 1.0, width: float = 0.2, flip: bool = False):
    """Closed square-section bar along +X from x=0 to x=length, outward triangles.

    Rings of 4*nq perimeter points at nx+1 stations, then two cap centres (start, end).
    flip picks the other quad diagonal. Returns points (V, 3), triangles (T, 3).
    """
    m = 4 * nq
    u = np.arange(m) / nq                       # perimeter parameter in [0, 4)
    side, t = np.floor(u).astype(int), u - np.floor(u)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], float) * width / 2
    yz = corners[side] + (corners[side + 1] - corners[side]) * t[:, None]
    x = np.linspace(0.0, length, nx + 1)
    ring = np.concatenate([np.repeat(x, m)[:, None], np.tile(yz, (nx + 1, 1))], axis=1)
    points = np.concatenate([ring, [[0.0, 0.0, 0.0], [length, 0.0, 0.0]]])
    j, k = np.meshgrid(np.arange(nx), np.arange(m), indexing="ij")
    a, b = j * m + k, j * m + (k + 1) % m
    c, d = b + m, a + m
    quads = (np.stack([a, b, d], -1), np.stack([b, c, d], -1)) if flip else \
        (np.stack([a, b, c], -1), np.stack([a, c, d], -1))
    sides = np.concatenate([q.reshape(-1, 3) for q in quads])
    start, end = len(points) - 2, len(points) - 1
    kk = np.arange(m)
    caps = np.concatenate([np.stack([np.full(m, start), (kk + 1) % m, kk], 1),
                           np.stack([np.full(m, end), nx * m + kk, nx * m + (kk + 1) % m], 1)])
    tri = np.concatenate([sides, caps]).astype(np.int64)
    # orient outward: sides away from the axis, caps along -X / +X
    cen = points[tri].mean(axis=1)
    n = triangle_normals(points, tri)
    axial = np.abs(n[:, 0]) > 0.9
    out = np.where((np.isclose(cen[:, 0], 0.0) & axial)[:, None], [-1, 0, 0],
                   np.where((np.isclose(cen[:, 0], length) & axial)[:, None],
                            [1, 0, 0], np.c_[np.zeros(len(cen)), cen[:, 1:]]))
    bad = np.einsum("ti,ti->t", n, out) < 0
    tri[bad] = tri[bad][:, ::-1]
    assert signed_volume(points, tri) > 0
    return points, tri


def bend(points: np.ndarray, angle: float, length: float) -> np.ndarray:
    """Bend a bar lying along +X about the Z axis toward +Y by `angle` radians over its length."""
    if angle == 0:
        return points.copy()
    radius = length / angle
    theta = points[:, 0] / radius
    r = radius - points[:, 1]
    return np.stack([r * np.sin(theta), radius - r * np.cos(theta), points[:, 2]], axis=1)


def end_angle(points: np.ndarray, triangles: np.ndarray, end_vertex: int) -> float:
    """Direction (degrees, in XY) of the mean normal of the cap fan around end_vertex."""
    fan = np.any(triangles == end_vertex, axis=1)
    n = triangle_normals(points, triangles[fan]).mean(axis=0)
    return float(np.degrees(np.arctan2(n[1], n[0])))


ANGLES = np.radians([0.0, 30.0, 60.0, 90.0])


def test_gradients_of_a_similarity_are_exact():
    pts, tri = bar_mesh(4, 1)
    c, s = np.cos(0.7), np.sin(0.7)
    m = 1.5 * np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    g = deformation_gradients(pts, pts @ m.T + [3, 2, 1], tri)
    assert_allclose(g, np.broadcast_to(m, g.shape), atol=1e-12)


def test_same_topology_bar_bends_the_same_angle():
    src, tri = bar_mesh(20, 2, length=1.0)
    tgt = src * [2.0, 1.0, 1.0]                    # a longer bar, same vertices and faces
    frames = np.stack([bend(src, a, 1.0) for a in ANGLES])
    result = transfer_animation(frames, (src, tri), (tgt, tri))
    assert result.correspondence.method == "identity"
    assert_array_equal(result.correspondence.pairs[:, 0], np.arange(len(tri)))
    end = len(src) - 1
    src_angles = [end_angle(p, tri, end) for p in frames]
    tgt_angles = [end_angle(p, tri, end) for p in result.points]
    assert_allclose(src_angles, np.degrees(ANGLES), atol=1e-6)
    # bends the same way, as far (within 5 %: the bar's thickness is not scaled, so its
    # bending strain and its rotation disagree slightly on the longer bar)
    assert_allclose(tgt_angles, src_angles, rtol=0.05, atol=1e-6)
    assert_allclose(result.points[0], tgt, atol=1e-9)           # rest pose maps to rest pose
    # the longer bar bends with about twice the radius: its tip rises about twice as high
    rise = result.points[-1, end, 1] - result.points[-1, len(src) - 2, 1]
    assert_allclose(rise, 2 * (frames[-1, end, 1] - frames[-1, len(src) - 2, 1]), rtol=0.05)
    assert result.metrics.inverted_fraction.max() == 0
    assert_allclose(result.metrics.residual[0], 0.0, atol=1e-16)


def test_placement_follows_scaled_source_centroid():
    src, tri = bar_mesh(10, 1)
    tgt = src * 1.5 + [0.0, 0.0, 4.0]
    frames = np.stack([bend(src, a, 1.0) for a in ANGLES]) + np.array([0.3, 0.1, -0.2])
    result = transfer_animation(frames, (src, tri), (tgt, tri))
    assert_allclose(result.placement_scale, 1.5)
    expected = tgt.mean(axis=0) + 1.5 * (frames.mean(axis=1) - src.mean(axis=0))
    assert_allclose(result.points.mean(axis=1), expected, atol=1e-12)


def bar_markers(nx_s, nq_s, nx_t, nq_t):
    """Corners at x = 0, 1/2, 1 and both cap centres of two bar triangulations."""
    pairs = []
    for frac in (0.0, 0.5, 1.0):
        for corner in range(4):
            pairs.append([round(frac * nx_s) * 4 * nq_s + corner * nq_s,
                          round(frac * nx_t) * 4 * nq_t + corner * nq_t])
    vs, vt = (nx_s + 1) * 4 * nq_s, (nx_t + 1) * 4 * nq_t
    pairs += [[vs, vt], [vs + 1, vt + 1]]
    return np.array(pairs)


def test_different_triangulations_with_markers():
    src, st = bar_mesh(16, 2)
    tgt, tt = bar_mesh(24, 3, flip=True)
    markers = bar_markers(16, 2, 24, 3)
    frames = np.stack([bend(src, a, 1.0) for a in ANGLES])
    result = transfer_animation(frames, (src, st), (tgt, tt), markers)
    corr = result.correspondence
    assert corr.method == "sumner2004"
    assert np.all(np.bincount(corr.pairs[:, 1], minlength=len(tt)) > 0)   # every target triangle paired
    # the deformed source lies on the target (both are the same box)
    d = corr.deformed_source
    box_distance = np.maximum(np.abs(d[:, 0] - 0.5) - 0.5, np.abs(d[:, 1:]).max(axis=1) - 0.1)
    assert np.max(np.abs(box_distance)) < 0.01
    truth = np.stack([bend(tgt, a, 1.0) for a in ANGLES])
    shape_error = (result.points - result.points.mean(axis=1, keepdims=True)) \
        - (truth - truth.mean(axis=1, keepdims=True))
    rms = np.sqrt(np.mean(np.sum(shape_error ** 2, axis=2), axis=1))
    assert_allclose(rms[0], 0.0, atol=1e-9)
    assert np.all(rms < 0.01)                      # 1 % of the bar length
    end = len(tgt) - 1
    assert_allclose([end_angle(p, tt, end) for p in result.points], np.degrees(ANGLES), atol=2.0)
    assert_allclose(result.metrics.volume_ratio, [signed_volume(p, tt) / signed_volume(tgt, tt)
                                                  for p in truth], rtol=0.01)



def test_a_float32_clip_transfers_as_its_float64_values_do():
    """The reader's float32 clip is widened a frame at a time, never whole (issue 13): the result
    is bit-identical to transferring the same values given as float64."""
    src, st = bar_mesh(16, 2)
    tgt, tt = bar_mesh(24, 3, flip=True)
    markers = bar_markers(16, 2, 24, 3)
    frames = np.stack([bend(src, a, 1.0) for a in ANGLES]).astype(np.float32)
    single = transfer_animation(frames, (src, st), (tgt, tt), markers, frames_per_solve=2)
    double = transfer_animation(frames.astype(np.float64), (src, st), (tgt, tt), markers, frames_per_solve=2)
    assert single.points.dtype == np.float64
    assert np.array_equal(single.points, double.points)
    assert np.array_equal(single.metrics.residual, double.metrics.residual)

def test_bad_input_errors():
    src, st = bar_mesh(8, 1)
    tgt, tt = bar_mesh(12, 1)
    frames = np.stack([src, src])
    with pytest.raises(TopologyError, match="source rest mesh has 38 vertices but the source animation has 30"):
        transfer_animation(frames[:, :30], (src, st), (tgt, tt), bar_markers(8, 1, 12, 1))
    with pytest.raises(MarkerError, match="too few markers: 3"):
        transfer_animation(frames, (src, st), (tgt, tt), bar_markers(8, 1, 12, 1)[:3])
    with pytest.raises(MarkerError, match="too few markers: 0"):
        transfer_animation(frames, (src, st), (tgt, tt))
    with pytest.raises(MarkerError, match="m.json: pair 0 .*out of range"):
        transfer_animation(frames, (src, st), (tgt, tt), [[0, 999]] + bar_markers(8, 1, 12, 1).tolist(),
                           markers_path="m.json")


def test_correspondence_save_load_cache_and_key(tmp_path):
    src, st = bar_mesh(8, 1)
    tgt, tt = bar_mesh(12, 1, flip=True)
    markers = bar_markers(8, 1, 12, 1)
    with pytest.warns(UserWarning, match="unknown option.*bogus"):
        corr = compute_correspondence(src, st, tgt, tt, markers, bogus=1)
    path = corr.save(tmp_path / "c.npz")
    again = Correspondence.load(path)
    assert_array_equal(again.pairs, corr.pairs)
    assert again.key == corr.key and again.options == corr.options
    assert_allclose(again.deformed_source, corr.deformed_source)
    opts = corr.options
    assert correspondence_key(src, st, tgt, tt, markers[::-1], opts) == corr.key   # order-free
    assert correspondence_key(src, st, tgt, tt, markers[:-1], opts) != corr.key
    assert correspondence_key(src, st, tgt, tt, markers, {**opts, "identity_weight": 0.1}) != corr.key
    assert correspondence_key(src + 1e-9, st, tgt, tt, markers, opts) != corr.key

    cache = tmp_path / "cache.npz"
    frames = np.stack([bend(src, 0.5, 1.0)])
    first = transfer_animation(frames, (src, st), (tgt, tt), markers, cache=cache)
    assert cache.exists() and not first.correspondence_reused
    second = transfer_animation(frames, (src, st), (tgt, tt), markers, cache=cache)
    assert second.correspondence_reused and second.timings.correspondence == 0.0
    assert_allclose(second.points, first.points)
    with pytest.warns(UserWarning, match="key mismatch"):
        third = transfer_animation(frames, (src, st), (tgt, tt), markers, cache=cache,
                                   identity_weight=0.01)
    assert not third.correspondence_reused
    assert list(tmp_path.glob(".*tmp*")) == []


def test_progress_callback_and_irregular_mesh_warning():
    src, st = bar_mesh(6, 1)
    open_tri = st[:-1]                             # one hole in the target
    calls = []
    with pytest.warns(UserWarning, match=r"target rest mesh: 3 boundary edge"):
        result = transfer_animation(np.stack([src, bend(src, 0.3, 1.0)]), (src, st), (src, open_tri),
                                    bar_markers(6, 1, 6, 1),
                                    progress=lambda stage, done, total: calls.append((stage, done, total)))
    assert result.points.shape == (2, len(src), 3)
    assert ("frames", 2, 2) in calls
    assert any(stage == "correspondence" for stage, _, _ in calls)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bars = transfer_animation(src[None], (src, st), (src, open_tri), bar_markers(6, 1, 6, 1),
                                  progress=True)               # tqdm bars on stderr
    assert_allclose(bars.points[0], src, atol=1e-9)


def test_contact_sheet_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    from usd_retarget.viz.preview import contact_sheet, view_axes
    src, tri = bar_mesh(10, 1)
    frames = np.stack([bend(src, a, 1.0) for a in ANGLES])
    assert view_axes(frames, "Y") == (0, 1, 2)
    path = contact_sheet(frames, tri, frames * 2, tri, tmp_path / "sheet.png", frames=[0, 3])
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sheet.png"]
    with pytest.raises(ValueError, match="frames"):
        contact_sheet(frames, tri, frames, tri, tmp_path / "x.png", frames=[7])


# --------------------------------------------------------------------------- real data

@pytest.fixture(scope="module")
def horse_camel():
    if not SHARED.is_dir():
        pytest.skip("../shared/stages is absent")
    from usd_retarget.transfer.markers import load_marker_json
    from usd_retarget.usd.reading import read_animation, read_rest
    anim = read_animation(SHARED / "horse_gallop.usdc")
    horse = read_rest(SHARED / "horse_reference.usdc")
    camel = read_rest(SHARED / "camel_reference.usdc")
    markers = load_marker_json(SHARED / "horse_camel_markers.json")
    frames = np.concatenate([horse.points[None], anim.points[[0, 8, 16]]])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = transfer_animation(frames, horse, camel, markers)
    return result, horse, camel, [str(w.message) for w in caught]


def test_horse_to_camel(horse_camel):
    result, horse, camel, messages = horse_camel
    assert result.points.shape == (4, 21887, 3)
    # messy meshes transfer, with their irregularities reported
    assert any("26 non-manifold edge" in m and "camel_reference" in m for m in messages)
    assert any("5 boundary edge" in m for m in messages)
    assert any("horse_reference" in m and "boundary edge" in m for m in messages)
    corr = result.correspondence
    assert np.all(np.bincount(corr.pairs[:, 1], minlength=camel.topology.triangle_count) > 0)
    assert camel.topology.triangle_count <= len(corr) <= 2 * camel.topology.triangle_count
    assert corr.stats["closest_rms_distance"][-1] < 0.01   # the deformed horse lies on the camel
    assert corr.stats["target_triangles_fallback"] < 0.05 * camel.topology.triangle_count
    # the horse rest pose gives the camel rest pose
    assert_allclose(result.points[0], camel.points, atol=1e-8)
    m = result.metrics
    assert m.inverted_fraction[0] == 0 and m.residual[0] < 1e-12
    assert np.all(m.inverted_fraction < 1e-3)          # a few dozen of 43814 at most (armpit, groin)
    assert_allclose(m.volume_ratio, 1.0, atol=0.03)
    assert np.all(m.max_edge_ratio < 10.0) and np.all(m.min_edge_ratio > 0.05)
    # the camel keeps its size and stays upright
    heights = np.ptp(result.points[:, :, 1], axis=1)
    assert_allclose(heights, np.ptp(camel.points[:, 1]), rtol=0.15)
