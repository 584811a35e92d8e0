"""Tests of usd_retarget.mass: exact closed-surface measures and voxel segment masses with known answers."""

from __future__ import annotations

import pathlib
import warnings

import numpy as np
import pytest
from numpy.testing import assert_allclose

from usd_retarget.geometry import mass
from usd_retarget.errors import TopologyError
from usd_retarget.geometry.mesh import Topology

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "stages"
SAMPLES = pathlib.Path(__file__).resolve().parents[1] / "sample_stages"


# ------------------------------------------------------------------ synthetic bodies

def lattice_body(cells: np.ndarray, unit: float, origin=(0.0, 0.0, 0.0)):
    """Closed, outward triangle surface of a union of lattice cubes.

    cells: (nx, ny, nz) int array, 0 = empty, k > 0 = cube of segment k - 1.
    Returns points (V, 3), triangles (T, 3), triangle labels (T,) (label of the filled cube).
    """
    cells = np.asarray(cells)
    pad = np.pad(cells, 1)
    quads, labels = [], []
    corner = {  # outward quads of the face of a cube at +/- axis, counter-clockwise seen from outside
        (0, 1): [(1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)],
        (0, -1): [(0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)],
        (1, 1): [(0, 1, 0), (0, 1, 1), (1, 1, 1), (1, 1, 0)],
        (1, -1): [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)],
        (2, 1): [(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)],
        (2, -1): [(0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)],
    }
    for (axis, sign), corners in corner.items():
        nb = np.roll(pad, -sign, axis=axis)
        face = (pad > 0) & (nb == 0)
        idx = np.argwhere(face) - 1                                    # cube index
        quads.append(idx[:, None, :] + np.asarray(corners)[None])      # (n, 4, 3) lattice corners
        labels.append(pad[face] - 1)
    q = np.concatenate(quads)
    lab = np.concatenate(labels)
    keys, inv = np.unique(q.reshape(-1, 3), axis=0, return_inverse=True)
    qi = inv.reshape(-1, 4)
    tri = np.concatenate([qi[:, [0, 1, 2]], qi[:, [0, 2, 3]]])
    return np.asarray(origin) + unit * keys.astype(float), tri, np.concatenate([lab, lab])


def uv_sphere(radius=0.5, subdiv=5):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.create_sphere(radius=radius, subdiv=subdiv)
    m = ms.current_mesh()
    return np.asarray(m.vertex_matrix(), float), np.asarray(m.face_matrix(), np.int64)


def rotation(axis, angle):
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


def box_inertia(m, a, b, c):
    return m / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])


# ------------------------------------------------------------------ exact reference

def test_polyhedron_box_exact():
    p, tri, _ = lattice_body(np.ones((1, 2, 3), int), 1.0, origin=(1.0, -2.0, 0.5))
    r = rotation([1, 2, 3], 0.7)
    vol, com, inertia = mass.polyhedron_mass_properties(p @ r.T, tri)
    assert_allclose(vol, 6.0, rtol=1e-12)
    assert_allclose(com, r @ np.array([1.5, -1.0, 2.0]), atol=1e-12)
    assert_allclose(inertia, r @ box_inertia(6.0, 1, 2, 3) @ r.T, atol=1e-11)


def test_exact_matches_pymeshlab_and_sphere():
    p, tri = uv_sphere(0.5, 4)
    ex = mass.exact_mass_properties(p + [0.1, 0.2, 0.3], tri)
    assert ex.closed and not ex.holes_closed and ex.boundary_edges == 0 and ex.added_triangles == 0
    assert_allclose(ex.volume, ex.pymeshlab_volume, rtol=1e-9)
    assert_allclose(ex.volume, 4 / 3 * np.pi * 0.5 ** 3, rtol=5e-3)          # polyhedral sphere
    assert_allclose(ex.center_of_mass, [0.1, 0.2, 0.3], atol=1e-9)
    i_sphere = 0.4 * ex.volume * 0.25                                        # (2/5) m r²
    assert_allclose(np.diag(ex.inertia), i_sphere, rtol=1e-2)
    assert_allclose(ex.inertia - np.diag(np.diag(ex.inertia)), 0.0, atol=1e-9)


