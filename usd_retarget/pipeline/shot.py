"""A run up to its model: read both bodies, segment, measure masses and COM curves, match segments, plan the travel and make the momentum goal."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from ..usd import schema
from ..errors import SegmentationError
from ..geometry.mesh import MeshAnimation, body_height_m
from ..usd.reading import read_subset_family
from ..segmentation.partition import Segmentation
from .options import RetargetOptions
from ..models.base import Shot, TravelPlan
from .stages import Timer, _located, analyse_animation, ground_of, segment_animation


#: how far the k of a target retimed by `transfer --retime froude` may differ from the run's own
RETIMED_TOLERANCE = 1e-3


def _read_pair(source_path, target_path, source_prim, target_prim, o: RetargetOptions):
    """Both animations on the run's timeline, and its retiming (motion.retime.Retime).

    Without --retime the target must share the source's frame times. With --retime froude the
    target is either on them (it is retimed here: retime.here) or already retimed by k (made by
    `transfer --retime froude`); the source is put on the retimed timeline too, so that both share
    their frame times from here on."""
    from ..errors import StageError
    from ..motion.retime import retime_of
    from ..usd.reading import read_animation

    source = read_animation(source_path, source_prim)
    target = read_animation(target_path, target_prim)
    if os.path.samefile(source.stage_path, target.stage_path) and source.prim_path == target.prim_path:
        raise StageError("is both the source and the target: nothing to retarget", target.stage_path,
                         target.prim_path)
    _warn_if_swapped(source, target)

    def same(times):
        return source.frame_count == target.frame_count and np.allclose(times, target.seconds, atol=1e-6)

    def mismatch(extra=""):
        return StageError(f"source has {source.frame_count} frames at {source.seconds[0]:g}..{source.seconds[-1]:g} s "
                          f"but the target {target.frame_count} at {target.seconds[0]:g}..{target.seconds[-1]:g} s; "
                          f"both must share their frame times (make the target with `usd-retarget transfer`){extra}",
                          target.stage_path, target.prim_path)

    retime = retime_of(o.retime, source, target, o.froude_length)
    if not retime.active:
        if not same(source.seconds):
            raise mismatch("; a target retimed by `transfer --retime froude` needs `run --retime froude`"
                           if source.frame_count == target.frame_count else "")
        return source, target, retime
    if same(source.seconds):                                 # on the source's timeline: retimed here
        retime = dataclasses.replace(retime, here=True)
        return retime.animation(source), retime.animation(target), retime
    k = ((target.seconds[-1] - target.seconds[0]) / (source.seconds[-1] - source.seconds[0])
         if source.frame_count == target.frame_count and source.frame_count > 1 else float("nan"))
    if not (abs(k / retime.k - 1.0) <= RETIMED_TOLERANCE and same(dataclasses.replace(retime, k=k).seconds(source.seconds))):
        raise mismatch(f", or the source's retimed by k = {retime.k:.6g} (--retime froude with the lengths "
                       f"{retime.length_source:.6g} and {retime.length_target:.6g} m); the target's is k = {k:.6g}: "
                       "give the lengths it was retimed with (--froude-length)")
    retime = dataclasses.replace(retime, k=float(k))         # the target's own k (its lengths were read as stored)
    return retime.animation(source), target, retime


def _warn_if_swapped(source, target) -> None:
    """A warning when the roles look swapped: the "source" was made by `usd-retarget transfer` from
    the "target" (its layer names the target as the transfer's source)."""
    import warnings

    from ..usd.reading import read_layer_data

    made_from = (read_layer_data(source.stage_path).get("inputs") or {}).get("source") or ""
    if made_from and os.path.exists(made_from) and os.path.samefile(made_from, target.stage_path):
        warnings.warn(f"{source.stage_path}: was made by `usd-retarget transfer` from the target "
                      f"{target.stage_path}: source and target look swapped", stacklevel=2)


def _rename_both(src_seg, tgt_seg, path: str | None, target):
    """--segment-names on both bodies: each name the map gives is renamed wherever it is; a name in
    neither body is refused. The target's names then avoid the other prims under its mesh (the
    layer authors its subsets there; a carried segmentation has the source's names)."""
    from ..segmentation.naming import avoid, read_names_map, rename_segments
    from ..usd.reading import other_child_names

    taken = other_child_names(target.stage_path, target.prim_path, schema.SEGMENT_FAMILY)
    if path:
        mapping = read_names_map(path)
        every = tuple(dict.fromkeys((*src_seg.names, *tgt_seg.names)))
        rename_segments(every, mapping, path, taken)               # unknown names: refused here

        def renamed(seg):
            mine = {k: v for k, v in mapping.items() if k in seg.names}
            return dataclasses.replace(seg, names=rename_segments(seg.names, mine, path))
        src_seg, tgt_seg = renamed(src_seg), renamed(tgt_seg)
    return src_seg, dataclasses.replace(tgt_seg, names=avoid(tgt_seg.names, taken))


def _segment_both(source, target, o: RetargetOptions):
    """Both bodies' segments: the source's, and the target's carried from them when a triangle
    correspondence exists (else its own, matched later by motion). Returns (src_seg, tgt_seg,
    target_to_source or None, pairing description)."""
    from ..segmentation.carry import carry_segmentation

    src_seg = segment_animation(source, o.segments, resegment=o.resegment)
    authored = None if o.resegment else read_subset_family(target.stage_path, target.prim_path, schema.SEGMENT_FAMILY)
    pairs, pairing = (None, "the target has its own authored segments") if authored is not None \
        else _correspondence_pairs(source, target)
    if pairs is None:
        tgt_seg = segment_animation(target, src_seg.count if o.segments is None else o.segments,
                                    resegment=o.resegment)
        return src_seg, tgt_seg, None, f"matched by motion ({pairing})"
    try:
        tgt_seg, target_to_source = carry_segmentation(src_seg, target.points, target.topology, pairs)
    except SegmentationError as exc:
        raise _located(exc, target) from None
    return src_seg, tgt_seg, target_to_source, f"carried ({pairing})"


def _analyse_both(source, target, src_seg, tgt_seg, target_to_source, pairing, o: RetargetOptions):
    """Masses and COM curves of both bodies; tiny carried target segments merged into neighbours."""
    kw = {"density": o.density, "voxel_size": o.voxel_size, "periodic": o.periodic, "com_method": o.com}
    src = analyse_animation(source, src_seg, **kw)
    ini = analyse_animation(target, tgt_seg, **kw)
    tiny = ini.mass.masses < MIN_SEGMENT_SHARE * ini.mass.total_mass
    if target_to_source is not None and tiny.any() and (~tiny).sum() >= 2:
        # a part far smaller on the target (the horse's tail segments on the camel's tail)
        # joins its neighbour: it adds nothing to the momenta and stiffens the problem
        from ..segmentation.carry import merge_segments

        merged_names = [tgt_seg.names[i] for i in np.flatnonzero(tiny)]
        tgt_seg, kept = merge_segments(tgt_seg, target.points, target.topology, tiny)
        target_to_source = target_to_source[kept]
        ini = analyse_animation(target, tgt_seg, **kw)
        pairing += f"; merged into neighbours, under {MIN_SEGMENT_SHARE:.1%} of the mass: {', '.join(merged_names)}"
    return src, ini, target_to_source, pairing


def _match(source, target, src, ini, carried_t2s, o: RetargetOptions):
    """Which source segment each target segment follows, and the segment weights w_i."""
    from ..segmentation.match import SegmentMatch, box_positions, match_segments

    src_seg, tgt_seg = src.segmentation, ini.segmentation
    src_box = box_positions(source.points, src.curves.com)
    tgt_box = box_positions(target.points, ini.curves.com)
    if carried_t2s is not None:                          # partners by construction; cost: box distance
        cost = np.linalg.norm(tgt_box[:, None] - src_box[None], axis=2)
        target_to_source = carried_t2s.copy()
        match = SegmentMatch(target_to_source.copy(), cost, "carried",
                             float(cost[np.arange(len(cost)), target_to_source].sum()))
    else:
        match = match_segments(source.points, source.topology, src_seg, target.points, target.topology, tgt_seg)
        target_to_source = match.target_to_source.copy()
        far = np.linalg.norm(tgt_box - src_box[target_to_source], axis=1) > NO_PARTNER_DISTANCE
        target_to_source[far] = -1                       # no segment goal where the bodies differ
    user = read_segment_mapping(o.mapping, src_seg.names, tgt_seg.names) if o.mapping else {"source": {}, "weight": {}}
    for name, j in user["source"].items():
        target_to_source[tgt_seg.names.index(name)] = j
    has_partner = target_to_source >= 0
    share = ini.mass.masses / ini.mass.total_mass
    authored_w = _authored_weights(target, tgt_seg) if not o.resegment else [None] * tgt_seg.count
    weights = np.array([share[i] if w is None else w for i, w in enumerate(authored_w)])
    for name, w in user["weight"].items():
        weights[tgt_seg.names.index(name)] = w
    weights = np.where(has_partner, weights, 0.0)
    pair_distance = {n: (float(np.linalg.norm(tgt_box[i] - src_box[target_to_source[i]]))
                         if has_partner[i] else None) for i, n in enumerate(tgt_seg.names)}
    return match, target_to_source, weights, pair_distance


def read_segment_mapping(path: str, source_names, target_names) -> dict:
    """JSON {target segment: source segment} or {target segment: {"source": s, "weight": w}}."""
    from ..errors import SegmentationError
    from ..segmentation.naming import read_json

    data = read_json(path)
    if not isinstance(data, dict):
        raise SegmentationError("must be a JSON object {target segment: source segment}", path)
    out = {"source": {}, "weight": {}}
    for tgt, val in data.items():
        if tgt not in target_names:
            raise SegmentationError(f"unknown target segment {tgt!r} (have {', '.join(target_names)})", path)
        src = val.get("source") if isinstance(val, dict) else val
        weight = val.get("weight") if isinstance(val, dict) else None
        if src is not None:
            if src not in source_names:
                raise SegmentationError(f"unknown source segment {src!r} for {tgt!r}", path)
            out["source"][tgt] = list(source_names).index(src)
        if weight is not None:
            if not isinstance(weight, (int, float)) or weight < 0:
                raise SegmentationError(f"weight of {tgt!r} must be a number >= 0", path)
            out["weight"][tgt] = float(weight)
    return out


def _authored_weights(anim: MeshAnimation, seg: Segmentation):
    """retarget:weight values authored on the subsets (None where not authored)."""
    from ..usd.reading import read_subset_attribute

    return read_subset_attribute(anim.stage_path, anim.prim_path, schema.SEGMENT_FAMILY, seg.names,
                                 schema.WEIGHT)


def _correspondence_pairs(source: MeshAnimation, target: MeshAnimation):
    """Triangle pairs [source, target] that put both bodies' segments in the same place, and how
    they were found: the same faces (identity), the transfer that made the target (its
    correspondence cache, named in the target's customLayerData, with a matching key), or
    (None, reason)."""
    import os

    from ..usd.reading import read_layer_data
    from ..transfer.correspondence import Correspondence

    if source.topology.same_as(target.topology):
        n = source.topology.triangle_count
        return np.stack([np.arange(n), np.arange(n)], axis=1), "same faces"
    data = read_layer_data(target.stage_path)
    key = data.get("correspondenceKey")
    cache = (data.get("options") or {}).get("cache")
    if not key or not cache:
        return None, "the target does not come from `usd-retarget transfer`"
    if not os.path.isabs(cache):
        cache = os.path.join(os.path.dirname(target.stage_path), cache)
    if not os.path.exists(cache):
        return None, f"the transfer's correspondence {cache} is gone"
    try:
        corr = Correspondence.load(cache)
    except (OSError, ValueError, KeyError):
        return None, f"the transfer's correspondence {cache} cannot be read"
    pairs = corr.pairs
    if corr.key != key:
        return None, f"the correspondence {cache} was recomputed since the target was made"
    if (len(pairs) == 0 or pairs[:, 0].max() >= source.topology.triangle_count
            or pairs[:, 1].max() >= target.topology.triangle_count):
        return None, "the transfer's correspondence does not fit these meshes"
    return pairs, f"transfer correspondence {os.path.basename(cache)}"


#: a target segment has no partner when the matched source segment's mean COM lies further than
#: this from its own, in body-box units (segmentation.match.box_positions)
NO_PARTNER_DISTANCE = 0.2


#: a carried target segment lighter than this share of the body joins its neighbour
MIN_SEGMENT_SHARE = 0.002


def _travel_plan(src, ini, source, target, mode: str, retime=None) -> TravelPlan:
    """--travel: keep the target's own travel, the source's scaled by the body heights (by k²,
    the lengths' ratio, on a Froude-retimed timeline), or none."""
    vs, vt = src.curves.travel, ini.curves.travel
    if mode == "keep":
        new = vt.velocity
    elif mode == "source":
        new = vs.velocity * (retime.velocity_factor if retime is not None and retime.active
                             else body_height_m(target) / max(body_height_m(source), 1e-300))
    else:
        new = np.zeros(3)
    return TravelPlan(mode, vs, vt, np.asarray(new, np.float64))


def _momentum_problem(src, ini, target, target_to_source, weights, plan: TravelPlan, o: RetargetOptions,
                      retime=None):
    """The paper's J on the motion about the travel path: goals from the source's velocities
    about its travel (times k², on a Froude-retimed timeline: motion.retime), the target's COMs
    about its own."""
    from ..motion.splines import SplineBasis
    from ..models.momentum import MomentumProblem, goal_momenta

    has_partner = target_to_source >= 0
    v_src = src.curves.velocity - plan.source.velocity[None, None, :]
    if retime is not None and retime.active:
        v_src = v_src * retime.velocity_factor
    p_goal, P_goal = goal_momenta(v_src, src.mass.masses, ini.mass.masses,
                                  np.where(has_partner, target_to_source, 0), mode=o.goal)
    m = ini.mass.masses
    own = ini.curves.momentum - m[None, :, None] * plan.target.velocity[None, None, :]
    p_goal[:, ~has_partner] = own[:, ~has_partner]                   # own motion, weight 0
    x0 = ini.curves.com - plan.target.offset()[:, None, :]
    basis = SplineBasis.of(target.seconds, ini.curves.periodic)
    return MomentumProblem.build(basis, m, p_goal, P_goal, x0, ini.segmentation.adjacency, c=o.c,
                                 weights=weights, epsilon=o.epsilon, seconds=target.seconds,
                                 offset_bound=o.offset, speed_factors=tuple(o.speed_factors),
                                 names=ini.segmentation.names)


def target_ground(shot: Shot):
    """The target's Ground (ground_of); when it has no contacts, its flight frames and segment
    contacts are the source's, carried through the segment match."""
    g = ground_of(shot.target, shot.target_segments)
    if not g.contact.any():
        sg = ground_of(shot.source, shot.source_segments)
        carried = np.zeros_like(g.contact)
        t2s = shot.target_to_source
        has = t2s >= 0
        carried[:, has] = sg.contact[:, t2s[has]]
        g = dataclasses.replace(g, contact=carried, flight=sg.flight)
    return g


def build_shot(source_path: str, target_path: str, options: RetargetOptions, *, source_prim: str | None = None,
               target_prim: str | None = None, timer: Timer | None = None, say=None) -> Shot:
    """`run` up to its model: read both stages, segment both bodies, measure masses and COM curves,
    match the segments, plan the travel and make the momentum goal (timed as the stages read,
    segment, mass_and_curves and match)."""
    o = options
    timer = timer or Timer()
    say = say or (lambda text: None)
    with timer("read"):
        source, target, retime = _read_pair(source_path, target_path, source_prim, target_prim, o)
    say(f"read: source {source.frame_count} x {source.vertex_count}, target {target.frame_count} x {target.vertex_count}")
    with timer("segment"):
        src_seg, tgt_seg, carried_t2s, pairing = _segment_both(source, target, o)
        src_seg, tgt_seg = _rename_both(src_seg, tgt_seg, o.segment_names, target)
    say(f"segment: source {src_seg.count}, target {tgt_seg.count} segments, {pairing}")
    with timer("mass_and_curves"):
        src, ini, carried_t2s, pairing = _analyse_both(source, target, src_seg, tgt_seg, carried_t2s, pairing, o)
    say(f"mass: source {src.mass.total_mass:.3f} kg, target {ini.mass.total_mass:.3f} kg")
    with timer("match"):
        match, target_to_source, weights, pair_distance = _match(source, target, src, ini, carried_t2s, o)
        plan = _travel_plan(src, ini, source, target, o.travel, retime)
        new_travel = plan.target.with_velocity(plan.new_velocity).offset()       # (F, 3) since frame 0
        goal = _momentum_problem(src, ini, target, target_to_source, weights, plan, o, retime)
    return Shot(source, target, src_seg, ini.segmentation, src, ini, target_to_source, weights, plan, new_travel,
                goal, match=match, pairing=pairing, pair_distance=pair_distance, retime=retime)


def momentum_problem_for(source_path: str, target_path: str, options: RetargetOptions | None = None, *,
                         source_prim: str | None = None, target_prim: str | None = None):
    """The steps of `run` up to the optimisation: the MomentumProblem a run would solve (for
    benchmarks and scripts). Returns (problem, travel plan)."""
    shot = build_shot(source_path, target_path, options or RetargetOptions(), source_prim=source_prim,
                      target_prim=target_prim)
    return shot.goal, shot.plan
