"""The articulated model: a joint tree over the segments, forward kinematics, COM Jacobians, angular momentum."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.spatial.transform import Rotation

from ..motion.splines import SplineBasis, _period_step
from ..geometry.rigid import fit_groups

__all__ = ["Skeleton", "skeleton_from_segments", "boundary_vertices", "forward", "segment_coms", "joint_positions",
           "com_jacobian", "left_jacobian", "angular_velocity", "angular_momentum", "virtual_seams", "motion", "pose",
           "rates", "cross", "Stretch", "stretch_of", "affine", "stretched_joints",
           "DEFAULT_REGULARISATION"]

#: skeleton_from_segments' pull of each joint towards its boundary centre, relative to the
#: largest eigenvalue of the joint's normal equations
DEFAULT_REGULARISATION = 1e-3


@dataclass(frozen=True)
class Skeleton:
    """A tree over the segments, one joint per parent-child pair.

    parents: (S,) int64, the parent segment of each segment, -1 for the root
    root: the root segment (skeleton_from_segments: the heaviest)
    order: (S,) int64, the segments in a topological order (the root first, parents before children)
    joint_parent, joint_child: (J,) int64, J = S - 1: joint j joins segment joint_parent[j] to its
        child joint_child[j]; joints are numbered by their child segment, ascending
    joint_of_segment: (S,) int64, the joint whose child a segment is, -1 for the root
    joints: (J, 3) float64 m, joint positions in the reference pose (frame 0)
    fit_residuals: (J,) float64 m, RMS over frames of the distance between the points the parent's
        and the child's rigid motions carry the joint to (zeros when the joints were given)
    names: J joint names, "<parent segment>-<child segment>"
    """

    parents: np.ndarray
    root: int
    order: np.ndarray
    joint_parent: np.ndarray
    joint_child: np.ndarray
    joint_of_segment: np.ndarray
    joints: np.ndarray
    fit_residuals: np.ndarray
    names: tuple

    @classmethod
    def from_parents(cls, parents, joints, fit_residuals=None, segment_names=None) -> "Skeleton":
        """The skeleton of a parent array (S,) (-1 once, at the root) with joints (J, 3) m given
        in joint order (by child segment, ascending); segment_names (S,) default "segment_00", ..."""
        parents = np.asarray(parents, dtype=np.int64).reshape(-1)
        s = parents.size
        roots = np.flatnonzero(parents < 0)
        if roots.size != 1:
            raise ValueError(f"Skeleton: a tree has one root (parent -1), got {roots.size}")
        root = int(roots[0])
        child = np.flatnonzero(parents >= 0)
        if np.any(parents >= s):
            raise ValueError(f"Skeleton: parents must be segment indices below {s}")
        tree = sp.csr_matrix((np.ones(child.size), (parents[child], child)), shape=(s, s))
        order = csgraph.breadth_first_order(tree, root, directed=True, return_predecessors=False)
        if order.size != s:
            raise ValueError(f"Skeleton: parents {parents.tolist()} do not form one tree")
        joint_of_segment = np.full(s, -1, dtype=np.int64)
        joint_of_segment[child] = np.arange(child.size)
        seg = [f"segment_{i:02d}" for i in range(s)] if segment_names is None else list(map(str, segment_names))
        joints = np.asarray(joints, dtype=np.float64).reshape(child.size, 3)
        res = np.zeros(child.size) if fit_residuals is None else np.asarray(fit_residuals, np.float64)
        names = tuple(f"{seg[p]}-{seg[c]}" for p, c in zip(parents[child], child))
        return cls(parents, root, order.astype(np.int64), parents[child], child.astype(np.int64),
                   joint_of_segment, joints, res, names)

    @property
    def segment_count(self) -> int:
        return int(self.parents.size)

    @property
    def joint_count(self) -> int:
        return int(self.joint_child.size)

    @functools.cached_property
    def levels(self) -> tuple:
        """The segments by depth in the tree, (the root), its children, theirs, … (int64 arrays);
        made once (forward takes it at every evaluation)."""
        depth = np.zeros(self.segment_count, dtype=np.int64)
        for s in self.order[1:]:
            depth[s] = depth[self.parents[s]] + 1
        return tuple(np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1))

    @functools.cached_property
    def below(self) -> np.ndarray:
        """(S, J) float64: moved_by()ᵀ, 1 where segment s is the child of joint j or lies below it;
        made once (rates takes it at every evaluation)."""
        return self.moved_by().T.astype(np.float64)

    def moved_by(self) -> np.ndarray:
        """(J, S) bool: True where segment s is the child of joint j or lies below it."""
        moved = np.zeros((self.joint_count, self.segment_count), dtype=bool)
        for s in self.order[1:]:
            moved[:, s] = moved[:, self.parents[s]]
            moved[self.joint_of_segment[s], s] = True
        return moved


@dataclass(frozen=True)
class Stretch:
    """Leg-length variables: groups of segments (a leg: a subtree below one joint) that stretch
    together along one axis, a strain σ per group and frame.

    Group g scales its reference pose along its axis a_g (unit) about its origin o_g (where the leg
    meets its parent): a reference point x of any of its segments goes to o_g + S_g (x − o_g),
    S_g = I + σ_g a_g a_gᵀ, and so do the joints inside it, before the joint rotations. The leg is
    then posed as before on the stretched reference: a segment's map is R_s (o_g + S_g (x − o_g)) + t_s
    with its joint turning about its stretched position. One stretch for the whole leg keeps the
    mesh continuous across the leg's inner boundaries (its blend bands see one affine field); a
    stretch per segment with rigid children tore the bands where a boundary is slanted (17 % edge
    change on horse -> camel at a 5 % strain). The paper's future work: "segment COM positions can
    be expressed as joint angles and segment lengths".

    segments (K,) int64 each group's top segment; axes (K, 3) unit; origins (K, 3) m; slot (S,)
    int64 each segment's group, −1 outside them; joint_slot (J,) int64 the group of each joint's
    child (slot at joint_child); joint_shift (J, 3) m: a_g (a_g · (x_j − o_g)), the change of joint
    j's reference position per unit strain of its child's group (0 outside); com_shift (S, 3) m:
    the same for each segment's reference COM.
    """

    segments: np.ndarray
    axes: np.ndarray
    origins: np.ndarray
    slot: np.ndarray
    joint_slot: np.ndarray
    joint_shift: np.ndarray
    com_shift: np.ndarray

    @property
    def count(self) -> int:
        return int(self.segments.size)

    def by_joint(self, sigma: np.ndarray) -> np.ndarray:
        """(F, J) the strain of each joint's child's group (0 outside the groups)."""
        k = self.joint_slot
        return np.where(k >= 0, np.asarray(sigma)[:, np.maximum(k, 0)], 0.0)


def stretch_of(skeleton: Skeleton, reference_coms: np.ndarray, tops, ends=None, origins=None) -> Stretch:
    """The Stretch of one group per top segment (never the root; each takes its whole subtree, and
    the subtrees must not overlap). ends (K, 3) m: a point the axis runs to, per group (default:
    the reference COM of the group's segment farthest from the origin); origins (K, 3) m: where each
    group stretches about (default: its top joint)."""
    tops = np.asarray(tops, dtype=np.int64).reshape(-1)
    if np.any(tops == skeleton.root):
        raise ValueError("stretch_of: the root segment has no joint to stretch about")
    coms = np.asarray(reference_coms, dtype=np.float64)
    moved = skeleton.moved_by()                                          # (J, S)
    members = moved[skeleton.joint_of_segment[tops]]                     # (K, S)
    if np.any(members.sum(axis=0) > 1):
        raise ValueError(f"stretch_of: the subtrees of segments {tops.tolist()} overlap")
    o = (skeleton.joints[skeleton.joint_of_segment[tops]] if origins is None
         else np.asarray(origins, np.float64).reshape(-1, 3))
    if ends is None:
        far = np.where(members, np.linalg.norm(coms[None] - o[:, None], axis=-1), -1.0).argmax(axis=1)
        ends = coms[far]
    axes = np.asarray(ends, np.float64).reshape(-1, 3) - o
    length = np.linalg.norm(axes, axis=1)
    if np.any(length <= 0):
        raise ValueError(f"stretch_of: the groups of segments {tops[length <= 0].tolist()} have no length")
    axes /= length[:, None]
    slot = np.full(skeleton.segment_count, -1, np.int64)
    k_of, s_of = np.nonzero(members)
    slot[s_of] = k_of
    kj = slot[skeleton.joint_child]
    joint_shift = np.zeros((skeleton.joint_count, 3))
    on = kj >= 0
    a = axes[kj[on]]
    joint_shift[on] = a * np.einsum("ji,ji->j", a, skeleton.joints[on] - o[kj[on]])[:, None]
    com_shift = np.zeros((skeleton.segment_count, 3))
    a = axes[k_of]
    com_shift[s_of] = a * np.einsum("si,si->s", a, coms[s_of] - o[k_of])[:, None]
    return Stretch(tops, axes, o, slot, kj, joint_shift, com_shift)


def affine(rotations: np.ndarray, translations: np.ndarray, stretch: Stretch | None,
           sigma: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Each segment's affine map (A (F, S, 3, 3), b (F, S, 3)) from forward's rigid parts and the
    strains sigma (F, K): A_s = R_s S_g, b_s = t_s + R_s (I − S_g) o_g for a segment of group g
    (Stretch). The rigid parts themselves (not copies) without a stretch."""
    if stretch is None or not stretch.count:
        return rotations, translations
    sig = np.asarray(sigma, dtype=np.float64).reshape(rotations.shape[0], stretch.count)
    seg = np.flatnonzero(stretch.slot >= 0)
    k = stretch.slot[seg]
    a = stretch.axes[k]                                                            # (n, 3)
    dirs = np.einsum("fnij,nj->fni", rotations[:, seg], a)                         # R_s a_g (F, n, 3)
    lin = rotations.copy()
    off = translations.copy()
    lin[:, seg] += sig[:, k, None, None] * dirs[..., :, None] * a[None, :, None, :]
    off[:, seg] -= (sig[:, k] * np.einsum("ni,ni->n", a, stretch.origins[k]))[..., None] * dirs
    return lin, off


# --------------------------------------------------------------------------------------------
# joints from a segmented animation
# --------------------------------------------------------------------------------------------

def boundary_vertices(pairs: np.ndarray, vertex_labels: np.ndarray, triangles) -> list:
    """For each pair (a, b): the vertices labelled a or b on triangles with vertices of both (the
    pair's shared boundary); empty arrays without triangles."""
    if triangles is None:
        return [np.zeros(0, np.int64) for _ in pairs]
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    lab = vertex_labels[tri]
    mixed = lab.min(axis=1) != lab.max(axis=1)             # only these can touch two segments
    tri, lab = tri[mixed], lab[mixed]
    out = []
    for a, b in pairs:
        touching = (lab == a).any(axis=1) & (lab == b).any(axis=1)
        v = np.unique(tri[touching])
        out.append(v[np.isin(vertex_labels[v], (a, b))])
    return out


def _spanning_tree(pairs: np.ndarray, weights: np.ndarray, root: int, s: int) -> np.ndarray:
    """Parents (S,) of the maximum spanning tree of the weighted segment graph, hung from root."""
    graph = sp.csr_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(s, s))
    count, comp = csgraph.connected_components(graph, directed=False)
    if count > 1:
        apart = np.flatnonzero(comp != comp[root]).tolist()
        raise ValueError(f"skeleton_from_segments: the adjacency graph has {count} components; "
                         f"segments {apart} are not connected to the root segment {root}")
    cost = weights.max(initial=0.0) + 1.0 - weights        # >= 1: Kruskal on it is the maximum tree
    tree = csgraph.minimum_spanning_tree(sp.csr_matrix((cost, (pairs[:, 0], pairs[:, 1])), shape=(s, s)))
    _, pred = csgraph.breadth_first_order(tree, root, directed=False, return_predecessors=True)
    return np.where(pred < 0, -1, pred).astype(np.int64)


