"""`run --write rig`: the result as a live UsdSkel rig, our own over an unrigged target, or the
target's own rig driven by a new animation (fit_skinning, write_target_animation).

The written points P(t) (the model's result, whatever the model) become a skeleton, an
animation and a few blend shapes that UsdSkel's own skinning turns back into P(t):

1. **Influences:** each vertex's four largest blend weights (the articulated model's skinning
   band across segment boundaries, `geometry.deformation.blend_weights`), normalised.
2. **Joints:** one per segment. Per frame, the rigid motion of each segment from the bind pose
   (the target's rest points) to P(t), fitted by weighted least squares on those weights
   (`geometry.rigid.fit_groups`, each vertex counted once per influence, with its weight). Joint
   s sits at the weighted centroid c_s of its points at bind (its bind transform a translation),
   and moves with its fit: rotation R_s(t), origin R_s(t) c_s + t_s(t).
3. **Blend shapes:** linear blend skinning of the bind pose by those joints leaves a residual
   r(t) = P(t) − LBS(t), the motion the segments' rigid fits cannot carry (the deformation
   transfer's own bending inside a segment). UsdSkel applies blend shapes to the bind points
   before skinning, so the residual is taken back to the mesh's own space, δ(t) = (A(t) G)⁻¹ r(t)
   with A(t) each vertex's blended rotation and G the geomBindTransform, and written as its mean
   (weight 1 in every frame) plus components that each move one region of the mesh (weights per
   frame on the SkelAnimation; a shape's ``pointIndices`` name its region's vertices). The regions
   split each segment's vertices by k-means on the bind points (REGIONS_PER_SEGMENT); each region's
   components are the principal directions of its centred residual over the frames. All the
   regions' components are ranked by the squared residual each carries per byte it costs (its
   offsets and point indices, its weights, SHAPE_BYTES), and the rig keeps the fewest of that
   ranking that bring the skinned points within RIG_RMS (RMS, in every frame) and RIG_MAX (largest
   point) of the bounding-box diagonal of P, measured in skeleton space. With all of them the rig
   is exact. The residual is the transfer's detail, nearly full rank over the frames (horse ->
   camel: 15 whole-mesh components for the bounds), but local: most regions need a few
   components, so region shapes take about a third of the bytes of whole-mesh ones. Each
   component is scaled to the range of its weights, and their low end folded into the mean, so
   that every weight lies in [0, 1]: a shape key's slider range in DCCs (Blender's importer
   clamps other values).

The layer over the target makes the mesh's parent a ``SkelRoot`` and adds the ``Skeleton`` and
its ``SkelAnimation`` under it; on the mesh it applies ``SkelBindingAPI`` (joint influences,
geomBindTransform, the skeleton, the blend shapes) and gives ``points`` the bind pose as a default
value and ``extent`` one box holding every frame, so that the target's own time samples (a
transfer's point cache) are not used. Nothing is written per frame on the mesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

#: the skinned points' RMS and largest distance from the written points, of the bounding-box diagonal
RIG_RMS = 5e-4
RIG_MAX = 5e-3
#: joint influences per vertex (UsdSkel's usual, and what DCCs import)
MAX_INFLUENCES = 4
#: frames per block of the residual's passes (bounded temporaries)
BLOCK_FRAMES = 4
#: regions a segment's vertices are split into for the blend shapes (each shape moves one region)
REGIONS_PER_SEGMENT = 8
#: bytes a blend shape's prim costs beside its offsets, point indices and weights (the shapes' order)
SHAPE_BYTES = 256


@dataclass(frozen=True)
class RigFit:
    """A fitted rig (module docstring), in skeleton space (metres are the caller's units).

    indices, weights (V, 4): joint influences; pivots (S, 3): joint origins at bind;
    rotations (F, S, 3, 3) (column-vector convention) and origins (F, S, 3): each joint's world
    transform per frame; shape_points (K,) the vertices (n_k,) each blend shape moves (the mean's:
    every vertex) and shapes (K,) its offsets (n_k, 3) in the mesh's own space (the mean first);
    shape_segments (K,) the segment each shape's region lies in (−1: the mean); coefficients
    (F, K); rms, max: the skinned points' distance from the given points, of the diagonal, over
    the clip; frame_max, frame_rms (F,) the same per frame; diagonal: the
    bounding-box diagonal."""

    indices: np.ndarray
    weights: np.ndarray
    pivots: np.ndarray
    rotations: np.ndarray
    origins: np.ndarray
    shape_points: tuple
    shapes: tuple
    shape_segments: np.ndarray
    coefficients: np.ndarray
    rms: float
    max: float
    frame_max: np.ndarray
    frame_rms: np.ndarray
    diagonal: float

    def offsets(self, coefficients: np.ndarray) -> np.ndarray:
        """The shapes' sum (n, V, 3) in the mesh's space at the given weights (n, K)."""
        c = np.asarray(coefficients, dtype=np.float64)
        out = np.zeros((c.shape[0], self.indices.shape[0], 3))
        for k, (points, shape) in enumerate(zip(self.shape_points, self.shapes)):      # a loop over shapes
            out[:, points] += c[:, k, None, None] * np.asarray(shape, np.float64)[None]
        return out


def _influence(indices: np.ndarray, weights: np.ndarray, joints: int) -> sp.csr_matrix:
    """The influences (V, K) as a sparse (V, joints) weight matrix (duplicates summed)."""
    v, k = np.shape(indices)
    return sp.csr_matrix((np.asarray(weights, np.float64).ravel(), (np.repeat(np.arange(v), k),
                          np.asarray(indices, np.int64).ravel())), shape=(v, int(joints)))


def _blended(fits_rot, fits_trans, influence: sp.csr_matrix, frames, vertex_major: bool = False):
    """Per vertex, the blended linear part A (n, V, 3, 3) and offset b (n, V, 3) of the skinning
    at the given frames: one sparse product of the influences (V, J) with the joints' entries
    (J, n·9) and (J, n·3), not a gather of four 3 × 3s per vertex. vertex_major: as the product
    gives them, (V, n, 3, 3) and (V, n, 3), contiguous (einsum over them is about 5× faster)."""
    n, v, j = len(frames), influence.shape[0], influence.shape[1]
    rot = np.ascontiguousarray(np.asarray(fits_rot)[frames].transpose(1, 0, 2, 3)).reshape(j, n * 9)
    trans = np.ascontiguousarray(np.asarray(fits_trans)[frames].transpose(1, 0, 2)).reshape(j, n * 3)
    a, b = (influence @ rot).reshape(v, n, 3, 3), (influence @ trans).reshape(v, n, 3)
    return (a, b) if vertex_major else (a.transpose(1, 0, 2, 3), b.transpose(1, 0, 2))


def _regions(bind: np.ndarray, segments: np.ndarray, per_segment: int = REGIONS_PER_SEGMENT) -> np.ndarray:
    """(V,) region of each vertex: each segment's vertices (its dominant influence) split into at
    most per_segment regions by k-means on the bind points (seeded, so the same mesh gives the same
    regions), numbered from 0. A cluster k-means leaves empty is no region (its warning is not
    passed on: the labels are renumbered)."""
    import warnings

    from scipy.cluster.vq import kmeans2

    rng = np.random.default_rng(0)
    out = np.empty(segments.size, np.int64)
    count = 0
    for s in np.unique(segments):                                      # a loop over segments
        ids = np.flatnonzero(segments == s)
        k = min(int(per_segment), len(np.unique(bind[ids], axis=0)))       # no more than its distinct points
        labels = np.zeros(ids.size, np.int64)
        if k > 1:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)                 # "One of the clusters is empty"
                labels = np.unique(kmeans2(bind[ids], k, minit="++", seed=rng)[1], return_inverse=True)[1]
        out[ids] = count + labels
        count += int(labels.max()) + 1
    return out


def fit_rig(points: np.ndarray, bind: np.ndarray, blend, geom_bind: np.ndarray, *, rms: float = RIG_RMS,
            largest: float = RIG_MAX) -> RigFit:
    """The rig (module docstring) of points (F, V, 3) in skeleton space, from the bind points
    (V, 3) in the same space, the blend weights (V, S) sparse and geom_bind (3, 3), the linear
    part of the mesh-to-skeleton transform (column convention)."""
    from ..geometry.deformation import top_weights
    from ..geometry.rigid import fit_groups

    p = np.asarray(points)
    bind = np.asarray(bind, dtype=np.float64)
    f, v = p.shape[0], p.shape[1]
    s = sp.csr_matrix(blend).shape[1]
    indices, weights = top_weights(blend, MAX_INFLUENCES)
    influence = _influence(indices, weights, s)
    vert, slot = np.nonzero(weights > 0)
    fits = fit_groups(bind[vert], p, indices[vert, slot], groups=s, weights=weights[vert, slot],
                      residuals=False, points=vert)
    flat = p.reshape(-1, 3)
    diagonal = float(np.linalg.norm(flat.max(axis=0) - flat.min(axis=0)))
    g = np.asarray(geom_bind, dtype=np.float64)
    delta = np.empty((f, v * 3), dtype=np.float32)                     # the residual in the mesh's space
    for lo in range(0, f, BLOCK_FRAMES):                               # a loop over blocks of frames
        frames = np.arange(lo, min(lo + BLOCK_FRAMES, f))
        a, b = _blended(fits.rotations, fits.translations, influence, frames)
        r = np.asarray(p[frames], dtype=np.float64) - (np.einsum("nvij,vj->nvi", a, bind) + b)
        delta[frames] = np.linalg.solve(a @ g, r[..., None])[..., 0].reshape(frames.size, -1)
    mean = delta.mean(axis=0, dtype=np.float64)
    centred = delta                                                     # centred in place: one (F, 3V) array
    centred -= mean.astype(np.float32)
    region = _regions(bind, indices[:, 0])
    members = [np.flatnonzero(region == r) for r in range(int(region.max()) + 1)]
    columns = [(3 * ids[:, None] + np.arange(3)).ravel() for ids in members]
    spectra = []                                    # per region: its centred residual's principal directions
    for cols in columns:                            # over the frames (the eigenvectors of its (F, F) Gram)
        wide = centred[:, cols].astype(np.float64)
        lam, vec = np.linalg.eigh(wide @ wide.T)
        order = np.argsort(lam)[::-1]
        lam, vec = np.clip(lam[order], 0.0, None), vec[:, order]
        keep = lam > max(float(lam[0]), 1e-300) * 1e-12 if lam.size and lam[0] > 0 else np.zeros(lam.size, bool)
        spectra.append((lam[keep], vec[:, keep]))
    # every candidate shape (region, component) by the squared residual it carries per byte it costs
    # (offsets and point indices, a weight per frame, the prim): the rig keeps the best first
    cost = np.array([16.0 * ids.size + 4.0 * f + SHAPE_BYTES for ids in members])
    cand = [(lam[j] / cost[r], r, j) for r, (lam, _) in enumerate(spectra) for j in range(lam.size)]
    cand.sort(key=lambda c: (-c[0], c[1], c[2]))
    cand_region = np.array([c[1] for c in cand], dtype=np.int64)
    cache: dict = {}

    def components(n):
        # the first n candidates: per region the count k_r, its components (k_r, 3 n_r) and weights (F, k_r)
        # (Cᵀ u / √λ and C (Cᵀ u / √λ) = u √λ: no second pass over C), in float32 like C itself
        counts = np.bincount(cand_region[:n], minlength=len(members))
        out = []
        for r in np.flatnonzero(counts):
            k = int(counts[r])
            lam, vec = spectra[r]
            if cache.get(r, (0,))[0] < k:
                comps = (vec[:, :k].T.astype(np.float32) @ centred[:, columns[r]]) / np.sqrt(lam[:k]).astype(np.float32)[:, None]
                cache[r] = (k, comps)
            out.append((int(r), cache[r][1][:k], vec[:, :k] * np.sqrt(lam[:k])))
        return out

    def errors(n):
        parts = components(n)
        frame_max, frame_sq = np.zeros(f), np.zeros(f)
        for lo in range(0, f, BLOCK_FRAMES):
            frames = np.arange(lo, min(lo + BLOCK_FRAMES, f))
            a = _blended(fits.rotations, fits.translations, influence, frames, vertex_major=True)[0]
            left = centred[frames].astype(np.float64)                  # what the kept shapes leave
            for r, comps, coef in parts:
                left[:, columns[r]] -= coef[frames] @ comps.astype(np.float64)
            left = np.ascontiguousarray((left.reshape(frames.size, v, 3) @ g.T).transpose(1, 0, 2))
            y = np.einsum("vnij,vnj->vni", a, left)
            sq = np.einsum("vni,vni->vn", y, y)                            # (V, n) squared distances
            frame_max[frames] = np.sqrt(sq.max(axis=0))
            frame_sq[frames] = sq.mean(axis=0)
        return (parts, float(np.sqrt(frame_sq.mean())) / diagonal, frame_max / diagonal,
                np.sqrt(frame_sq) / diagonal)

    def good(n):
        out = errors(n)
        return (out[3].max() <= rms and out[2].max() <= largest) or n >= len(cand), out

    low, high = -1, 0                                   # the fewest candidates that meet both bounds:
    ok, best = good(0)                                  # double until they do, then bisect
    while not ok:
        low, high = high, min(len(cand), max(1, 2 * high))
        ok, best = good(high)
    while high - low > 1:
        mid = (low + high) // 2
        ok, out = good(mid)
        low, high, best = (low, mid, out) if ok else (mid, high, best)
    parts, r_rms, frame_max, frame_rms = best
    # weights in [0, 1]: c(t) comp = lo comp + (c(t) − lo)/(hi − lo) · (hi − lo) comp, with the
    # constant part folded into the mean. DCCs keep a shape key's value in its slider range
    # (Blender's importer: [0, 1], negative weights clamped to 0); UsdSkel's skinning is unchanged
    shape_points, shapes, coefficients, segments = [np.arange(v)], [], [np.ones((f, 1))], [-1]
    for r, comps, coef in parts:
        lo, hi = coef.min(axis=0), coef.max(axis=0)
        span = np.where(hi > lo, hi - lo, 1.0)
        mean[columns[r]] += lo @ comps.astype(np.float64)
        shapes.extend((comps * span.astype(np.float32)[:, None]).reshape(-1, members[r].size, 3))
        shape_points.extend([members[r]] * comps.shape[0])
        segments.extend([int(indices[members[r][0], 0])] * comps.shape[0])      # a region is in one segment
        coefficients.append((coef - lo) / span)
    shapes.insert(0, mean.reshape(v, 3).astype(np.float32))
    origins = np.einsum("fsij,sj->fsi", fits.rotations, fits.reference_centroids) + fits.translations
    return RigFit(indices, weights, fits.reference_centroids, fits.rotations, origins, tuple(shape_points),
                  tuple(shapes), np.asarray(segments, np.int64), np.concatenate(coefficients, axis=1), r_rms, float(frame_max.max()), frame_max,
                  frame_rms, diagonal)


def _matrix(rotation: np.ndarray, origin: np.ndarray):
    """Gf.Matrix4d (USD's row-vector convention) of x -> R x + o."""
    from pxr import Gf

    m = np.eye(4)
    m[:3, :3] = np.asarray(rotation, dtype=np.float64).T
    m[3, :3] = origin
    return Gf.Matrix4d(*m.ravel().tolist())


def write_rig(stage, mesh_path: str, fit: RigFit, joint_tokens, parents: np.ndarray, order: np.ndarray,
              time_codes, bind_local: np.ndarray, geom_bind, extent_local: np.ndarray,
              name: str = "RetargetRig") -> str:
    """Author fit (module docstring) over the mesh at mesh_path in the stage's edit target.

    joint_tokens (S,): UsdSkel joint paths in `order` (parents first); parents (S,) each joint's
    parent segment (−1: a root); order (S,): the segments in joint order; bind_local (V, 3): the
    bind points in the mesh's space; geom_bind: Gf.Matrix4d, the mesh-to-skeleton transform;
    extent_local (2, 3): a box in the mesh's space holding every frame. Returns the Skeleton's path."""
    from pxr import Gf, UsdGeom, UsdSkel, Vt
    from scipy.spatial.transform import Rotation

    mesh_prim = stage.GetPrimAtPath(mesh_path)
    root_path = mesh_prim.GetParent().GetPath()
    stage.OverridePrim(root_path).SetTypeName("SkelRoot")
    skel = UsdSkel.Skeleton.Define(stage, root_path.AppendChild(name))
    anim = UsdSkel.Animation.Define(stage, skel.GetPath().AppendChild("Animation"))
    order = np.asarray(order, dtype=np.int64)
    place = np.empty(order.size, np.int64)
    place[order] = np.arange(order.size)
    tokens = Vt.TokenArray([str(t) for t in joint_tokens])
    skel.CreateJointsAttr(tokens)
    anim.CreateJointsAttr(tokens)
    piv = fit.pivots[order]
    par = np.asarray(parents, dtype=np.int64)[order]
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([_matrix(np.eye(3), c) for c in piv]))
    rest_local = piv - np.where(par[:, None] >= 0, fit.pivots[np.maximum(par, 0)], 0.0)
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([_matrix(np.eye(3), c) for c in rest_local]))
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    rot, org = fit.rotations[:, order], fit.origins[:, order]
    has = par >= 0
    local_rot, local_pos = rot.copy(), org.copy()
    pr, po = fit.rotations[:, np.maximum(par, 0)], fit.origins[:, np.maximum(par, 0)]
    local_rot[:, has] = np.swapaxes(pr[:, has], -1, -2) @ rot[:, has]                        # R_pᵀ R_s
    local_pos[:, has] = np.einsum("fsji,fsj->fsi", pr[:, has], org[:, has] - po[:, has])      # R_pᵀ (o_s − o_p)
    quats = Rotation.from_matrix(local_rot.reshape(-1, 3, 3)).as_quat().reshape(rot.shape[0], -1, 4)
    leaf = {int(seg): str(tok).rsplit("/", 1)[-1] for seg, tok in zip(order, joint_tokens)}
    shape_names = Vt.TokenArray([f"{name}_{k:03d}_" + ("mean" if seg < 0 else leaf[int(seg)])
                                 for k, seg in enumerate(fit.shape_segments)])
    anim.CreateBlendShapesAttr(shape_names)
    t_attr, r_attr = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr()
    w_attr = anim.CreateBlendShapeWeightsAttr()
    anim.CreateScalesAttr().Set(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * len(tokens)))
    for i, t in enumerate(time_codes):
        time = float(t)
        t_attr.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(local_pos[i], dtype=np.float32)), time)
        r_attr.Set(Vt.QuatfArray([Gf.Quatf(float(q[3]), float(q[0]), float(q[1]), float(q[2])) for q in quats[i]]),
                   time)
        w_attr.Set(Vt.FloatArray.FromNumpy(np.ascontiguousarray(fit.coefficients[i], dtype=np.float32)), time)
    binding = UsdSkel.BindingAPI.Apply(mesh_prim)
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    joint_of = place[fit.indices]                                      # segment -> joint order (int64)
    binding.CreateJointIndicesPrimvar(False, fit.indices.shape[1]).Set(
        Vt.IntArray.FromNumpy(np.ascontiguousarray(joint_of.ravel(), dtype=np.int32)))
    binding.CreateJointWeightsPrimvar(False, fit.weights.shape[1]).Set(
        Vt.FloatArray.FromNumpy(np.ascontiguousarray(fit.weights.ravel(), dtype=np.float32)))
    binding.CreateGeomBindTransformAttr(geom_bind)
    targets = []
    for k, shape_name in enumerate(shape_names):
        shape = UsdSkel.BlendShape.Define(stage, mesh_prim.GetPath().AppendChild(str(shape_name)))
        shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(fit.shapes[k], dtype=np.float32)))
        if fit.shape_segments[k] >= 0:                                  # a region's shape: its points only
            shape.CreatePointIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(fit.shape_points[k], dtype=np.int32)))
        targets.append(shape.GetPath())
    binding.CreateBlendShapesAttr(shape_names)
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)
    mesh = UsdGeom.Mesh(mesh_prim)
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(bind_local, dtype=np.float32)))
    mesh.GetExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(extent_local, dtype=np.float32)))
    return str(skel.GetPath())