def test_open_surface_holes_closed_for_volume_only():
    p, tri, _ = lattice_body(np.ones((2, 2, 2), int), 0.5)
    keep = np.ones(len(tri), bool)
    keep[[0, len(tri) // 2]] = False                        # remove one square face: a hole
    p0 = p.copy()
    ex = mass.exact_mass_properties(p, tri[keep])
    assert ex.boundary_edges == 4 and ex.holes == 1 and not ex.closed
    assert ex.holes_closed and ex.added_triangles >= 2
    assert_allclose(ex.volume, 1.0, rtol=1e-12)
    assert_allclose(p, p0)                                  # input untouched
    assert_allclose(ex.closed_points[: len(p)], p)


# ------------------------------------------------------------------ voxel masses

def test_voxel_volume_converges_cube_and_sphere():
    cube, ctri, _ = lattice_body(np.ones((1, 1, 1), int), 0.3)
    r = rotation([1, 1, 0.3], 0.5)                          # not aligned with the grid
    shapes = {"cube": (cube @ r.T, ctri), "sphere": uv_sphere(0.2, 5)}
    for name, (p, tri) in shapes.items():
        labels = np.zeros(len(tri), int)
        ex = mass.exact_mass_properties(p, tri)
        errors = [abs(mass.segment_masses(p, tri, labels, voxel_size=h, exact=ex).volume_error)
                  for h in (0.06, 0.03, 0.012, 0.006)]
        assert errors[-1] < 0.005, (name, errors)
        assert errors[-1] < errors[0] and errors[-1] < errors[1], (name, errors)
        model = mass.segment_masses(p, tri, labels, exact=ex)             # default size
        assert abs(model.volume_error) < 0.01, (name, model.volume_error)
        assert_allclose(model.body_com, ex.center_of_mass, atol=model.voxel_size * 0.5)
        assert_allclose(model.total_mass, 1000.0 * model.voxel_volume, rtol=1e-12)


def two_box():
    """A 0.6 x 0.2 x 0.2 m bar cut at x = 0.4: a 0.4 m box (segment 0) and a 0.2 m cube (segment 1).

    Every point inside is nearest to a side face over its own x (or an end cap of its own box),
    so the nearest-face rule cuts exactly at x = 0.4.
    """
    cells = np.zeros((6, 2, 2), int)
    cells[:4] = 1
    cells[4:] = 2
    return lattice_body(cells, 0.1)


def test_two_box_known_masses_coms_inertia():
    p, tri, lab = two_box()
    model = mass.segment_masses(p, Topology.from_triangles(tri, len(p)), lab, voxel_size=0.025,
                                density=500.0)
    assert_allclose(model.exact_volume, 0.016 + 0.008, rtol=1e-12)
    assert_allclose(model.masses, [8.0, 4.0], rtol=1e-9)
    assert_allclose(model.volumes, [0.016, 0.008], rtol=1e-9)
    assert model.voxel_counts.tolist() == [1024, 512]
    assert_allclose(model.coms, [[0.2, 0.1, 0.1], [0.5, 0.1, 0.1]], atol=1e-12)
    assert_allclose(model.inertia[0], box_inertia(8.0, 0.4, 0.2, 0.2), rtol=1e-9, atol=1e-12)
    assert_allclose(model.inertia[1], box_inertia(4.0, 0.2, 0.2, 0.2), rtol=1e-9, atol=1e-12)
    assert_allclose(model.principal_moments[0], np.sort(np.diag(box_inertia(8.0, .4, .2, .2))), rtol=1e-9)
    assert_allclose(model.body_com, [(8 * 0.2 + 4 * 0.5) / 12, 0.1, 0.1], atol=1e-12)
    assert_allclose(model.body_inertia, box_inertia(12.0, 0.6, 0.2, 0.2), rtol=1e-9, atol=1e-12)
    assert_allclose(model.total_mass, 12.0, rtol=1e-12)
    assert abs(model.volume_error) < 1e-12
    # the principal axes diagonalise the tensor
    a = model.principal_axes[0]
    assert_allclose(a.T @ model.inertia[0] @ a, np.diag(model.principal_moments[0]), atol=1e-12)
    assert_allclose(np.linalg.det(model.principal_axes), 1.0)
    assert_allclose(np.abs(a[:, 0]), [1.0, 0.0, 0.0], atol=1e-9)         # long axis: least moment
    # PCA boxes of the segments
    assert_allclose(np.sort(model.box_extents[0]), [0.2, 0.2, 0.4], atol=1e-12)
    # a total mass fixes the density
    m2 = mass.segment_masses(p, tri, lab, voxel_size=0.025, total_mass=30.0)
    assert_allclose(m2.density, 30.0 / 0.024, rtol=1e-9)
    assert_allclose(m2.masses, [20.0, 10.0], rtol=1e-9)


def test_two_box_oriented_grids_agree():
    p, tri, lab = two_box()
    r = rotation([0.2, 1.0, 0.5], 0.9)
    pr = p @ r.T
    a = mass.segment_masses(pr, tri, lab, voxel_size=0.01, method="voxel")
    b = mass.segment_masses(pr, tri, lab, voxel_size=0.01, method="voxel_obb")
    for model in (a, b):
        assert_allclose(model.masses, [16.0, 8.0], rtol=0.03)
        assert_allclose(model.coms, [r @ [0.2, 0.1, 0.1], r @ [0.5, 0.1, 0.1]], atol=0.005)
        assert_allclose(model.masses.sum(), model.total_mass, rtol=1e-12)


def test_voxelize_watertight_on_exact_ties():
    # lattice unit 1.5 h: cube centres' columns pass exactly through inner vertices and edges
    p, tri, _ = lattice_body(np.ones((2, 2, 2), int), 0.15)
    for r in (np.eye(3), rotation([0, 0, 1], np.pi / 2)):
        model = mass.segment_masses(p @ r.T, tri, np.zeros(len(tri), int), voxel_size=0.1)
        assert model.voxel_counts.tolist() == [27]
        assert_allclose(model.body_com, r @ [0.15, 0.15, 0.15], atol=1e-12)


def test_segments_partition_the_body():
    p, tri = uv_sphere(0.3, 4)
    c = p[tri].mean(axis=1)
    labels = (c[:, 0] > 0.05).astype(int) + 2 * (c[:, 1] > -0.1)            # 4 segments
    ex = mass.exact_mass_properties(p, tri)
    one = mass.segment_masses(p, tri, np.zeros(len(tri), int), voxel_size=0.02, exact=ex)
    four = mass.segment_masses(p, tri, labels, voxel_size=0.02, exact=ex)
    assert four.voxel_counts.sum() == one.voxel_counts.sum()                 # nothing lost or doubled
    assert_allclose(four.masses.sum(), four.total_mass, rtol=1e-12)
    assert_allclose(four.body_com, one.body_com, atol=1e-12)
    assert_allclose(four.body_inertia, one.body_inertia, rtol=1e-9, atol=1e-12)
    # every inside point is nearest to the surface point on its ray from the centre, so the
    # faces beyond x = 0.05 own the spherical sector over that cap: (2/3) pi r² h, h = 0.25
    right = four.volumes[1] + four.volumes[3]
    assert_allclose(right, 2.0 / 3.0 * np.pi * 0.3 ** 2 * 0.25, rtol=0.03)


def test_options_and_errors():
    p, tri, lab = two_box()
    with pytest.warns(UserWarning, match="unknown option"):
        mass.segment_masses(p, tri, lab, voxel_size=0.05, bogus=1)
    with pytest.raises(ValueError, match="unknown method"):
        mass.segment_masses(p, tri, lab, method="nope")
    with pytest.raises(TopologyError):
        mass.segment_masses(p, tri, lab[:-1])
    with pytest.raises(TopologyError, match="segment count"):
        mass.segment_masses(p, tri, lab, segment_count=1)
    flat = p.copy()
    flat[:, 2] = 0.0
    with pytest.raises(TopologyError, match="no solid"):
        mass.segment_masses(flat, tri, lab, voxel_size=0.05)
    # an inward-wound surface is measured reversed (parity inside test: same cubes)
    inward = mass.segment_masses(p, tri[:, ::-1], lab, voxel_size=0.025)
    assert any("inwards" in m for m in inward.exact.messages)
    assert_allclose(inward.masses, [16.0, 8.0], rtol=1e-9)
    assert set(mass.METHODS) >= {"voxel", "voxel_obb"}


def test_empty_segment_warns():
    p, tri, lab = two_box()
    lab = lab.copy()
    lab[lab == 1] = 2                                                         # label 1 unused
    with pytest.warns(UserWarning, match="no cube"):
        model = mass.segment_masses(p, tri, lab, voxel_size=0.05)
    assert model.masses[1] == 0.0 and model.segment_count == 3


# ------------------------------------------------------------------ real data

def test_horse_masses_sum_and_holes():
    if not SHARED.is_dir():
        pytest.skip("../shared/stages is absent")
    from usd_retarget.usd import reading

    anim = reading.read_animation(SHARED / "horse_gallop.usdc")
    p0 = anim.points_m[0]
    before = p0.copy()
    tri = anim.triangles
    c = p0[tri].mean(axis=1)
    labels = np.digitize(c[:, 2], np.quantile(c[:, 2], [0.2, 0.4, 0.6, 0.8]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = mass.segment_masses(p0, anim.topology, labels)
    ex = model.exact
    assert ex.boundary_edges == 19 and ex.holes == 2 and ex.holes_closed and not ex.closed
    assert ex.nonmanifold_edges == 0 and ex.added_triangles > 0
    assert_allclose(ex.volume, ex.pymeshlab_volume, rtol=1e-9)
    assert_allclose(p0, before)                                               # animation untouched
    assert abs(model.volume_error) < 0.01
    assert_allclose(model.masses.sum(), model.total_mass, rtol=1e-9)
    assert_allclose(model.total_mass, 1000.0 * model.voxel_volume, rtol=1e-9)
    assert np.all(model.masses > 0)
    assert_allclose(model.body_com, ex.center_of_mass, atol=2 * model.voxel_size)
    assert np.all(model.principal_moments > 0)
    assert np.all(np.diff(model.principal_moments, axis=1) >= 0)


def test_sample_stage_masses_sum():
    path = SAMPLES / "quadruped_gallop.usdc"
    if not path.is_file():
        pytest.skip("sample stages not generated")
    from usd_retarget.usd import reading

    anim = reading.read_animation(path)
    found = reading.read_subset_family(path, anim.prim_path, "groundTruthParts")
    if found is None:
        pytest.skip("no groundTruthParts family")
    _, face_labels = found
    labels = anim.topology.triangle_labels_from_faces(face_labels)
    model = mass.segment_masses(anim.points_m[0], anim.topology, labels)
    assert_allclose(model.masses.sum(), model.total_mass, rtol=1e-9)
    assert abs(model.volume_error) < 0.01