def skeleton_from_segments(points: np.ndarray, vertex_labels: np.ndarray, adjacency: np.ndarray,
                           masses: np.ndarray, *, triangles: np.ndarray | None = None, names=None,
                           regularisation: float = DEFAULT_REGULARISATION, fits=None) -> Skeleton:
    """The segment tree and its joints, from the segments' rigid motions through a clip.

    points: (F, V, 3) float32 or float64 m (not copied; frame 0 is the reference pose)
    vertex_labels: (V,) int, the segment of each vertex; adjacency: (P, 2) int pairs of adjacent
    segments (Segmentation.adjacency); masses: (S,) kg; triangles: (T, 3) int, optional;
    names: (S,) segment names for the joint names (Segmentation.names), default "segment_00", ...
    fits: the segments' rigid.fit_groups from frame 0 when the caller has them (made here otherwise)

    Tree: the root is the heaviest segment, and the tree is the maximum spanning tree of the
    adjacency graph weighted by each pair's shared boundary: the number of vertices of the two
    segments on triangles that have vertices of both (weight 1 for every pair without triangles).
    A disconnected adjacency graph raises ValueError.

    Joint (O'Brien et al. 2000, "Automatic joint parameter estimation from magnetic motion capture
    data"): with the rigid fits (R_a, t_a) of the parent and (R_b, t_b) of the child from frame 0
    (rigid.fit_groups), the reference point x minimising Σ_t |A_t x + d_t|², A_t = R_a(t) − R_b(t),
    d_t = t_a(t) − t_b(t): the point both motions carry to the same place. A hinge leaves this
    flat along its axis, so the 3×3 normal equations M x = r (M = Σ A_tᵀA_t) get a Tikhonov pull
    λ |x − b|² towards b, the centroid of the child's reference vertices on triangles that also
    have vertices of the parent (the midpoint of the two segments' centroids when no triangles are
    given or they share none). λ = regularisation · μ_max, μ_max the largest eigenvalue of M
    (about Σ_t θ_t², θ_t the joint's bending angle in rad): the pull is relative to how firmly the
    motion pins the point, whatever the frame count and amplitude. The solve is repeated once,
    pulling towards the first answer (iterated Tikhonov): the point still goes to b's projection
    on a hinge axis, while the bias in the directions the motion does pin drops from λ/μ to
    (λ/μ)². A joint that never bends sits at b.
    """
    p = np.asarray(points)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"skeleton_from_segments: points must have shape (F, V, 3), got {p.shape}")
    labels = np.asarray(vertex_labels, dtype=np.int64).reshape(-1)
    m = np.asarray(masses, dtype=np.float64).reshape(-1)
    s = m.size
    if labels.size != p.shape[1] or labels.min(initial=0) < 0 or labels.max(initial=0) >= s:
        raise ValueError(f"skeleton_from_segments: vertex_labels must be {p.shape[1]} labels in 0..{s - 1}")
    pairs = np.sort(np.asarray(adjacency, dtype=np.int64).reshape(-1, 2), axis=1)
    pairs = np.unique(pairs[pairs[:, 0] != pairs[:, 1]], axis=0)
    if pairs.size and pairs.max() >= s:
        raise ValueError(f"skeleton_from_segments: adjacency names segment {pairs.max()}, there are {s}")
    root = int(np.argmax(m))
    boundary = boundary_vertices(pairs, labels, triangles)
    weights = np.array([float(v.size) for v in boundary]) if triangles is not None else np.ones(len(pairs))
    parents = _spanning_tree(pairs, weights, root, s)

    ref0 = np.asarray(p[0], dtype=np.float64)
    fits = fit_groups(ref0, p, labels, groups=s, residuals=False) if fits is None else fits
    child = np.flatnonzero(parents >= 0)
    parent = parents[child]
    centre = np.empty((child.size, 3))
    by_pair = {(int(a), int(b)): v for (a, b), v in zip(pairs, boundary)}
    for j, (a, c) in enumerate(zip(parent, child)):         # b: the child's side of the boundary
        v = by_pair[(min(a, c), max(a, c))]
        v = v[labels[v] == c]
        ends = fits.reference_centroids[[a, c]]
        centre[j] = ref0[v].mean(axis=0) if v.size else ends.mean(axis=0)

    a_t = fits.rotations[:, parent] - fits.rotations[:, child]              # (F, J, 3, 3)
    d_t = fits.translations[:, parent] - fits.translations[:, child]        # (F, J, 3)
    normal = np.einsum("fjki,fjkl->jil", a_t, a_t)                          # (J, 3, 3)
    rhs = -np.einsum("fjki,fjk->ji", a_t, d_t)
    lam = regularisation * np.maximum(np.linalg.eigvalsh(normal)[:, -1], 1e-12 * p.shape[0])
    lhs = normal + lam[:, None, None] * np.eye(3)
    x = centre
    for _ in range(2):                                                      # iterated Tikhonov
        x = np.linalg.solve(lhs, (rhs + lam[:, None] * x)[..., None])[..., 0]
    gap = np.einsum("fjik,jk->fji", a_t, x) + d_t
    residuals = np.sqrt((gap ** 2).sum(axis=2).mean(axis=0))
    return Skeleton.from_parents(parents, x, residuals, names)