# ------------------------------------------------------------------ onto the target's own rig

#: block-coordinate sweeps over the joints (Dem Bones' transform update with the weights fixed)
SWEEPS = 12


def fit_skinning(points: np.ndarray, bind: np.ndarray, indices: np.ndarray, weights: np.ndarray, joints: int,
                 sweeps: int = SWEEPS) -> tuple[np.ndarray, np.ndarray]:
    """Rigid skinning transforms (rotations (F, J, 3, 3) column convention, translations (F, J, 3))
    that make linear blend skinning of bind (V, 3) with the given influences (V, K) reproduce
    points (F, V, 3), all in skeleton space: per joint, the weighted rigid fit (weights w²) of
    the bind points to what the other joints leave, (y − Σ_{k≠j} w_k (R_k x + t_k)) / w_j, swept
    over the joints (Le & Deng 2012's transform update with the weights held fixed)."""
    from ..geometry.rigid import fit_groups

    p = np.asarray(points, dtype=np.float64)
    x = np.asarray(bind, dtype=np.float64)
    f, v = p.shape[0], p.shape[1]
    idx = np.asarray(indices, dtype=np.int64)
    w = np.asarray(weights, dtype=np.float64)
    rot = np.broadcast_to(np.eye(3), (f, joints, 3, 3)).copy()
    trans = np.zeros((f, joints, 3))
    # the start: each joint's rigid fit to its own points, as if they moved with it alone
    dominant = idx[np.arange(v), np.argmax(w, axis=1)]
    first = fit_groups(x, p, dominant, groups=joints, residuals=False)
    rot[:], trans[:] = first.rotations, first.translations
    members = [np.nonzero((idx == j) & (w > 1e-6)) for j in range(joints)]     # (vertex, slot) per joint

    current = lbs(rot, trans, idx, w, x)
    for _ in range(sweeps):
        for j in range(joints):                                         # a loop over joints
            vert, slot = members[j]
            if not vert.size:
                continue
            wj = w[vert, slot]
            own = np.einsum("fij,nj->fni", rot[:, j], x[vert]) + trans[:, j][:, None, :]
            q = (p[:, vert] - current[:, vert] + wj[None, :, None] * own) / wj[None, :, None]
            fit = fit_groups(x[vert], q, np.zeros(vert.size, np.int64), groups=1, weights=wj ** 2, residuals=False)
            new = np.einsum("fij,nj->fni", fit.rotations[:, 0], x[vert]) + fit.translations[:, 0][:, None, :]
            current[:, vert] += wj[None, :, None] * (new - own)
            rot[:, j], trans[:, j] = fit.rotations[:, 0], fit.translations[:, 0]
    return rot, trans


