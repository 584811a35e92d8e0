"""Tests of usd_retarget.segmentation: near-rigid segments, scoring and segment correspondence."""

from __future__ import annotations

import functools
import pathlib
import warnings

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from usd_retarget.geometry import rigid
from usd_retarget.segmentation import segment as sg
from usd_retarget.segmentation.deformation import deformation_measure
from usd_retarget.segmentation.graph import pieces_per_segment
from usd_retarget.segmentation.match import match_segments
from usd_retarget.segmentation.moments import _Stats
from usd_retarget.segmentation.partition import DEFAULT_METHOD, from_face_labels, label_agreement, validate_partition
from usd_retarget.errors import SegmentationError
from usd_retarget.geometry.mesh import Topology, triangle_adjacency

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "stages"


# ------------------------------------------------------------------------------------------------
# synthetic meshes


def bar(n=(12, 3, 3), size=(2.0, 0.5, 0.5)):
    """Closed quad surface of a box [0, size] subdivided n cells per axis.

    Returns rest points (V, 3), a Topology of quads, and the face centroids (faces, 3).
    """
    n = np.asarray(n)
    lattice = np.stack(np.meshgrid(*[np.arange(m + 1) for m in n], indexing="ij"), axis=-1)
    flat_id = np.arange(lattice[..., 0].size).reshape(lattice.shape[:-1])
    quads = []
    for axis in range(3):
        b, c = [a for a in range(3) if a != axis]
        for side in (0, n[axis]):
            jb, jc = np.meshgrid(np.arange(n[b]), np.arange(n[c]), indexing="ij")
            corners = []
            for db, dc in ((0, 0), (1, 0), (1, 1), (0, 1)):
                idx = [None, None, None]
                idx[axis] = np.full(jb.shape, side)
                idx[b] = jb + db
                idx[c] = jc + dc
                corners.append(flat_id[idx[0], idx[1], idx[2]].reshape(-1))
            quads.append(np.stack(corners, axis=1))
    quads = np.concatenate(quads)
    used, inverse = np.unique(quads, return_inverse=True)
    quads = inverse.reshape(quads.shape)
    pts = lattice.reshape(-1, 3)[used] * (np.asarray(size) / n)
    c = pts[quads]                                                          # outward winding
    normal = np.cross(c[:, 2] - c[:, 0], c[:, 3] - c[:, 1])
    inward = np.einsum("fi,fi->f", normal, c.mean(axis=1) - pts.mean(axis=0)) < 0
    quads[inward] = quads[inward, ::-1]
    topo = Topology.from_faces(np.full(len(quads), 4), quads.reshape(-1), len(pts))
    return pts, topo, pts[quads].mean(axis=1)