# --------------------------------------------------------------------------------------------
# forward kinematics and the COM Jacobian
# --------------------------------------------------------------------------------------------

def _exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3), rad."""
    r = np.asarray(rotvec, dtype=np.float64)
    return Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix().reshape(r.shape + (3,))


def _log(matrices: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3), |r| <= π, of rotation matrices (..., 3, 3)."""
    m = np.asarray(matrices, dtype=np.float64)
    return Rotation.from_matrix(m.reshape(-1, 3, 3)).as_rotvec().reshape(m.shape[:-1])


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices [v]_× (..., 3, 3) of vectors (..., 3): [v]_× w = v × w."""
    out = np.zeros(v.shape + (3,))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def left_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """The SO(3) left Jacobian J_l(r) (..., 3, 3) of rotation vectors r (..., 3) rad, any |r|.

    d exp(r) = [J_l(r) dr]_× exp(r): J_l(r) dr is the world-frame rotation increment.
    J_l = I + (1 − cos θ)/θ² [r]_× + (θ − sin θ)/θ³ [r]_×², θ = |r|; a Taylor series below θ = 0.01.
    """
    r = np.asarray(rotvec, dtype=np.float64)
    th = np.linalg.norm(r, axis=-1)[..., None, None]
    small = th < 1e-2
    safe = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th ** 2 / 24 + th ** 4 / 720, 2 * np.sin(safe / 2) ** 2 / safe ** 2)
    b = np.where(small, 1 / 6 - th ** 2 / 120 + th ** 4 / 5040, (safe - np.sin(safe)) / safe ** 3)
    k = _skew(r)
    return np.eye(3) + a * k + b * (k @ k)


def forward(skeleton: Skeleton, root_rotation: np.ndarray, root_translation: np.ndarray,
            joint_rotations: np.ndarray, pivot: np.ndarray, stretch: Stretch | None = None,
            sigma: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Every segment's rigid motion from the reference pose, from the joint variables.

    root_rotation: (F, 3) rad, rotation vector of the root about the pivot
    root_translation: (F, 3) m, the displacement of the pivot
    joint_rotations: (F, J, 3) rad, rotation vector of each child relative to its parent, in the
        parent's reference axes, about the joint's reference position
    pivot: (3,) m, the root's reference pivot (the root segment's reference COM: root_translation is
        then its COM displacement). Zero variables are the reference pose.
    Returns rotations (F, S, 3, 3) and translations (F, S, 3) m: segment s moves a reference point x
    to R_s x + t_s. The root: x ↦ exp(r_root)(x − pivot) + pivot + t_root; the child c of p through
    joint j at x_j: x ↦ R_p (exp(r_j)(x − x_j) + x_j) + t_p, so R_c = R_p exp(r_j) and
    t_c = R_p (x_j − exp(r_j) x_j) + t_p. The parent and the child carry x_j to the same point.
    With a stretch (Stretch; sigma (F, K) its strains) the joints x_j inside a group are at their
    stretched reference positions (stretched_joints), and the rotations and translations are each
    segment's rigid part about them; affine gives the segments' own maps.
    """
    rr = np.asarray(root_rotation, dtype=np.float64).reshape(-1, 3)
    n_frames, s = rr.shape[0], skeleton.segment_count
    e = _exp(np.asarray(joint_rotations, dtype=np.float64).reshape(n_frames, skeleton.joint_count, 3))
    pivot = np.asarray(pivot, dtype=np.float64).reshape(3)
    rot = np.empty((n_frames, s, 3, 3))
    trans = np.empty((n_frames, s, 3))
    rot[:, skeleton.root] = _exp(rr)
    shift = np.asarray(root_translation, dtype=np.float64).reshape(-1, 3)
    trans[:, skeleton.root] = shift + pivot - rot[:, skeleton.root] @ pivot
    x = stretched_joints(skeleton, stretch, sigma, n_frames)                         # (J, 3) or (F, J, 3)
    offset = x - (e @ x[..., None])[..., 0]                                           # (F, J, 3): x_j − e_j x_j
    for level in skeleton.levels[1:]:             # a tree level at a time, the parents' done
        j, p = skeleton.joint_of_segment[level], skeleton.parents[level]
        rot[:, level] = rot[:, p] @ e[:, j]
        trans[:, level] = (rot[:, p] @ offset[:, j, :, None])[..., 0] + trans[:, p]
    return rot, trans