def lbs(rot: np.ndarray, trans: np.ndarray, indices: np.ndarray, weights: np.ndarray, bind: np.ndarray) -> np.ndarray:
    """Linear blend skinning (F, V, 3) of bind (V, 3) by per-joint transforms (rot (F, J, 3, 3),
    trans (F, J, 3)) with influences (V, K), a block of BLOCK_FRAMES frames at a time (no
    (F, V, K, 3, 3) temporary)."""
    f = rot.shape[0]
    out = np.empty((f,) + np.shape(bind))
    influence = _influence(indices, weights, rot.shape[1])
    for lo in range(0, f, BLOCK_FRAMES):
        frames = np.arange(lo, min(lo + BLOCK_FRAMES, f))
        a, b = _blended(rot, trans, influence, frames)
        out[frames] = np.einsum("nvij,vj->nvi", a, bind) + b
    return out


def write_target_animation(stage, mesh_path: str, new_points_world: np.ndarray, time_codes) -> dict:
    """Drive a rigged target's own rig with the written points: fit its skinning transforms
    (fit_skinning, its own influences and bind pose), turn them into its SkelAnimation's joint
    transforms (local to each parent, through the bind transforms) and override that animation's
    translations, rotations and scales at the time codes in the stage's edit target, and widen the
    SkelRoot's authored extent to hold the points. Every mesh the animation drives follows it. Returns the report's `rig` block (the fit's error per frame,
    against the mean bone length)."""
    from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt
    from scipy.spatial.transform import Rotation

    from ..errors import StageError
    from .skel import bind_pose, queries, rig_of
    from .writing import widen_root_extent

    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(mesh_path))
    rig = rig_of(mesh)
    path = stage.GetRootLayer().identifier
    if rig is None or rig.animation is None:
        raise StageError("--write rig needs a skinned target with a SkelAnimation", path, mesh_path)
    if rig.blend_shapes or rig.interpolation != "vertex":
        raise StageError("--write rig onto a rig with blend shapes or a rigid (constant) binding is not supported "
                         "yet: write points", path, mesh_path)
    skel_query, query = queries(mesh, rig)
    skel = skel_query.GetSkeleton()
    tokens = [str(t) for t in skel.GetJointsAttr().Get()]
    order = [str(t) for t in (query.GetJointOrder() or tokens)]
    remap = np.array([tokens.index(t) for t in order], dtype=np.int64)
    n = query.GetNumInfluencesPerComponent()
    ji, jw = query.ComputeJointInfluences(Usd.TimeCode.Default())
    indices = remap[np.asarray(ji, dtype=np.int64).reshape(-1, n)]
    weights = np.asarray(jw, dtype=np.float64).reshape(-1, n)
    bind = bind_pose(mesh, np.asarray(mesh.GetPointsAttr().Get(Usd.TimeCode.Default()), dtype=np.float64))
    cache = UsdGeom.XformCache()
    skel_points = np.empty_like(np.asarray(new_points_world, dtype=np.float64))
    for i, t in enumerate(time_codes):
        cache.SetTime(Usd.TimeCode(float(t)))
        inv = np.linalg.inv(np.array(cache.GetLocalToWorldTransform(skel.GetPrim())))
        skel_points[i] = np.asarray(new_points_world[i], dtype=np.float64) @ inv[:3, :3] + inv[3, :3]
    rot, trans = fit_skinning(skel_points, bind, indices, weights, len(tokens))
    skinned = lbs(rot, trans, indices, weights, bind)
    error = np.linalg.norm(skinned - skel_points, axis=2)
    bind_xf = np.array([np.array(m) for m in skel.GetBindTransformsAttr().Get()])          # row convention
    parents = np.asarray(UsdSkel.Topology(Vt.TokenArray(tokens)).GetParentIndices(), dtype=np.int64)
    has = parents >= 0
    bones = np.linalg.norm(bind_xf[has, 3, :3] - bind_xf[parents[has], 3, :3], axis=1)
    bone = float(bones[bones > 0].mean()) if (bones > 0).any() else float(np.ptp(bind, axis=0).max())
    skin_row = np.zeros((rot.shape[0], len(tokens), 4, 4))
    skin_row[..., :3, :3] = np.swapaxes(rot, -1, -2)
    skin_row[..., 3, :3] = trans
    skin_row[..., 3, 3] = 1.0
    world = bind_xf[None] @ skin_row                                   # W = B S (row convention)
    local = world.copy()
    local[:, has] = world[:, has] @ np.linalg.inv(world[:, parents[has]])
    anim = UsdSkel.Animation(stage.GetPrimAtPath(rig.animation))
    anim_tokens = [str(t) for t in anim.GetJointsAttr().Get()]
    pick = np.array([tokens.index(t) for t in anim_tokens], dtype=np.int64)
    quats = Rotation.from_matrix(np.swapaxes(local[:, pick, :3, :3], -1, -2).reshape(-1, 3, 3)).as_quat()
    quats = quats.reshape(local.shape[0], pick.size, 4)
    t_attr, r_attr, s_attr = anim.GetTranslationsAttr(), anim.GetRotationsAttr(), anim.GetScalesAttr()
    for i, t in enumerate(time_codes):
        time = float(t)
        t_attr.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(local[i, pick, 3, :3], dtype=np.float32)), time)
        r_attr.Set(Vt.QuatfArray([Gf.Quatf(float(q[3]), float(q[0]), float(q[1]), float(q[2])) for q in quats[i]]),
                   time)
        s_attr.Set(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * pick.size), time)
    widen_root_extent(stage, mesh_path, time_codes, new_points_world)
    return {"animation": rig.animation, "skeleton": rig.skeleton, "joints": len(tokens), "influences": int(n),
            "bone_length": bone, "max_relative_to_bone": float(error.max() / bone),
            "frame_max_relative_to_bone": [float(e) for e in error.max(axis=1) / bone],
            "rms_relative_to_bone": float(np.sqrt((error ** 2).mean()) / bone),
            "units": "of the mean bone length at bind"}