def rot_z(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def chain_motion(rest, hinges, frames=10, scale=(1.0, 1.0, 1.0)):
    """Animate a bar along X as a chain of rigid parts split at x = hinges (rest units before
    scaling). Part 1 turns about Z at the first hinge, part 2 also about Y at the second, ...
    Returns points (frames, V, 3) of the scaled bar and the true part of every vertex."""
    scale = np.asarray(scale)
    part = np.searchsorted(np.asarray(hinges), rest[:, 0] - 1e-9)          # x <= hinge: left part
    p = rest * scale
    h = [np.array([x, 0.0, 0.0]) * scale for x in hinges]
    t = np.linspace(0.0, 1.0, frames)
    out = np.empty((frames, len(rest), 3))
    for f, tf in enumerate(t):
        cur = p.copy()
        angles = [0.9 * np.sin(2.5 * tf), 0.7 * np.sin(3.1 * tf + 0.4), 0.5 * np.sin(1.7 * tf + 1.0)]
        axes = [rot_z, rot_y, rot_z]
        # apply the joints from the last one back to the root, each moving everything beyond it
        for j in range(len(hinges) - 1, -1, -1):
            r = axes[j](angles[j])
            beyond = part > j
            cur[beyond] = (cur[beyond] - h[j]) @ r.T + h[j]
        cur += np.array([0.1 * tf, 0.05 * np.sin(4 * tf), 0.0])           # the whole chain drifts
        out[f] = cur
    return out, part


def face_truth(centroids, hinges):
    """True part of each face: which hinges its rest centroid lies beyond."""
    return np.searchsorted(np.asarray(hinges), centroids[:, 0])


# ------------------------------------------------------------------------------------------------
# segmentation of synthetic animations


def test_hinged_bar_splits_at_the_hinge():
    rest, topo, cen = bar()
    pts, vpart = chain_motion(rest, [1.0], frames=12)
    seg = sg.segment(pts, topo)                                             # automatic K
    assert seg.count == 2 and seg.selection == "automatic"
    truth = face_truth(cen, [1.0])
    assert label_agreement(seg.face_labels, truth) >= 0.97
    far = np.abs(cen[:, 0] - 1.0) > 0.2                                     # away from the hinge
    assert label_agreement(seg.face_labels[far], truth[far]) == 1.0
    assert_array_equal(pieces_per_segment(topo, seg.face_labels), [1, 1])
    assert_array_equal(seg.adjacency, [[0, 1]])
    assert seg.rigid_residual < 0.005
    # same answer with an explicit K, and the residual is the project's definition
    seg2 = sg.segment(pts, topo, k=2)
    assert_array_equal(seg2.face_labels, seg.face_labels)
    assert_allclose(seg.rigid_residual, rigid.rigid_fit_residual(pts, topo.triangles, seg.triangle_labels),
                    rtol=1e-7, atol=1e-12)


def test_labels_are_per_authored_face_and_deterministic():
    rest, topo, _ = bar()
    pts, _ = chain_motion(rest, [0.7, 1.4], frames=8)
    a = sg.segment(pts, topo, k=3)
    b = sg.segment(pts, topo, k=3)
    assert_array_equal(a.face_labels, b.face_labels)
    assert a.face_labels.shape == (topo.face_count,) and a.face_labels.dtype == np.int64
    assert_array_equal(a.triangle_labels, a.face_labels[topo.triangle_face])
    assert_array_equal(np.unique(a.face_labels), np.arange(3))
    assert a.names == ("segment_00", "segment_01", "segment_02")
    assert np.all(np.diff(a.face_counts) <= 0)                              # ordered by size
    assert_array_equal(pieces_per_segment(topo, a.face_labels), [1, 1, 1])
    subsets = a.subsets()
    assert_array_equal(np.sort(np.concatenate(list(subsets.values()))), np.arange(topo.face_count))


def test_rigidly_moving_mesh_is_one_segment():
    rest, topo, _ = bar((8, 3, 2), (1.5, 0.6, 0.4))
    frames = np.stack([rest @ rot_z(0.3 * f).T @ rot_y(0.2 * f).T + [0.1 * f, 0.0, 0.02 * f]
                       for f in range(8)])
    seg = sg.segment(frames, topo)
    assert seg.count == 1
    assert_array_equal(seg.face_labels, np.zeros(topo.face_count))
    assert seg.rigid_residual < 1e-9
    assert seg.adjacency.shape == (0, 2)


def test_separate_boxes_each_get_a_segment():
    from conftest import separate_boxes

    pts, counts, idx, truth = separate_boxes()
    topo = Topology.from_faces(counts, idx, pts.shape[1])
    seg = sg.segment(pts, topo)
    assert seg.count == 2
    assert label_agreement(seg.face_labels, truth) == 1.0
    with pytest.raises(SegmentationError, match="separate"):
        sg.segment(pts, topo, k=1)                                          # segments must be connected


def test_bad_inputs():
    rest, topo, _ = bar((4, 2, 2))
    pts, _ = chain_motion(rest, [1.0], frames=5)
    with pytest.raises(SegmentationError, match="only"):
        sg.segment(pts, topo, k=topo.face_count + 1)
    with pytest.raises(SegmentationError, match="does not deform"):
        sg.segment(np.repeat(rest[None], 6, axis=0), topo)
    with pytest.raises(SegmentationError, match="does not deform"):
        sg.segment(rest[None], topo, k=2)
    with pytest.raises(SegmentationError, match="unknown segmentation method"):
        sg.segment(pts, topo, method="nope")
    with pytest.raises(SegmentationError, match="positive"):
        sg.segment(pts, topo, k=0)
    with pytest.raises(SegmentationError, match="points must be"):
        sg.segment(pts[:, :-1], topo)
    with pytest.warns(UserWarning, match="unknown options.*colour"):
        sg.segment(pts, topo, k=2, colour="red")


def test_k_equal_to_face_count_gives_one_face_per_segment():
    rest, topo, _ = bar((2, 1, 1), (1.0, 0.5, 0.5))
    pts, _ = chain_motion(rest, [0.5], frames=4)
    seg = sg.segment(pts, topo, k=topo.face_count)
    assert_array_equal(np.sort(seg.face_labels), np.arange(topo.face_count))


def test_registry_names_the_methods():
    assert DEFAULT_METHOD in sg.METHODS
    assert callable(sg.METHODS["lee2006"])


# ------------------------------------------------------------------------------------------------
# helpers: moments, partitions, scoring


def test_moment_fits_equal_fit_groups():
    rest, topo, _ = bar((6, 2, 2))
    pts, vpart = chain_motion(rest, [0.6, 1.3], frames=6)
    pts = pts + np.random.default_rng(1).normal(scale=0.01, size=pts.shape)   # not exactly rigid
    stats = _Stats(pts)
    import scipy.sparse as sp
    member = sp.csr_matrix((np.ones(len(vpart)), (vpart, np.arange(len(vpart)))), shape=(3, len(vpart)))
    rot, trans, err = stats.fit(stats.region(member))
    ref = rigid.fit_groups(pts[0], pts, vpart, 3)
    assert_allclose(rot, ref.rotations, atol=1e-9)
    assert_allclose(err, ref.residual_sq.sum(axis=0), rtol=1e-8)
    _, _, err_closed = stats.fit(stats.region(member), want_motion=False)   # closed-form singular values
    assert_allclose(err_closed, err, rtol=1e-6)
    cost = stats.vertex_costs(rot, trans)                                  # (V, 3)
    moved = np.einsum("fkij,vj->fvki", rot, stats.p) + trans[:, None]
    q = stats.q.reshape(len(vpart), -1, 3).transpose(1, 0, 2)
    assert_allclose(cost, ((moved - q[:, :, None]) ** 2).sum(axis=(0, 3)), rtol=1e-8, atol=1e-12)


def test_deformation_measure_sees_only_the_hinge():
    rest, topo, cen = bar()
    pts, _ = chain_motion(rest, [1.0], frames=6)
    pairs = triangle_adjacency(topo.triangles)
    d = deformation_measure(pts, topo.triangles, pairs)
    tc = cen[topo.triangle_face]
    far = (np.abs(tc[pairs[:, 0], 0] - 1.0) > 0.2) & (np.abs(tc[pairs[:, 1], 0] - 1.0) > 0.2)
    assert_allclose(d[far], 0.0, atol=1e-9)
    assert d[~far].max() > 0.1


def test_validate_partition_collects_problems():
    assert_array_equal(validate_partition([np.array([0, 2]), np.array([1])], 3), [0, 1, 0])
    assert_array_equal(validate_partition(np.array([1, 0, 1]), 3), [1, 0, 1])
    with pytest.raises(SegmentationError) as info:
        validate_partition([np.array([0, 1]), np.array([1, 7])], 4, names=["a", "b"], path="x.usda")
    msg = str(info.value)
    assert "x.usda" in msg and "b has 1 indices outside" in msg
    assert "more than one subset" in msg and "in no subset" in msg
    with pytest.raises(SegmentationError, match="empty"):
        validate_partition(np.array([0, 2, 2]), 3)
    with pytest.raises(SegmentationError, match="no segment"):
        validate_partition(np.array([0, -1, 0]), 3)


def test_label_agreement():
    truth = np.array([0, 0, 1, 1, 2, 2])
    assert label_agreement(np.array([5, 5, 3, 3, 0, 0]), truth) == 1.0
    assert_allclose(label_agreement(np.array([1, 1, 1, 0, 2, 2]), truth), 5 / 6)
    assert_allclose(label_agreement(np.zeros(6, int), truth), 2 / 6)


def test_from_face_labels_keeps_given_labels_and_names():
    rest, topo, cen = bar((6, 2, 2))
    pts, vpart = chain_motion(rest, [1.0], frames=5)
    labels = 1 - face_truth(cen, [1.0])
    seg = from_face_labels(pts, topo, labels, names=["tail", "head"])
    assert_array_equal(seg.face_labels, labels)
    assert seg.names == ("tail", "head") and seg.selection == "given"
    assert_allclose(seg.rigid_residual, rigid.rigid_fit_residual(pts, topo.triangles, seg.triangle_labels),
                    rtol=1e-7, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# segment correspondence


def test_match_recovers_parts_of_a_scaled_remeshed_copy():
    src_rest, src_topo, src_cen = bar((15, 3, 3), (3.0, 0.5, 0.5))
    tgt_rest, tgt_topo, tgt_cen = bar((10, 4, 2), (3.0, 0.5, 0.5))               # another subdivision
    hinges = [1.0, 2.0]
    src_pts, _ = chain_motion(src_rest, hinges, frames=12)
    tgt_pts, _ = chain_motion(tgt_rest, hinges, frames=12, scale=(1.4, 0.7, 1.2))
    src = sg.segment(src_pts, src_topo, k=3)
    tgt = sg.segment(tgt_pts, tgt_topo, k=3)
    src_truth, tgt_truth = face_truth(src_cen, hinges), face_truth(tgt_cen, hinges)
    assert label_agreement(src.face_labels, src_truth) > 0.95
    assert label_agreement(tgt.face_labels, tgt_truth) > 0.95
    part_of_src = np.array([np.bincount(src_truth[src.face_labels == k]).argmax() for k in range(3)])
    part_of_tgt = np.array([np.bincount(tgt_truth[tgt.face_labels == k]).argmax() for k in range(3)])
    match = match_segments(src_pts, src_topo, src, tgt_pts, tgt_topo, tgt)
    assert match.rule == "one-to-one"
    assert_array_equal(part_of_src[match.target_to_source], part_of_tgt)
    assert match.cost.shape == (3, 3)
    assert_allclose(np.diag(match.cost[:, match.target_to_source]), 0.0, atol=0.05)   # same rotations


def test_match_with_permuted_labels_and_unequal_counts():
    rest, topo, cen = bar((12, 3, 3), (3.0, 0.5, 0.5))
    pts, vpart = chain_motion(rest, [1.0, 2.0], frames=10)
    truth = face_truth(cen, [1.0, 2.0])
    perm = np.array([2, 0, 1])
    m = match_segments(pts, topo, truth, pts, topo, perm[truth], position_weight=0.0)
    assert_array_equal(m.target_to_source, np.argsort(perm))               # target j is source perm^-1[j]
    assert m.total_cost < 0.05                       # boundary vertices may follow either segment
    # more target segments than source ones: one-to-one for three, the fourth takes its cheapest
    split = truth.copy()
    split[(truth == 2) & (np.arange(len(truth)) % 2 == 0)] = 3              # part 2 in two labels
    m = match_segments(pts, topo, truth, pts, topo, split)
    assert m.rule == "one-to-one+cheapest"
    assert_array_equal(m.target_to_source, [0, 1, 2, 2])
    # fewer targets: distinct sources
    m = match_segments(pts, topo, split, pts, topo, truth)
    assert m.rule == "injective" and len(set(m.target_to_source.tolist())) == 3
    with pytest.raises(SegmentationError, match="frames"):
        match_segments(pts, topo, truth, pts[:-1], topo, truth)


# ------------------------------------------------------------------------------------------------
# real data


def test_horse_gallop_k14_connected_and_below_dem_bones():
    path = SHARED / "horse_gallop.usdc"
    if not path.exists():
        pytest.skip("../shared/stages/horse_gallop.usdc is absent")
    from usd_retarget.usd.reading import read_animation

    anim = read_animation(path, frame_step=4)                              # 12 of the 48 frames
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        seg = sg.segment(anim.points, anim.topology, k=14)
    assert seg.count == 14
    assert_array_equal(pieces_per_segment(anim.topology, seg.face_labels), np.ones(14))
    assert seg.rigid_residual < 0.00758                                    # Dem Bones at K = 14
    assert_allclose(seg.rigid_residual,
                    rigid.rigid_fit_residual(anim.points, anim.topology.triangles, seg.triangle_labels),
                    rtol=1e-6)
    assert len(seg.adjacency) >= 13                                        # a connected body


@functools.lru_cache(maxsize=None)
def _sample(name):
    """A sample stage's animation, its groundTruthParts (names, face labels) and our automatic
    segmentation of it, computed once per test session."""
    path = pathlib.Path(__file__).resolve().parents[1] / "sample_stages" / name
    if not path.exists():
        pytest.skip(f"{path} is absent")
    from usd_retarget.usd import reading, schema

    anim = reading.read_animation(path)
    names, truth = reading.read_subset_family(path, anim.prim_path, schema.GROUND_TRUTH_FAMILY)
    return anim, list(names), np.asarray(truth), sg.segment(anim.points, anim.topology)


@pytest.mark.parametrize("name", ["quadruped_gallop.usdc", "camel_gallop.usdc"])
def test_sample_stage_recovers_ground_truth_parts(name):
    anim, names, truth, seg = _sample(name)
    assert seg.count == len(names) and seg.selection == "automatic"
    assert label_agreement(seg.face_labels, truth) >= 0.95
    assert_array_equal(pieces_per_segment(anim.topology, seg.face_labels), np.ones(seg.count))


def test_sample_stage_segments_match_the_same_bones():
    qa, qn, qt, qs = _sample("quadruped_gallop.usdc")
    ca, cn, ct, cs = _sample("camel_gallop.usdc")

    def bone(seg, truth, names):
        return [names[np.bincount(truth[seg.face_labels == j], minlength=len(names)).argmax()]
                for j in range(seg.count)]

    m = match_segments(qa.points, qa.topology, qs, ca.points, ca.topology, cs)
    source_bone, target_bone = bone(qs, qt, qn), bone(cs, ct, cn)
    assert [source_bone[i] for i in m.target_to_source] == target_bone


def test_carry_segmentation_through_a_permuted_correspondence():
    """The source's segments reach a target whose triangles are reordered, through the pairs;
    a triangle with no pair takes its neighbours' label."""
    from conftest import hinged_boxes

    from usd_retarget.geometry.mesh import Topology
    from usd_retarget.segmentation.carry import carry_segmentation

    pts, counts, idx, truth = hinged_boxes()
    topo = Topology.from_faces(counts, idx, pts.shape[1])
    src = from_face_labels(pts, topo, truth, names=["near", "far"])
    tri = topo.triangles
    order = np.random.default_rng(3).permutation(len(tri))         # target triangle k = source order[k]
    target_topo = Topology.from_triangles(tri[order], pts.shape[1])
    pairs = np.stack([order, np.arange(len(tri))], axis=1)
    pairs = pairs[1:]                                              # target triangle 0 has no pair
    seg, t2s = carry_segmentation(src, pts, target_topo, pairs)
    assert seg.names == ("near", "far") and t2s.tolist() == [0, 1]
    assert np.array_equal(seg.triangle_labels, src.triangle_labels[order])


def test_merge_segments_folds_a_small_part_into_its_neighbour():
    from conftest import hinged_boxes

    from usd_retarget.geometry.mesh import Topology
    from usd_retarget.segmentation.carry import merge_segments

    pts, counts, idx, truth = hinged_boxes()
    topo = Topology.from_faces(counts, idx, pts.shape[1])
    centre_x = pts[0][idx.reshape(-1, 4)].mean(axis=1)[:, 0]
    labels = truth.copy()
    labels[centre_x > 1.8] = 2                                     # a small tip on the far half
    seg = from_face_labels(pts, topo, labels, names=["near", "far", "tip"])
    merged, kept = merge_segments(seg, pts, topo, np.array([False, False, True]))
    assert kept.tolist() == [0, 1] and merged.names == ("near", "far")
    assert np.array_equal(merged.face_labels, truth)              # the tip joined the far half
    # a flagged segment whose only neighbours are flagged stays
    same, kept2 = merge_segments(seg, pts, topo, np.array([True, True, True]))
    assert kept2.tolist() == [0, 1, 2] and np.array_equal(same.face_labels, labels)


def test_body_part_names_of_a_biped_on_a_treadmill():
    """Two box feet under a box body, the belt toward −X (so the biped faces +X, Y up): the body is
    the trunk; each foot, on the ground and alone below the trunk, is a foot with its side
    (left = up × forward: the foot at −Z is the left one); two legs have no fore or hind."""
    from test_ground import biped
    from usd_retarget.ground import analysis as G
    from usd_retarget.segmentation.naming import body_part_names
    from usd_retarget.geometry.mesh import Topology
    from conftest import box

    points, seconds, labels, _ = biped()
    g = G.analyse_ground(points, seconds, 1, labels, 3, loops=True)
    _, counts, idx = box((0, 0, 0), (1, 1, 1))
    cube = Topology.from_faces(counts, idx, 8).triangles
    triangles = np.concatenate([cube + 8 * k for k in range(3)])
    names = body_part_names(points, seconds, triangles, labels, np.array([[0, 1], [0, 2]]), 1, g.contact, g.belt)
    assert names == ("trunk", "right_foot", "left_foot")              # label 1 is at +Z: the right
    mirrored = points * np.array([1.0, 1.0, -1.0])
    assert body_part_names(mirrored, seconds, triangles, labels, np.array([[0, 1], [0, 2]]), 1, g.contact,
                           g.belt) == ("trunk", "left_foot", "right_foot")


def test_the_sample_quadruped_is_named_by_its_body_parts():
    """The procedural quadruped carries its generator's parts as a `groundTruthParts` family (body,
    neck, head, tail, leg_front_left_upper, ...): each segment's name is the part that holds most
    of its faces, in our words (trunk for body, fore for front, foot for the lower of two), and
    it avoids the names those prims already have (head_2)."""
    from conftest import SAMPLES
    from usd_retarget.usd.reading import read_animation, read_subset_family
    from usd_retarget.pipeline.stages import segment_animation

    path = str(SAMPLES / "quadruped_gallop.usdc")
    anim = read_animation(path)
    seg = segment_animation(anim)
    truth, labels = read_subset_family(path, anim.prim_path, "groundTruthParts")
    words = {"body": "trunk", "front": "fore", "lower": "foot"}
    for k, name in enumerate(seg.names):
        part = truth[np.bincount(labels[seg.face_labels == k], minlength=len(truth)).argmax()]
        ours = "_".join(words.get(w, w) for w in part.removeprefix("leg_").split("_"))
        assert name.split("_2")[0] == ours, (name, part)
        assert name not in truth                              # not over one of those prims
    assert len(set(seg.names)) == seg.count == 12


def test_the_shared_gallop_has_two_fore_and_two_hind_legs_by_side():
    from conftest import SHARED
    from usd_retarget.usd.reading import read_animation
    from usd_retarget.pipeline.stages import segment_animation

    if not SHARED.exists():
        pytest.skip("../shared/stages is absent")
    seg = segment_animation(read_animation(str(SHARED / "horse_gallop.usdc")), 14)
    feet = sorted(n for n in seg.names if n.endswith("_foot"))
    assert feet == ["fore_left_foot", "fore_right_foot", "hind_left_foot", "hind_right_foot"], seg.names
    assert "trunk" in seg.names and len(set(seg.names)) == seg.count


def test_segment_names_map_renames_and_refuses_what_it_cannot(tmp_path, capsys):
    from conftest import SAMPLES
    from usd_retarget.cli import main

    names = tmp_path / "names.json"
    names.write_text('{"head_2": "skull", "tail_2": "brush"}')
    out = tmp_path / "seg.usda"
    assert main(["segment", str(SAMPLES / "quadruped_gallop.usdc"), "-o", str(out), "--segment-names", str(names),
                 "--quiet", "--report", str(tmp_path / "seg.json")]) == 0
    import json

    got = json.loads((tmp_path / "seg.json").read_text())["segments"]["names"]
    assert "skull" in got and "brush" in got and "head_2" not in got
    for text, why in (('{"snout": "x"}', "no segment 'snout'"), ('{"head_2": "tail_2"}', "would repeat tail_2"),
                      ('["head"]', "must be a JSON object"), ('{"head_2": "my head"}', "cannot name"),
                      ('{"head_2": "neck"}', "'neck' is another prim under the mesh")):
        names.write_text(text)
        assert main(["segment", str(SAMPLES / "quadruped_gallop.usdc"), "-o", str(tmp_path / "x.usda"),
                     "--segment-names", str(names), "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and why in err and str(names) in err
        assert not (tmp_path / "x.usda").exists()