def stretched_joints(skeleton: Skeleton, stretch: Stretch | None, sigma, frames: int) -> np.ndarray:
    """The joints' reference positions under the strains: (J, 3) without a stretch, else (F, J, 3)."""
    if stretch is None or not stretch.count:
        return skeleton.joints
    sig = np.asarray(sigma, dtype=np.float64).reshape(frames, stretch.count)
    return skeleton.joints[None] + stretch.by_joint(sig)[..., None] * stretch.joint_shift[None]


def segment_coms(rotations: np.ndarray, translations: np.ndarray, reference_coms: np.ndarray) -> np.ndarray:
    """Segment COMs (F, S, 3) m: the reference COMs (S, 3) m moved by forward's rotations (F, S, 3, 3)
    and translations (F, S, 3) m."""
    return np.einsum("fsij,sj->fsi", rotations, np.asarray(reference_coms, np.float64)) + translations


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (3) with broadcasting: np.cross's values (the same products and
    differences) without its axis handling, which took most of its time on the articulated
    model's small per-segment arrays."""
    a, b = np.asarray(a), np.asarray(b)
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def motion(skeleton: Skeleton, pivot: np.ndarray, reference_coms: np.ndarray, q: np.ndarray,
           q_dot: np.ndarray, stretch: Stretch | None = None):
    """The articulated motion and its exact time derivative at any number of frames.

    q, q_dot: (F, 6 + 3J + K) variables [root rotation vector, root translation (of the pivot), joint
    rotation vectors, the stretch's strains (K = stretch.count, none without one)] and their time
    derivatives (rad, m, 1, rad/s, m/s, 1/s); pivot (3,), reference_coms (S, 3) m. Returns
    rotations (F, S, 3, 3), translations (F, S, 3) m (the rigid parts about the joints, forward's),
    COMs (F, S, 3) m, COM velocities (F, S, 3) m/s and angular velocities (F, S, 3) rad/s (world
    frame).
    """
    at = pose(skeleton, pivot, reference_coms, q, stretch)
    return at[:3] + rates(skeleton, pivot, q, q_dot, at, stretch)


def pose(skeleton: Skeleton, pivot: np.ndarray, reference_coms: np.ndarray, q: np.ndarray,
         stretch: Stretch | None = None) -> tuple:
    """What motion takes from q alone: (rotations, translations, COMs, the root's and the joints'
    left Jacobians (F, 3, 3), (F, J, 3, 3), and the segments' affine maps (A, b), affine's: the
    rotations and translations themselves without a stretch); rates adds the velocities, linear
    in q̇."""
    f, jn = q.shape[0], skeleton.joint_count
    jr = q[:, 6:6 + 3 * jn].reshape(f, jn, 3)
    sigma = q[:, 6 + 3 * jn:]
    rot, trans = forward(skeleton, q[:, :3], q[:, 3:6], jr, pivot, stretch, sigma)
    lin, off = affine(rot, trans, stretch, sigma)
    return rot, trans, segment_coms(lin, off, reference_coms), left_jacobian(q[:, :3]), \
        left_jacobian(jr), lin, off


def rates(skeleton: Skeleton, pivot: np.ndarray, q: np.ndarray, q_dot: np.ndarray, at: tuple,
          stretch: Stretch | None = None) -> tuple:
    """(COM velocities (F, S, 3), angular velocities (F, S, 3)) of motion at variables q with rates
    q_dot, from q's pose (pose's output). With a stretch, a strain rate's velocities are added
    (Stretch: its group's reference points move along its axis); the angular velocities are the
    rigid parts' (a stretch along a leg does not turn it)."""
    rot, trans, com, jl_root, jl_joint, lin, off = at
    f, jn = q.shape[0], skeleton.joint_count
    rrd, trd, jrd = q_dot[:, :3], q_dot[:, 3:6], q_dot[:, 6:6 + 3 * jn].reshape(f, jn, 3)
    # every joint's world turn rate R_p J_l(r_j) ṙ_j, and the velocity field it adds below the joint
    # (u + ω × y, about the joint's world position), summed down the tree by the (S, J) "below"
    # matrix: a segment's ω and u are the root's plus those of the joints above it
    w_root = (jl_root @ rrd[..., None])[..., 0]
    u_root = trd - cross(w_root, pivot + q[:, 3:6])
    delta = (rot[:, skeleton.joint_parent] @ (jl_joint @ jrd[..., None]))[..., 0]          # (F, J, 3)
    omega = w_root[:, None] + skeleton.below @ delta
    if stretch is None or not stretch.count:
        u = u_root[:, None] - skeleton.below @ cross(delta, joint_positions(skeleton, rot, trans))
        return u + cross(omega, com), omega
    p, c = skeleton.joint_parent, skeleton.joint_child
    x = stretched_joints(skeleton, stretch, q[:, 6 + 3 * jn:], f)                    # the pivots, stretched
    u = u_root[:, None] - skeleton.below @ cross(delta, (rot[:, p] @ x[..., None])[..., 0] + trans[:, p])
    # a strain rate moves every reference point x of its group by a_g (a_g · (x − o_g)) σ̇: a
    # segment's COM by R_s times its com_shift, and (through its pivot) a segment below joint j by
    # (R_p − R_c) times the joint's shift, summed down the tree as the turn rates are
    sd = q_dot[:, 6 + 3 * jn:]                                                     # (F, K) 1/s
    shift = stretch.by_joint(sd)[..., None] * stretch.joint_shift[None]            # (F, J, 3)
    via = ((rot[:, p] - rot[:, c]) @ shift[..., None])[..., 0]
    seg = np.flatnonzero(stretch.slot >= 0)
    vel = u + skeleton.below @ via + cross(omega, com)
    vel[:, seg] += sd[:, stretch.slot[seg], None] * (rot[:, seg] @ stretch.com_shift[seg][..., None])[..., 0]
    return vel, omega


def joint_positions(skeleton: Skeleton, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """World joint positions (F, J, 3) m: each reference joint moved by its parent segment's rotations
    (F, S, 3, 3) and translations (F, S, 3) m (forward's output)."""
    p = skeleton.joint_parent
    return np.einsum("fjik,jk->fji", rotations[:, p], skeleton.joints) + translations[:, p]


def com_jacobian(skeleton: Skeleton, root_rotation: np.ndarray, joint_rotations: np.ndarray,
                 rotations: np.ndarray, translations: np.ndarray, reference_coms: np.ndarray,
                 pivot: np.ndarray) -> sp.csr_matrix:
    """The Jacobian of the segment COMs with respect to forward's variables, all frames at once.

    root_rotation: (F, 3) rad; joint_rotations: (F, J, 3) rad; rotations (F, S, 3, 3) and
    translations (F, S, 3) m: forward's output at those variables; reference_coms: (S, 3) m;
    pivot: (3,) m, forward's pivot.
    Returns a CSR matrix (F·S·3, F·(6 + 3J)), m/rad and 1 (m/m): rows ordered (frame, segment, xyz),
    columns per frame [root_rotation (3), root_translation (3), joint_rotations (J·3)]. Frames are
    independent, so it is block-diagonal over frames.
    With ω = J_l(r) dr the world-frame rotation increment of a rotation vector r (left_jacobian),
    a point y moved by the root rotation turns about the moved pivot o = pivot + t_root, and one
    below joint j about the joint's world position o_j, with ω = R_p J_l(r_j) dr_j for the joint's
    parent rotation R_p: dy = ω × (y − o), i.e. the block −[y − o]_× (R_p) J_l(r).
    The sparsity pattern depends only on the skeleton and F (values that happen to be zero are kept).
    """
    root = skeleton.root
    rot = np.asarray(rotations, dtype=np.float64)
    n_frames, s = rot.shape[:2]
    jn = skeleton.joint_count
    cols = 6 + 3 * jn
    y = segment_coms(rot, translations, reference_coms)                              # (F, S, 3)
    o = rot[:, root] @ np.asarray(pivot, np.float64) + translations[:, root]          # (F, 3)
    root_block = -_skew(y - o[:, None]) @ left_jacobian(np.asarray(root_rotation, np.float64))[:, None]
    jr = np.asarray(joint_rotations, dtype=np.float64).reshape(n_frames, jn, 3)
    turn = rot[:, skeleton.joint_parent] @ left_jacobian(jr)                          # (F, J, 3, 3)
    jj, ss = np.nonzero(skeleton.moved_by())
    joint_block = -_skew(y[:, ss] - joint_positions(skeleton, rot, translations)[:, jj]) @ turn[:, jj]

    f = np.arange(n_frames)[:, None]
    rows, colz, vals = [], [], []

    def add(block, seg, col):
        """3×3 blocks (F, K, 3, 3) at segment rows seg (K,) and first variable columns col (K,)."""
        r = (f * s + seg)[..., None, None] * 3 + np.arange(3)[:, None]
        c = (f * cols + col)[..., None, None] + np.arange(3)[None, :]
        rr, cc = np.broadcast_arrays(r, c)
        rows.append(rr.ravel()), colz.append(cc.ravel()), vals.append(block.ravel())

    add(root_block, np.arange(s), np.zeros(s, np.int64))
    add(joint_block, ss, 6 + 3 * jj)
    rows.append(np.arange(n_frames * s * 3))                                  # root translation: I
    colz.append(np.broadcast_to(f[..., None] * cols + 3 + np.arange(3), (n_frames, s, 3)).ravel())
    vals.append(np.ones(n_frames * s * 3))
    return sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(colz))),
                         shape=(n_frames * s * 3, n_frames * cols)).tocsr()


# --------------------------------------------------------------------------------------------
# angular velocity and angular momentum
# --------------------------------------------------------------------------------------------

def _lift(rotvecs: np.ndarray, closed: bool, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vectors (F, S, 3) made continuous over frames, and the winding (S, 3) of a loop.

    Each rotation r = θu, θ ∈ [0, π], is also (θ + 2πk) u for any whole k: the axes are first made
    to agree between frames (a flipped axis, as log gives past θ = π, flips the sign of θ), then the
    signed angles are unwrapped (np.unwrap), all without a loop over frames; frame 0 takes the
    representation nearest to start (S, 3). closed: the loop's closing step (last frame -> frame 0)
    is unwrapped too, and the winding is the lifted vector it reaches minus frame 0's (a multiple
    of 2π along the axis; zero when not closed).
    """
    r = np.concatenate([rotvecs, rotvecs[:1]]) if closed else rotvecs
    n = r.shape[0]
    th = np.linalg.norm(r, axis=-1)
    valid = th > 1e-12
    idx = np.maximum.accumulate(np.where(valid, np.arange(n)[:, None], -1), axis=0)
    idx = np.where(idx < 0, np.argmax(valid, axis=0)[None], idx)             # no axis yet: the first one
    u = np.take_along_axis(r / np.where(valid, th, 1.0)[..., None], idx[..., None], axis=0)
    flips = np.where((u[1:] * u[:-1]).sum(axis=-1) < 0, -1.0, 1.0)
    sign = np.concatenate([np.ones((1,) + th.shape[1:]), flips]).cumprod(axis=0)
    phi = np.unwrap(sign * th, axis=0)
    phi += 2 * np.pi * np.round(((u[0] * start).sum(axis=-1) - phi[0]) / (2 * np.pi))
    lifted = phi[..., None] * (sign[..., None] * u)
    if not closed:
        return lifted, np.zeros(lifted.shape[1:])
    return lifted[:-1], lifted[-1] - lifted[0]


def angular_velocity(rotations: np.ndarray, basis: SplineBasis) -> np.ndarray:
    """World-frame angular velocity (F, S, 3) rad/s of rotations (F, S, 3, 3), from the same B-spline
    time derivative as the velocities (basis.derivative, F = basis.frames).

    Each segment's rotation is written R(t) = exp(r(t)) M(t) about a base M(t) = exp(Ω τ) B
    (τ = t − t₀) turning at a constant rate Ω; r is lifted to be continuous over frames (no 2π
    jumps), differentiated by the spline, and ω = J_l(r) ṙ + exp(r) Ω (left_jacobian).

    - Ω, the mean rate: the frame-to-frame rotation vectors log(R_{f+1} R_fᵀ) summed over the clip
      and divided by its duration. In a periodic clip the sum includes the closing step (last
      frame -> first) and is rounded to whole turns, so the base closes the loop too: a body that
      turns once per loop has no periodic r about a fixed base. A limb that only swings gets
      Ω = 0 in a loop (about 0 otherwise): a fixed base.
    - B, the centre of the swept range: exp(c) R(t₀), c the centre of the bounding box of the
      summed steps less Ω τ (r about frame 0, when the axis holds still); r starts at the lift of
      exp(−c) nearest to −c. So |r| stays below π for a swing under a turn, and below 2π (where J_l
      is singular and a lift with a moving axis jumps) for one under two turns. (The chordal mean
      was the first choice; it can lie outside a wide swing's arc.)

    A constant spin about a fixed axis is exact: r is constant. A lift that still winds over a
    loop has that winding removed as a linear drift of r before the periodic spline, and its
    rate added back.
    """
    rot = np.asarray(rotations, dtype=np.float64)
    t = basis.seconds
    if rot.shape[0] != basis.frames:
        raise ValueError(f"angular_velocity: {rot.shape[0]} frames of rotations, the basis has {basis.frames}")
    if rot.shape[0] < 2:
        return np.zeros(rot.shape[:2] + (3,))
    closed = basis.periodic
    tau = (t - t[0])[:, None, None]
    span = float(t[-1] - t[0]) + (_period_step(t) if closed else 0.0)
    ahead = np.concatenate([rot[1:], rot[:1]]) if closed else rot[1:]
    steps = _log(ahead @ np.swapaxes(rot[:ahead.shape[0]], -1, -2))         # (F or F − 1, S, 3) rad
    total = steps.sum(axis=0)
    if closed:
        size = np.linalg.norm(total, axis=-1, keepdims=True)
        whole = 2 * np.pi * np.round(size / (2 * np.pi))
        total = np.where(size > 0, total * whole / np.where(size > 0, size, 1.0), 0.0)
    rate = total / span                                                     # Ω, (S, 3) rad/s
    swept = np.concatenate([np.zeros_like(steps[:1]), np.cumsum(steps[:rot.shape[0] - 1], axis=0)])
    swept -= rate * tau
    centre = 0.5 * (swept.min(axis=0) + swept.max(axis=0))
    shift = _exp(centre)                             # exp(c) exp(Ω τ) R₀ = exp(exp(c) Ω τ) exp(c) R₀
    base, rate = shift @ rot[0], np.einsum("sij,sj->si", shift, rate)
    r, winding = _lift(_log(rot @ np.swapaxes(base, -1, -2) @ _exp(-rate[None] * tau)), closed, -centre)
    drift = winding / span
    r_dot = basis.derivative(r - drift[None] * tau, 1) + drift[None]
    return np.einsum("fsij,fsj->fsi", left_jacobian(r), r_dot) + np.einsum("fsij,sj->fsi", _exp(r), rate)


def angular_momentum(coms: np.ndarray, velocities: np.ndarray, rotations: np.ndarray,
                     angular_velocities: np.ndarray, masses: np.ndarray, inertia: np.ndarray) -> np.ndarray:
    """The body's angular momentum about its COM, (F, 3) kg·m²/s.

    coms: (F, S, 3) m and velocities (F, S, 3) m/s of the segment COMs; rotations (F, S, 3, 3) from
    the reference pose; angular_velocities: (F, S, 3) rad/s, world frame; masses: (S,) kg;
    inertia: (S, 3, 3) kg·m² about each segment's COM in the reference pose's world axes
    (MassModel.inertia).
    L = Σ_i m_i (c_i − c) × (v_i − v) + R_i I_i R_iᵀ ω_i, with c and v the mass-weighted body COM
    and its velocity.
    """
    m = np.asarray(masses, dtype=np.float64)
    c = np.asarray(coms, dtype=np.float64)
    v = np.asarray(velocities, dtype=np.float64)
    rot = np.asarray(rotations, dtype=np.float64)
    w = m / m.sum()
    arm = c - np.einsum("s,fsi->fi", w, c)[:, None]
    rel = v - np.einsum("s,fsi->fi", w, v)[:, None]
    orbital = np.einsum("s,fsi->fi", m, cross(arm, rel))
    body = np.einsum("fsji,fsj->fsi", rot, angular_velocities)           # Rᵀ ω
    spin = np.einsum("fsij,sjk,fsk->fi", rot, np.asarray(inertia, np.float64), body)
    return orbital + spin


def virtual_seams(pairs: np.ndarray, points: np.ndarray):
    """(unique pairs (P, 2), virtual points (P, 4, 4)): for each pair, the columns of
    V sqrt(diag(e)) with M = V diag(e) Vᵀ the moment matrix Σ [y; 1][y; 1]ᵀ of its points (the
    seams of articulated.build)."""
    if not len(pairs):
        return np.zeros((0, 2), np.int64), np.zeros((0, 4, 4))
    unique, which = np.unique(pairs, axis=0, return_inverse=True)
    homog = np.concatenate([points, np.ones((len(points), 1))], axis=1)        # (P', 4)
    moments = np.zeros((len(unique), 4, 4))
    np.add.at(moments, which.ravel(), homog[:, :, None] * homog[:, None, :])
    e, v = np.linalg.eigh(moments)
    return unique, np.swapaxes(v * np.sqrt(np.maximum(e, 0.0))[:, None, :], 1, 2)   # rows: virtual points
