"""The method end to end: read → transfer → segment → mass → curves → optimise → deform → write."""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from . import schema
from .errors import RetargetError, SegmentationError
from . import articulated as _art
from .mesh import MeshAnimation, highest, lowest as lowest_points
from .reading import read_subset_family
from .writing import check_output_path
from .deformation import DEFAULT_METHOD as DEFAULT_DEFORM
from .kinematics import DEFAULT_COM_METHOD
from .objective import DEFAULT_C, DEFAULT_EPSILON, DEFAULT_OFFSET, DEFAULT_SPEED_FACTORS
from .optimisation import DEFAULT_METHOD as DEFAULT_SOLVER
from .segmentation import DEFAULT_METHOD, Segmentation, from_face_labels, segment


class Timer:
    """Seconds per named stage, in the order the stages ran, and optionally a progress bar.

    stages: with progress, the names of the top-level stages expected; a tqdm bar on stderr then
    counts them, naming the stage that runs (a nested stage shows as "outer/inner"). It appears
    once a run has taken a second, and is cleared at the end or on an error.
    `Timer.observer`, when set, is called as observer(name, start, end) on the perf_counter
    clock as each stage ends (tests/benchmarks/bench_scale.py takes each stage's peak RSS so).
    """

    observer = None

    def __init__(self, progress: bool = False, stages=(), desc: str = "run"):
        self.seconds: dict[str, float] = {}
        self._open: list[str] = []
        self._bar = None
        if progress and stages:
            from tqdm import tqdm

            self._bar = tqdm(total=len(stages), desc=desc, unit="stage", leave=False, delay=1.0,
                             bar_format="{desc}: {n_fmt}/{total_fmt} stages [{elapsed}] {postfix}")
            self._stop = threading.Event()
            threading.Thread(target=self._tick, daemon=True).start()

    def _tick(self) -> None:
        """Redraw the bar every second (the elapsed time and the stage running)."""
        while not self._stop.wait(1.0):
            bar = self._bar
            if bar is None:
                return
            bar.refresh()

    def __call__(self, name: str):
        timer = self

        class _Block:
            def __enter__(self):
                timer._open.append(name)
                if timer._bar is not None:
                    timer._bar.set_postfix_str("/".join(timer._open), refresh=False)
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                t1 = time.perf_counter()
                timer.seconds[name] = timer.seconds.get(name, 0.0) + t1 - self.t0
                timer._open.pop()
                if timer._bar is not None and exc[0] is not None:
                    timer.close()                        # an error: its one line alone on stderr
                elif timer._bar is not None and not timer._open:
                    timer._bar.update(1)
                if Timer.observer is not None:
                    Timer.observer(name, self.t0, t1)

        return _Block()

    def close(self) -> None:
        if self._bar is not None:
            self._stop.set()
            bar, self._bar = self._bar, None
            bar.close()


def _located(exc: RetargetError, anim: MeshAnimation) -> RetargetError:
    """The same error, naming the animation's file and prim when it did not already."""
    if exc.path:
        return exc
    return type(exc)(exc.what, anim.stage_path, anim.prim_path)


def segment_animation(anim: MeshAnimation, k: int | None = None, method: str = DEFAULT_METHOD,
                      resegment: bool = False, family: str = schema.SEGMENT_FAMILY,
                      **options) -> Segmentation:
    """The animation's segments: an authored `family` as given (validated), else a new segmentation."""
    try:
        existing = None if resegment else read_subset_family(anim.stage_path, anim.prim_path, family)
        if existing is not None:
            names, labels = existing
            return from_face_labels(anim.points, anim.topology, labels, names=names)
        return segment(anim.points, anim.topology, k, method, **options)
    except SegmentationError as exc:
        raise _located(exc, anim) from None


def segment_summary(seg: Segmentation) -> dict:
    """Report figures of a segmentation."""
    return {
        "count": int(seg.count),
        "method": seg.method,
        "selection": seg.selection,
        "names": list(seg.names),
        "faces_per_segment": {n: int(c) for n, c in zip(seg.names, seg.face_counts)},
        "frames_used": [int(f) for f in seg.frames_used],     # empty: the method saw every frame
        "rigid_fit_residual": float(seg.rigid_residual),
        "rigid_fit_residual_percent": 100.0 * float(seg.rigid_residual),
        "segment_residuals": {n: float(r) for n, r in zip(seg.names, seg.segment_residuals)},
        "adjacency": [[seg.names[a], seg.names[b]] for a, b in np.asarray(seg.adjacency).reshape(-1, 2)],
    }


@dataclass(frozen=True)
class StageResult:
    """What a single-stage command produced: the output path, its report and timings."""

    output: str | None
    report: dict
    timings: dict = field(default_factory=dict)


def _layer_for(anim: MeshAnimation, output: str, delta_only: bool, inputs: dict, options: dict):
    """The OverrideLayer over anim's stage, with its metadata and stamp; use it in a with block,
    so that a streamed layer's temporary file goes when the write fails."""
    from .writing import OverrideLayer

    layer = OverrideLayer(anim.stage_path, output, delta_only=delta_only)
    layer.set_metadata(anim)
    layer.stamp(inputs, options)
    return layer


def write_segmentation(layer, anim: MeshAnimation, seg: Segmentation) -> list[str]:
    """Author seg under the animation's mesh in layer; returns the subset paths."""
    from .writing import write_segments

    return write_segments(layer.stage, anim.prim_path, seg.face_labels, seg.names,
                          adjacency=seg.adjacency, residuals=seg.segment_residuals)


def segment_stage(stage_path: str, output: str, *, prim: str | None = None, k: int | None = None,
                  method: str = DEFAULT_METHOD, resegment: bool = False, delta_only: bool = False,
                  force: bool = False, progress: bool = False) -> StageResult:
    """`usd-retarget segment`: segments of an animated mesh, written as a layer over the stage.
    progress: a bar over the stages on stderr."""
    from .reading import read_animation

    timer = Timer(progress, ("read", "segment", "write"), "segment")
    with timer("read"):
        anim = read_animation(stage_path, prim)
    options = {"segments": k, "method": method, "resegment": resegment, "delta_only": delta_only}
    check_output_path(output, inputs=[anim.stage_path], force=force)
    with timer("segment"):
        seg = segment_animation(anim, k, method, resegment)
    with timer("write"), _layer_for(anim, output, delta_only, {"stage": anim.stage_path}, options) as layer:
        write_segmentation(layer, anim, seg)
        out = layer.save(force=force)
    report = {"stage": anim.stage_path, "prim": anim.prim_path, "output": out,
              "segments": segment_summary(seg), "timings": timer.seconds}
    timer.close()
    return StageResult(out, report, timer.seconds)


def load_markers(markers_path, source_rest, target_rest):
    """Marker pairs (m, 2): from a JSON file, else named markers authored on both rest stages
    (retarget:markerNames / retarget:markerIndices, paired by name), else None."""
    from .markers import load_marker_json, pair_named_markers, validate_markers
    from .reading import read_markers

    if markers_path:
        pairs = load_marker_json(markers_path)
        return validate_markers(pairs, source_rest.vertex_count, target_rest.vertex_count,
                                path=str(markers_path)), str(markers_path)
    src = read_markers(source_rest.stage_path, source_rest.prim_path)
    tgt = read_markers(target_rest.stage_path, target_rest.prim_path)
    if src is None or tgt is None:
        return None, None
    pairs = pair_named_markers(src[0], src[1], tgt[0], tgt[1], path=target_rest.stage_path)
    where = f"{source_rest.stage_path} + {target_rest.stage_path} ({schema.MARKER_NAMES})"
    return validate_markers(pairs, source_rest.vertex_count, target_rest.vertex_count, path=where), where


def prepare_correspondence(source_path: str, source_rest_path: str | None, target_rest_path: str,
                           markers_path: str | None, cache: str, *, source_prim: str | None = None) -> dict:
    """The transfer's correspondence alone, saved to `cache` for the transfers that reuse it
    (`batch` computes one per rest-mesh pair and markers). Returns {"cache", "key", "seconds"}."""
    from .reading import read_animation, read_rest
    from .transfer import compute_correspondence

    t0 = time.perf_counter()
    source_rest = (read_rest(source_rest_path) if source_rest_path
                   else first_frame_rest(read_animation(source_path, source_prim)))
    target_rest = read_rest(target_rest_path)
    markers, where = load_markers(markers_path, source_rest, target_rest)
    corr = compute_correspondence(source_rest.points, source_rest.topology.triangles, target_rest.points,
                                  target_rest.topology.triangles, markers, markers_path=where)
    corr.save(cache)
    return {"cache": str(cache), "key": corr.key, "seconds": time.perf_counter() - t0}


def first_frame_rest(anim: MeshAnimation):
    """The animation's first frame as a RestMesh (the source rest when none is given)."""
    from .mesh import RestMesh

    return RestMesh(points=np.asarray(anim.points[0], dtype=np.float64), topology=anim.topology,
                    meters_per_unit=anim.meters_per_unit, kilograms_per_unit=anim.kilograms_per_unit,
                    up_axis=anim.up_axis, prim_path=anim.prim_path, stage_path=anim.stage_path)


def default_cache_path(output: str, source_rest, target_rest) -> str:
    """Correspondence cache beside the output, named after the two rest stages.

    The file stores the correspondence key (sha256 of both rest meshes, the markers and the
    options); a file whose key does not match is recomputed and replaced.
    """
    import os

    def stem(p):
        return os.path.splitext(os.path.basename(p))[0]

    folder = os.path.dirname(os.path.abspath(output))
    return os.path.join(folder, f"{stem(source_rest.stage_path)}__{stem(target_rest.stage_path)}"
                                ".correspondence.npz")


def transfer_stage(source_path: str, source_rest_path: str | None, target_rest_path: str, output: str, *,
                   markers_path: str | None = None, source_prim: str | None = None,
                   source_rest_prim: str | None = None, target_rest_prim: str | None = None,
                   cache: str | None | bool = None, preview: str | None = None,
                   progress: bool = True, force: bool = False, ground: bool = True) -> StageResult:
    """`usd-retarget transfer`: a complete target animation stage by deformation transfer.

    Without a source rest stage the source animation's first frame is the source rest pose.
    With ground (the default) the target is then placed on the source's ground
    (ground.grounded_offsets; the report's `ground` block).
    """
    from .errors import TopologyError
    from .reading import read_animation, read_rest
    from .transfer import transfer_animation
    from .writing import check_output_path, write_animation_stage

    inputs = {"source": source_path, "source_rest": source_rest_path, "target_rest": target_rest_path,
              "markers": markers_path}
    out = check_output_path(output, inputs=[v for v in inputs.values() if v], force=force)
    timer = Timer()
    with timer("read"):
        source = read_animation(source_path, source_prim)
        source_rest = (read_rest(source_rest_path, source_rest_prim) if source_rest_path
                       else first_frame_rest(source))
        target_rest = read_rest(target_rest_path, target_rest_prim)
    if source_rest.vertex_count != source.vertex_count:
        raise TopologyError(f"source rest mesh has {source_rest.vertex_count} points but the animation "
                            f"{source.stage_path} ({source.prim_path}) has {source.vertex_count}",
                            source_rest.stage_path, source_rest.prim_path)
    if not source_rest.topology.same_as(source.topology):
        raise TopologyError(f"source rest mesh faces differ from the animation's "
                            f"({source.stage_path} {source.prim_path})",
                            source_rest.stage_path, source_rest.prim_path)
    markers, markers_where = load_markers(markers_path, source_rest, target_rest)
    if cache is None or cache is True:
        cache = default_cache_path(out, source_rest, target_rest)
    with timer("transfer"):
        result = transfer_animation(source.points, source_rest, target_rest, markers,
                                    cache=cache or None, progress=progress, markers_path=markers_where,
                                    up_axis=target_rest.up_axis)
    ground_report = None
    if ground:
        with timer("ground"):
            points, ground_report = _grounded(source, source_rest, target_rest, result)
        result = dataclasses.replace(result, points=points)
    options = {"markers": markers_where, "cache": cache or "",
               "correspondence_method": result.correspondence.method,
               "placement_scale": result.placement_scale, "ground": bool(ground)}
    with timer("write"):
        write_animation_stage(out, target_rest.stage_path, target_rest.prim_path, result.points,
                              source.time_codes, source.time_codes_per_second, None, target_rest,
                              inputs=inputs, options=options, force=force,
                              extra_layer_data={"correspondenceKey": result.correspondence.key})
    if preview:
        with timer("preview"):
            from .preview import contact_sheet

            contact_sheet(source.points, source.topology.triangles, result.points,
                          target_rest.topology.triangles, preview, up_axis=target_rest.up_axis)
    report = {"output": out, "inputs": inputs, "cache": cache or None, **result.summary(),
              "ground": ground_report, "timings": timer.seconds}
    return StageResult(out, report, timer.seconds)


def _grounded(source: MeshAnimation, source_rest, target_rest, result) -> tuple[np.ndarray, dict]:
    """The transferred points put on the source's ground, and the report's figures: the source's
    ground (one segment: the whole body), and the target's lowest point above it before and after.
    The points are result.points itself, moved in place (no second clip-sized array)."""
    from .ground import carry_contacts, grounded_offsets

    g = ground_of(source)
    carried = carry_contacts(g.points, source_rest.topology.triangles, target_rest.topology.triangles,
                             result.correspondence.pairs, target_rest.vertex_count)
    offsets = grounded_offsets(source.points, g, result.points, carried, source.seconds, result.placement_scale)
    mpu = source.meters_per_unit

    def lowest(p):
        clearance = (lowest_points(p, g.up) - g.height) * mpu
        return [float(clearance.min()), float(clearance.max())]

    before = lowest(result.points)
    points = result.points                               # the transfer's own float64 array: moved in place
    points += offsets[:, None, :]
    return points, {"height": float(g.height * mpu), "belt_speed": float(np.linalg.norm(g.belt) * mpu),
                    "contact_frames": g.contact_frames, "flight_frames": g.flight_frames,
                    "source_lowest": lowest(source.points), "target_lowest_before": before,
                    "target_lowest_after": lowest(points), "units": "m above the ground"}


# ------------------------------------------------------------------------------------- analysis

@dataclass(frozen=True)
class Analysis:
    """A body's segments, masses and COM curves (the physical analysis of one animation)."""

    animation: MeshAnimation
    segmentation: Segmentation
    mass: object           # mass.MassModel
    curves: object         # kinematics.ComCurves


def analyse_animation(anim: MeshAnimation, seg: Segmentation, *, density: float = 1000.0,
                      total_mass: float | None = None, voxel_size: float | None = None,
                      periodic: bool | None = None, mass_method: str = "voxel",
                      com_method: str | None = None) -> Analysis:
    """Masses by voxel counting at the first frame, then COM curves through every frame (SI units).

    com_method: kinematics.COM_METHODS ("carried", the physical-truth rule, by default)."""
    from .kinematics import DEFAULT_COM_METHOD, com_curves
    from .mass import segment_masses

    points_m = anim.points_m
    try:
        mass = segment_masses(anim.frame_m(0), anim.topology, seg.triangle_labels, voxel_size=voxel_size,
                              density=density, total_mass=total_mass, method=mass_method,
                              segment_count=seg.count)
    except RetargetError as exc:
        raise _located(exc, anim) from None
    curves = com_curves(points_m, anim.topology.triangles, seg.triangle_labels, mass, anim.seconds,
                        periodic=periodic, method=com_method or DEFAULT_COM_METHOD)
    return Analysis(anim, seg, mass, curves)


def write_analysis(layer, analysis: Analysis, subset_paths, *, prefix: str = "",
                   weights=None, com_scope: str | None = None) -> None:
    """Author masses, COM/velocity/momentum curves and the usdview trajectories of an analysis."""
    from .writing import write_body_physics, write_com_curves, write_segment_physics

    anim, mass, curves = analysis.animation, analysis.mass, analysis.curves
    mpu = anim.meters_per_unit
    units = {"meters_per_unit": mpu, "kilograms_per_unit": anim.kilograms_per_unit}
    times = anim.time_codes
    if not prefix:
        write_body_physics(layer.stage, anim.prim_path, times, total_mass=mass.total_mass,
                           density=mass.density, volume=mass.exact_volume, voxel_volume=mass.voxel_volume,
                           voxel_size=mass.voxel_size, com=curves.body_com / mpu,
                           velocity=curves.body_velocity, momentum=curves.body_momentum, **units)
        write_segment_physics(layer.stage, subset_paths, times, masses=mass.masses, volumes=mass.volumes,
                              voxel_counts=mass.voxel_counts, density=mass.density,
                              principal_moments=mass.principal_moments,
                              principal_axes=mass.principal_axes, com=curves.com / mpu,
                              velocity=curves.velocity, acceleration=curves.acceleration,
                              momentum=curves.momentum, weights=weights, **units)
        write_com_curves(layer.stage, anim.prim_path, times, curves.com / mpu, curves.body_com / mpu,
                         periodic=curves.periodic, names=analysis.segmentation.names,
                         scope_name=com_scope)
    else:
        write_body_physics(layer.stage, anim.prim_path, times, total_mass=mass.total_mass,
                           density=mass.density, com=curves.body_com / mpu,
                           momentum=curves.body_momentum, prefix=prefix)
        write_segment_physics(layer.stage, subset_paths, times, com=curves.com / mpu,
                              momentum=curves.momentum, prefix=prefix)


def mass_summary(analysis: Analysis) -> dict:
    m, c, seg = analysis.mass, analysis.curves, analysis.segmentation
    ex = m.exact
    speed = c.speed
    return {
        "units": {"mass": "kg", "volume": "m^3", "speed": "m/s"},
        "method": m.method,
        "density": float(m.density),
        "voxel_size": float(m.voxel_size),
        "total_mass": float(m.total_mass),
        "exact_volume": float(ex.volume),
        "voxel_volume": float(m.voxel_volume),
        "voxel_volume_error": float(m.volume_error),
        "mass_sum_error": float(abs(m.masses.sum() - m.total_mass) / max(m.total_mass, 1e-300)),
        "surface": {"closed": bool(ex.closed), "boundary_edges": int(ex.boundary_edges),
                    "nonmanifold_edges": int(ex.nonmanifold_edges), "holes": int(ex.holes),
                    "holes_closed_for_volume": bool(ex.holes_closed), "notes": list(ex.messages)},
        "segments": {n: {"mass": float(m.masses[k]), "volume": float(m.volumes[k]),
                         "voxel_count": int(m.voxel_counts[k]),
                         "com_speed_range": [float(speed[:, k].min()), float(speed[:, k].max())]}
                     for k, n in enumerate(seg.names)},
        "com_speed_range": [float(speed.min()), float(speed.max())],
        "body_com_speed_range": [float(c.body_speed.min()), float(c.body_speed.max())],
        "periodic": bool(c.periodic),
        "com_method": c.method,
        "closure_max": float(np.linalg.norm(c.closure, axis=-1).max()) if c.closure is not None else 0.0,
    }


def analyze_stage(stage_path: str, output: str, *, prim: str | None = None, k: int | None = None,
                  density: float = 1000.0, total_mass: float | None = None,
                  voxel_size: float | None = None, periodic: bool | None = None,
                  resegment: bool = False, delta_only: bool = False, force: bool = False,
                  com_method: str | None = None, progress: bool = False) -> StageResult:
    """`usd-retarget analyze`: segments (if missing), masses and COM curves as a layer over the stage.
    progress: a bar over the stages on stderr."""
    from .reading import read_animation

    timer = Timer(progress, ("read", "segment", "mass_and_curves", "write"), "analyze")
    with timer("read"):
        anim = read_animation(stage_path, prim)
    options = {"segments": k, "density": density, "total_mass": total_mass, "voxel_size": voxel_size,
               "periodic": periodic, "resegment": resegment, "delta_only": delta_only, "com": com_method}
    check_output_path(output, inputs=[anim.stage_path], force=force)
    with timer("segment"):
        seg = segment_animation(anim, k, resegment=resegment)
    with timer("mass_and_curves"):
        analysis = analyse_animation(anim, seg, density=density, total_mass=total_mass,
                                     voxel_size=voxel_size, periodic=periodic, com_method=com_method)
    with timer("write"), _layer_for(anim, output, delta_only, {"stage": anim.stage_path}, options) as layer:
        paths = write_segmentation(layer, anim, seg)
        write_analysis(layer, analysis, paths)
        out = layer.save(force=force)
    report = {"stage": anim.stage_path, "prim": anim.prim_path, "output": out,
              "segments": segment_summary(seg), "mass": mass_summary(analysis), "timings": timer.seconds}
    timer.close()
    return StageResult(out, report, timer.seconds)


# ------------------------------------------------------------------------------------ ground

def ground_of(anim: MeshAnimation, seg: Segmentation | None = None, **tolerances):
    """ground.analyse_ground on an animation and its segments (loop and drift detected); without
    segments, the whole body is one."""
    from .ground import analyse_ground
    from .kinematics import loop_of
    from .rigid import vertex_labels_from_triangles

    if seg is None:
        labels, count = np.zeros(anim.vertex_count, np.int64), 1
    else:
        labels = vertex_labels_from_triangles(anim.triangles, seg.triangle_labels, anim.vertex_count)
        count = seg.count
    loop = loop_of(anim.points, anim.seconds)
    return analyse_ground(anim.points, anim.seconds, anim.up_index, labels, count, loops=loop.loops,
                          drift=loop.velocity if loop.drifting else None, **tolerances)


def _ground_motion(anim: MeshAnimation, points: np.ndarray, ground) -> dict:
    """Ground figures of one motion against a ground analysis: skate, penetration, stance float
    (m), the body COM's ballistic residual in flight (g) and support_inside (share of frames)."""
    from .com import body_moments
    from .ground import ballistic_residual, figures, support_inside
    from .kinematics import co_moving_loop

    loops, drifting = co_moving_loop(points, anim.seconds)
    _, body_com = body_moments(points, anim.triangles)
    out = figures(points, ground, anim.meters_per_unit)
    out["ballistic_residual"] = ballistic_residual(body_com, anim.seconds, ground, periodic=loops and not drifting,
                                                   meters_per_unit=anim.meters_per_unit)
    out["support_inside"] = support_inside(body_com, ground)
    return out


def ground_summary(anim: MeshAnimation, seg: Segmentation, ground, after: np.ndarray | None = None,
                   planting=None) -> dict:
    """The report's `ground` block: the analysis, and the motion's figures before (and after)."""
    mpu = anim.meters_per_unit
    timeline = {name: "".join("#" if c else "." for c in ground.contact[:, k])
                for k, name in enumerate(seg.names) if ground.contact[:, k].any()}
    out = {
        "units": {"height": "m", "belt_speed": "m/s", "skate": "m per frame", "penetration": "m",
                  "ballistic_residual": "g", "support_inside": "share of frames with 3+ support corners"},
        "height": float(ground.height * mpu),
        "up_axis": "XYZ"[ground.up],
        "belt_velocity": (ground.belt * mpu).tolist(),
        "belt_speed": float(np.linalg.norm(ground.belt) * mpu),
        "contact_frames": ground.contact_frames,
        "flight_frames": ground.flight_frames,
        "flight_time_codes": [float(t) for t in anim.time_codes[ground.flight]],
        "contact_points": int(ground.points.nnz),
        "tolerances": {"height": float(ground.tolerances["height"] * mpu),
                       "speed": float(ground.tolerances["speed"] * mpu),
                       "min_points": ground.tolerances["min_points"]},
        "timeline": timeline,
        "before": _ground_motion(anim, anim.points, ground),
    }
    if after is not None:
        out["after"] = _ground_motion(anim, after, ground)
    if planting is not None:
        v = planting.velocity * mpu
        out["travel_velocity"] = v.tolist()
        out["travel_speed"] = float(np.linalg.norm(v))
    return out


def ground_stage(stage_path: str, output: str, *, prim: str | None = None, k: int | None = None,
                 plant: bool = False, resegment: bool = False, delta_only: bool = False, force: bool = False,
                 height_tolerance: float | None = None, speed_tolerance: float | None = None,
                 progress: bool = False) -> StageResult:
    """`usd-retarget ground`: contacts, flight frames and support polygons as a layer over the
    stage; with plant, the in-place clip made to travel on its planted feet (ground.plant).
    progress: a bar over the stages on stderr."""
    from . import ground as _ground
    from .reading import read_animation
    from .writing import write_ground

    timer = Timer(progress, ("read", "segment", "ground", "write"), "ground")
    with timer("read"):
        anim = read_animation(stage_path, prim)
    options = {"segments": k, "plant": plant, "resegment": resegment, "delta_only": delta_only,
               "height_tolerance": height_tolerance, "speed_tolerance": speed_tolerance}
    check_output_path(output, inputs=[anim.stage_path], force=force)
    with timer("segment"):
        seg = segment_animation(anim, k, resegment=resegment)
    tolerances = {name: value for name, value in (("height_tolerance", height_tolerance),
                                                  ("speed_tolerance", speed_tolerance)) if value is not None}
    with timer("ground"):
        ground = ground_of(anim, seg, **tolerances)
        planting = _ground.plant(anim.points, anim.seconds, ground) if plant else None
        points = anim.points + planting.offsets[:, None, :] if plant else anim.points
    with timer("write"), _layer_for(anim, output, delta_only, {"stage": anim.stage_path}, options) as layer:
        paths = write_segmentation(layer, anim, seg)
        if plant:
            layer.set_points(anim, points)
        write_ground(layer.stage, anim.prim_path, anim.time_codes, ground, paths, points,
                     offsets=planting.offsets if plant else None, meters_per_unit=anim.meters_per_unit)
        out = layer.save(force=force)
    report = {"stage": anim.stage_path, "prim": anim.prim_path, "output": out,
              "segments": segment_summary(seg),
              "ground": ground_summary(anim, seg, ground, points if plant else None, planting),
              "timings": timer.seconds}
    timer.close()
    return StageResult(out, report, timer.seconds)


# ------------------------------------------------------------------------------------ retarget

@dataclass(frozen=True)
class RetargetResult:
    """The outcome of `usd-retarget run`: the optimised target animation and its figures.

    points: (frames, vertices, 3) float64 optimised target points, world space, stage units
    optimisation: optimisation.OptimisationResult (scipy vocabulary: x, success, message, nit, fun)
    output: the written layer (None when nothing was written)
    report: the JSON-able figures
    """

    points: np.ndarray
    source: Analysis
    initial: Analysis
    optimised_curves: object
    match: object
    optimisation: object
    output: str | None
    report: dict


def _rms(a: np.ndarray) -> float:
    """sqrt(mean over frames of the squared norm), for (F, 3) or (F, S, 3) (mean over segments too)."""
    a = np.asarray(a)
    return float(np.sqrt(np.mean(np.sum(a ** 2, axis=-1))))


def momentum_errors(goal_total, goal_segment, total, segment) -> dict:
    """RMS over frames of the momentum difference from the goal, absolute (kg·m/s) and relative."""
    t_rms, s_rms = _rms(goal_total - total), _rms(goal_segment - segment)
    return {"total_rms": t_rms, "segment_rms": s_rms,
            "total_relative": t_rms / max(_rms(goal_total), 1e-300),
            "segment_relative": s_rms / max(_rms(goal_segment), 1e-300)}


def motion_figures(curves, height_m: float) -> dict:
    """Movement amplitude and COM speeds of an animation (the paper's observation)."""
    com = curves.com
    amplitude = np.linalg.norm(com.max(axis=0) - com.min(axis=0), axis=-1)     # (S,) m
    speed = curves.speed
    return {"mean_com_speed": float(speed.mean()), "max_com_speed": float(speed.max()),
            "body_com_speed_mean": float(curves.body_speed.mean()),
            "amplitude_mean": float(amplitude.mean()),
            "amplitude_relative_to_height": float(amplitude.mean() / max(height_m, 1e-300)),
            "speed_relative_to_height": float(speed.mean() / max(height_m, 1e-300))}


def _height_m(anim: MeshAnimation) -> float:
    """The body's height in metres: its extent along the up axis, averaged over the frames (a
    property of the body, not of the pose the clip starts in)."""
    up = anim.up_index
    return float((highest(anim.points, up) - lowest_points(anim.points, up)).mean()) * anim.meters_per_unit


def read_segment_mapping(path: str, source_names, target_names) -> dict:
    """JSON {target segment: source segment} or {target segment: {"source": s, "weight": w}}."""
    import json

    from .errors import SegmentationError

    try:
        with open(path) as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise SegmentationError("no such file", path) from None
    except (OSError, ValueError) as exc:
        raise SegmentationError(f"not valid JSON ({exc})", path) from None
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
    from .reading import read_subset_attribute

    return read_subset_attribute(anim.stage_path, anim.prim_path, schema.SEGMENT_FAMILY, seg.names,
                                 schema.WEIGHT)


def _correspondence_pairs(source: MeshAnimation, target: MeshAnimation):
    """Triangle pairs [source, target] that put both bodies' segments in the same place, and how
    they were found: the same faces (identity), the transfer that made the target (its
    correspondence cache, named in the target's customLayerData, with a matching key), or
    (None, reason)."""
    import os

    from .reading import read_layer_data
    from .transfer import Correspondence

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
#: this from its own, in body-box units (segmentation.box_positions)
NO_PARTNER_DISTANCE = 0.2

#: a carried target segment lighter than this share of the body joins its neighbour
MIN_SEGMENT_SHARE = 0.002

#: the re-measured momentum error and the optimiser's may differ by this fraction
AGREEMENT = 0.05


def _agreement(after: dict, optimiser: dict, goal_rms: float) -> dict:
    """Whether the written mesh's momentum errors agree with the optimiser's within AGREEMENT.

    Each of total_rms and segment_rms: |after − optimiser| ≤ AGREEMENT × max(optimiser,
    1 % of the goal's RMS momentum) (the floor keeps a near-zero optimum from demanding
    agreement to rounding)."""
    out = {"tolerance": AGREEMENT}
    ok = True
    for name in ("total_rms", "segment_rms"):
        ref = max(optimiser[name], 0.01 * goal_rms)
        diff = abs(after[name] - optimiser[name]) / max(ref, 1e-300)
        out[name] = float(diff)
        ok &= diff <= AGREEMENT
    out["agree"] = bool(ok)
    return out


def segment_motion_table(names, t2s, src_names, src_curves, ini_curves, after_curves) -> dict:
    """The paper's observation per segment pair: mean COM speed (m/s) and path size (m, the
    diagonal of the COM path's box) of the source segment, the initial and the optimised target."""
    def figures(curves, i):
        com = curves.com[:, i]
        return {"speed": float(curves.speed[:, i].mean()),
                "path": float(np.linalg.norm(com.max(axis=0) - com.min(axis=0)))}

    table = {}
    for i, name in enumerate(names):
        j = int(t2s[i])
        table[name] = {"source_segment": src_names[j] if j >= 0 else None,
                       "source": figures(src_curves, j) if j >= 0 else None,
                       "initial": figures(ini_curves, i), "optimised": figures(after_curves, i)}
    return table


#: --travel: what travel the optimised target has (kinematics.Travel)
TRAVEL_MODES = ("keep", "source", "none")


@dataclass(frozen=True)
class RetargetOptions:
    """Every choice of `usd-retarget run`, with the documented defaults (frozen: one value per run).

    segments: K (None: automatic); c: weight of the segment term; epsilon: ε of the length band;
    offset: δ of the offset constraint (inf: off); speed_factors: (low, high) of the default
    speed bounds (objective.MomentumProblem.build); method: optimisation.METHODS key;
    goal: objective.GOAL_MODES; travel: TRAVEL_MODES — "keep" the target's own travel, "source"
    the source's scaled by the ratio of body heights, "none" in place; density kg/m³;
    voxel_size m (None: automatic); periodic: None (detect, in the co-moving frame), True/False;
    mapping: JSON path {target segment: source segment}; deform: deformation.METHODS key;
    rings: blend band half-width; com: kinematics.COM_METHODS key; resegment: ignore authored
    segment families; solver: extra options of the optimiser, as (name, value) pairs;
    delta_only: write only the overrides; allow_unconverged: write the layer even when the run
    did not converge. ground: the ground terms at all (ground.constraints): skate, penetration,
    ballistic each on by default when contacts are found, balance off; skate_tolerance m per
    frame; ballistic_weight of the free-fall term (ground.ballistic_term). The splitting takes
    the ground's blocks itself (splitting.solve_admm); small ground problems, and one it has not
    settled, go to the cone solver (optimisation._admm).
    model: "com" (free segment COMs, the default) or "articulated" (articulated module: joint
    rotations as the variables, with angular momentum); angular_weight, max_edge_change (relative),
    max_joint_change (rad), seam_weight, blend_width (of the body height) and joint_limits (a JSON
    path) are its options,
    documented there. The articulated model leaves the ground's constraints out.
    """

    segments: int | None = None
    c: float = DEFAULT_C
    epsilon: float = DEFAULT_EPSILON
    offset: float = DEFAULT_OFFSET
    speed_factors: tuple = DEFAULT_SPEED_FACTORS
    method: str = DEFAULT_SOLVER
    goal: str = "velocity"
    travel: str = "keep"
    density: float = 1000.0
    voxel_size: float | None = None
    periodic: bool | None = None
    mapping: str | None = None
    deform: str = DEFAULT_DEFORM
    rings: int = 3
    com: str = DEFAULT_COM_METHOD
    resegment: bool = False
    solver: tuple = ()
    delta_only: bool = False
    allow_unconverged: bool = False
    ground: bool = True
    skate: bool = True
    penetration: bool = True
    ballistic: bool = True
    balance: bool = False
    skate_tolerance: float = 0.005
    ballistic_weight: float = 0.1
    model: str = "com"
    angular_weight: float = _art.DEFAULT_ANGULAR_WEIGHT
    joint_limits: str | None = None
    max_joint_change: float = _art.MAX_JOINT_CHANGE
    max_edge_change: float = _art.MAX_EDGE_CHANGE
    seam_weight: float = _art.SEAM_WEIGHT
    blend_width: float = _art.BLEND_WIDTH

    def __post_init__(self):
        from .deformation import METHODS as DEFORM_METHODS
        from .kinematics import COM_METHODS
        from .objective import GOAL_MODES
        from .optimisation import METHODS

        for name, value, allowed in (("method", self.method, tuple(METHODS)), ("goal", self.goal, GOAL_MODES),
                                     ("travel", self.travel, TRAVEL_MODES), ("com", self.com, COM_METHODS),
                                     ("deform", self.deform, tuple(DEFORM_METHODS)),
                                     ("model", self.model, MODELS)):
            if value not in allowed:
                raise ValueError(f"RetargetOptions: {name} must be one of {', '.join(allowed)}, got {value!r}")
        lo, hi = self.speed_factors
        if not (0 <= lo <= 1 <= hi):
            raise ValueError(f"RetargetOptions: speed_factors must be (low <= 1, high >= 1), got {self.speed_factors}")
        if isinstance(self.solver, dict):
            object.__setattr__(self, "solver", tuple(sorted(self.solver.items())))

    def replace(self, **changes) -> "RetargetOptions":
        import dataclasses

        return dataclasses.replace(self, **changes)

    def stamp(self) -> dict:
        """The options as stamped into the output layer (JSON values)."""
        import dataclasses

        out = dataclasses.asdict(self)
        out["speed_factors"] = list(self.speed_factors)
        out["solver"] = {k: v for k, v in self.solver}
        for k in ("offset", "epsilon", "c"):
            if not np.isfinite(out[k]):
                out[k] = str(out[k])
        return out


def _read_pair(source_path, target_path, source_prim, target_prim):
    from .errors import StageError
    from .reading import read_animation

    source = read_animation(source_path, source_prim)
    target = read_animation(target_path, target_prim)
    if source.frame_count != target.frame_count or not np.allclose(source.seconds, target.seconds, atol=1e-6):
        raise StageError(f"source has {source.frame_count} frames at {source.seconds[0]:g}..{source.seconds[-1]:g} s "
                         f"but the target {target.frame_count} at {target.seconds[0]:g}..{target.seconds[-1]:g} s; "
                         "both must share their frame times (make the target with `usd-retarget transfer`)",
                         target.stage_path, target.prim_path)
    return source, target


def _segment_both(source, target, o: RetargetOptions):
    """Both bodies' segments: the source's, and the target's carried from them when a triangle
    correspondence exists (else its own, matched later by motion). Returns (src_seg, tgt_seg,
    target_to_source or None, pairing description)."""
    from .segmentation import carry_segmentation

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
        from .segmentation import merge_segments

        merged_names = [tgt_seg.names[i] for i in np.flatnonzero(tiny)]
        tgt_seg, kept = merge_segments(tgt_seg, target.points, target.topology, tiny)
        target_to_source = target_to_source[kept]
        ini = analyse_animation(target, tgt_seg, **kw)
        pairing += f"; merged into neighbours, under {MIN_SEGMENT_SHARE:.1%} of the mass: {', '.join(merged_names)}"
    return src, ini, target_to_source, pairing


def _match(source, target, src, ini, carried_t2s, o: RetargetOptions):
    """Which source segment each target segment follows, and the segment weights w_i."""
    from .segmentation import SegmentMatch, box_positions, match_segments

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


@dataclass(frozen=True)
class TravelPlan:
    """The travel of both bodies and the one the optimised target gets (m/s, kinematics.Travel)."""

    mode: str
    source: object
    target: object
    new_velocity: np.ndarray

    def summary(self, after_velocity) -> dict:
        def vec(v):
            v = np.asarray(v, np.float64)
            return {"velocity": [float(a) for a in v], "speed": float(np.linalg.norm(v))}
        return {"units": "m/s", "mode": self.mode, "source": vec(self.source.velocity),
                "target_before": vec(self.target.velocity), "requested": vec(self.new_velocity),
                "target_after": vec(after_velocity)}


def _travel_plan(src, ini, source, target, mode: str) -> TravelPlan:
    """--travel: keep the target's own travel, the source's scaled by the body heights, or none."""
    vs, vt = src.curves.travel, ini.curves.travel
    if mode == "keep":
        new = vt.velocity
    elif mode == "source":
        new = vs.velocity * (_height_m(target) / max(_height_m(source), 1e-300))
    else:
        new = np.zeros(3)
    return TravelPlan(mode, vs, vt, np.asarray(new, np.float64))


def _momentum_problem(src, ini, target, target_to_source, weights, plan: TravelPlan, o: RetargetOptions):
    """The paper's J on the motion about the travel path: goals from the source's velocities
    about its travel, the target's COMs about its own."""
    from .kinematics import SplineBasis
    from .objective import MomentumProblem, goal_momenta

    has_partner = target_to_source >= 0
    v_src = src.curves.velocity - plan.source.velocity[None, None, :]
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


def _ground_problem(problem, source, target, src_seg, tgt_seg, target_to_source, plan, new_travel,
                    o: RetargetOptions):
    """The problem with the ground constraints of the target's contacts (ground.constraints).

    When the target has no contacts, its flight frames and segment contacts are the source's,
    carried through the segment match (skate then has no points to hold; penetration and the
    ballistic flight still apply). Returns (problem, the target's Ground)."""
    from . import ground as _ground
    from .rigid import vertex_labels_from_triangles

    g = _target_ground(source, target, src_seg, tgt_seg, target_to_source)
    vlab = vertex_labels_from_triangles(target.triangles, tgt_seg.triangle_labels, target.vertex_count)
    cons = _ground.constraints(problem, g, target.points_m, vlab, path_before=plan.target.offset(),
                               path_after=new_travel, skate=o.skate, penetration=o.penetration,
                               balance=o.balance, skate_tolerance=o.skate_tolerance,
                               meters_per_unit=target.meters_per_unit)
    term = _ground.ballistic_term(problem, g, target.seconds, weight=o.ballistic_weight) if o.ballistic else None
    return dataclasses.replace(problem, extra=tuple(cons), extra_terms=(term,) if term is not None else ()), g


def _target_ground(source, target, src_seg, tgt_seg, target_to_source):
    """The target's Ground (ground_of); when it has no contacts, its flight frames and segment
    contacts are the source's, carried through the segment match."""
    g = ground_of(target, tgt_seg)
    if not g.contact.any():
        sg = ground_of(source, src_seg)
        carried = np.zeros_like(g.contact)
        has = target_to_source >= 0
        carried[:, has] = sg.contact[:, target_to_source[has]]
        g = dataclasses.replace(g, contact=carried, flight=sg.flight)
    return g


def _run_ground_report(target, tgt_seg, g, new_points, problem, opt, o: RetargetOptions) -> dict:
    """The report's `ground` block of a run: the target's ground, its motion's figures before and
    after measured on the written mesh, and each ground constraint's worst normalised violation
    in the optimiser's model (≤ 0: met). `enforced` says whether the model held the ground at
    all: the articulated model only measures it."""
    out = ground_summary(target, tgt_seg, g, new_points)
    out["enforced"] = o.model == "com"
    z0, z = (problem.operator.coefficients(x).ravel() for x in (problem.x0, opt.x))
    out["constraints"] = {c.name: float(np.max(c.violation(z), initial=-np.inf)) for c in problem.extra}
    out["terms"] = {t.name: {"before": t.value(z0), "after": t.value(z)} for t in problem.extra_terms}
    out["options"] = {"skate": o.skate, "penetration": o.penetration, "ballistic": o.ballistic,
                      "balance": o.balance, "skate_tolerance": o.skate_tolerance,
                      "ballistic_weight": o.ballistic_weight}
    return out


MODELS = ("com", "articulated")


@dataclass(frozen=True)
class ArticulatedRun:
    """What the articulated model adds to a run: its problem, the initial and optimised transforms,
    the solve, and the figures of the report's `skeleton` and `angular_momentum` blocks."""

    problem: object
    before: tuple
    result: object
    source_L: np.ndarray
    target_L: np.ndarray
    weights: object                       # (V, S) sparse blend weights the mesh is skinned with
    change_bounds: np.ndarray             # (J,) rad: each joint's bound (articulated.joint_change_bounds)


def _segment_fits(anim: MeshAnimation, seg: Segmentation):
    """Each segment's rigid fit from the first frame (rigid.RigidFits, metres) and the vertex labels."""
    from .rigid import fit_groups, vertex_labels_from_triangles

    vlab = vertex_labels_from_triangles(anim.triangles, seg.triangle_labels, anim.vertex_count)
    return fit_groups(anim.frame_m(0), anim.points_m, vlab, groups=seg.count, residuals=False), vlab


def _articulated(source, target, src, ini, src_seg, tgt_seg, target_to_source, weights, plan, problem,
                 o: RetargetOptions) -> ArticulatedRun:
    """The articulated model's problem on the run's goals (articulated module docstring), solved."""
    from . import articulated as art
    from .kinematics import SplineBasis
    from .deformation import blend_weights
    from .skeleton import _lift, _log, forward, joint_positions, skeleton_from_segments

    from .errors import OptionError

    if source.frame_count != target.frame_count:
        raise OptionError(f"--model articulated needs the same frame count in the source ({source.frame_count}, "
                          f"{source.stage_path}) and the target ({target.frame_count})", target.stage_path,
                          target.prim_path)
    fits_t, vlab = _segment_fits(target, tgt_seg)
    rot_t, trans_t = fits_t.rotations, fits_t.translations
    rot_s = _segment_fits(source, src_seg)[0].rotations
    skel = skeleton_from_segments(target.points_m, vlab, tgt_seg.adjacency, ini.mass.masses,
                                  triangles=target.triangles, names=tgt_seg.names, fits=fits_t)
    path = plan.target.offset()                                              # (F, 3) m since frame 0
    reference = ini.curves.com[0] - path[0]
    pivot = reference[skel.root]
    periodic = bool(ini.curves.periodic)
    q0 = art.initial_variables(skel, rot_t, trans_t - path[:, None, :], pivot, periodic)
    basis_t = SplineBasis.of(target.seconds, periodic)
    source_L = _solid_L(source, src)
    target_L = _solid_L(target, ini)
    h_s, h_t = _height_m(source), _height_m(target)
    scale = (ini.mass.total_mass / src.mass.total_mass) * (h_t / h_s) ** 2     # dynamic similarity: L ~ M H²
    relative = np.full((source.frame_count, skel.joint_count, 3), np.nan)
    ms_p, ms_c = target_to_source[skel.joint_parent], target_to_source[skel.joint_child]
    both = (ms_p >= 0) & (ms_c >= 0) & (ms_p != ms_c)
    if both.any():
        rel = np.swapaxes(rot_s[:, ms_p[both]], -1, -2) @ rot_s[:, ms_c[both]]
        relative[:, both] = _lift(_log(rel), bool(src.curves.periodic), np.zeros((int(both.sum()), 3)))[0]
    lower, upper = art.joint_limits(q0, relative)
    seams = _seam_points(target, tgt_seg, vlab)
    if o.joint_limits:
        lower, upper = art.read_joint_limits(o.joint_limits, skel.names, lower, upper)
    p_mesh = problem.masses[None, :, None] * problem.operator.derivative(problem.x0)
    f = q0.shape[0]
    before = forward(skel, q0[:, :3], q0[:, 3:6], q0[:, 6:].reshape(f, -1, 3), pivot)
    blend = blend_weights(target.triangles, vlab, skel.segment_count, points=target.frame_m(0),
                          width=o.blend_width * h_t)
    change = o.max_joint_change
    if np.isfinite(o.max_edge_change):
        joints = joint_positions(skel, *before) + path[:, None, :]
        change = art.joint_change_bounds(art.edge_sensitivity(skel, target.points_m, blend, target.triangles, joints),
                                         skel.joint_count, o.max_edge_change, o.max_joint_change)
    a_problem = art.build(skel, pivot, reference, basis_t, q0, ini.mass.masses, ini.mass.inertia, problem.p_goal,
                          problem.P_goal, source_L * scale, p_mesh, target_L, c=problem.c, weights=problem.weights,
                          regulariser=problem.regulariser, height=h_t, angular_weight=o.angular_weight,
                          limits=(lower, upper), max_joint_change=change, seams=seams,
                          seam_weight=o.seam_weight)
    result = art.solve(a_problem)
    return ArticulatedRun(a_problem, before, result, source_L * scale, target_L, blend,
                          np.broadcast_to(np.asarray(change, np.float64), (skel.joint_count,)).copy())


def _solid_L(anim: MeshAnimation, analysis, points: np.ndarray | None = None) -> np.ndarray:
    """The angular momentum about the COM (F, 3) kg·m²/s of a body's solid (com.solid_angular_momentum,
    the closed surface of its mass step), at the density that gives the solid the analysis's mass.
    points: (F, V, 3) m, default the animation's own."""
    from .com import body_moments, body_triangles, solid_angular_momentum

    closed = body_triangles(anim.triangles, analysis.mass.exact, anim.vertex_count)
    volume = float(body_moments(anim.frame_m(0)[None], closed)[0][0])
    return solid_angular_momentum(anim.points_m if points is None else points, closed, anim.seconds,
                                  bool(analysis.curves.periodic), density=analysis.mass.total_mass / max(volume, 1e-300))


def _articulated_mesh(target, run: ArticulatedRun, vlab, closed, ini, goal_com, path_before, path_after,
                      measure, o: RetargetOptions):
    """The target mesh moved by the articulated optimum (articulated.skin, every segment rigid inside,
    blended across its boundary), translated per frame onto the goal's body COM, and measured."""
    from .articulated import skin
    from .com import body_moments
    from .deformation import CarriedDeformation

    p = target.points_m
    m = ini.mass.masses
    res = run.result
    moved = skin(p, run.weights, run.before, (res.rotations, res.translations), path_before, path_after)
    goal_body = np.einsum("s,fsi->fi", m / m.sum(), goal_com)
    moved += (goal_body - body_moments(moved, closed)[1])[:, None, :]
    measured = measure(moved)
    return CarriedDeformation(moved, measured, 0, np.linalg.norm(goal_body - measured.body_com, axis=-1),
                              np.linalg.norm(goal_com - measured.com, axis=-1))


def _seam_points(anim: MeshAnimation, seg: Segmentation, vlab):
    """Points along every shared boundary: (pairs (P', 2), points (P', 3) m, first frame). For each
    adjacent segment pair, the vertices on triangles that have vertices of both: their mean and
    the two ends of the boundary along each of its principal axes (7 points), so that a seam can
    neither open nor turn about one point."""
    from .skeleton import boundary_vertices

    pairs = np.asarray(seg.adjacency, dtype=np.int64).reshape(-1, 2)
    ref = anim.frame_m(0)
    out_pairs, out_points = [], []
    for (a, b), v in zip(pairs, boundary_vertices(pairs, vlab, anim.triangles)):   # a loop over segment pairs
        pts = ref[v] if v.size else 0.5 * (ref[vlab == a].mean(axis=0) + ref[vlab == b].mean(axis=0))[None]
        centre = pts.mean(axis=0)
        _, _, axes = np.linalg.svd(pts - centre, full_matrices=False)
        along = (pts - centre) @ axes.T                                      # (n, ≤3)
        ends = pts[np.unique(np.r_[along.argmin(axis=0), along.argmax(axis=0)])]
        chosen = np.vstack([centre[None], ends])
        out_points.append(chosen)
        out_pairs.append(np.repeat([[a, b]], len(chosen), axis=0))
    if not out_pairs:
        return np.zeros((0, 2), np.int64), np.zeros((0, 3))
    return np.concatenate(out_pairs), np.concatenate(out_points)


def _articulated_optimum(problem, run: ArticulatedRun):
    """The articulated solve as the COM model's OptimisationResult: x = the initial COMs plus the
    model's change, so every COM-model figure (J, violations, momenta) reads it the same way."""
    from .optimisation import OptimisationResult

    res = run.result
    x = problem.x0 + res.com
    lv, sv, ov = problem.violations(x)
    return OptimisationResult(x=x, success=res.success, message=res.message, nit=res.nit, nfev=res.nfev,
                              fun=problem.J(x), initial_fun=problem.J(problem.x0), max_length_violation=lv,
                              max_speed_violation=sv, max_offset_violation=ov, method="articulated", outer=1,
                              raw=res.raw, timings=res.timings)


def _articulated_report(run: ArticulatedRun, after_L: np.ndarray, names) -> dict:
    """The report's `skeleton`, `angular_momentum` and joint-limit figures of an articulated run."""
    p, res = run.problem, run.result
    skel = p.skeleton
    goal = run.source_L

    def rms(a):
        return float(np.sqrt((np.asarray(a) ** 2).sum(axis=-1).mean()))

    from .articulated import bone_lengths

    bones = bone_lengths(skel, res.rotations, res.translations, p.reference_coms)
    return {
        "skeleton": {"root": names[skel.root], "joints": list(skel.names),
                     "fit_residuals": {n: float(r) for n, r in zip(skel.names, skel.fit_residuals)},
                     "max_bone_length_change": float(np.max(np.abs(bones / bones[:1] - 1.0), initial=0.0)),
                     "joint_change_bounds": {n: float(b) for n, b in zip(skel.names, run.change_bounds)}},
        "angular_momentum": {"units": "kg*m^2/s", "goal_rms": rms(goal),
                             "before": {"total_rms": rms(run.target_L - goal)},
                             "after": {"total_rms": rms(after_L - goal)},
                             "weight": p.angular_weight},
        "max_joint_limit_violation": float(res.max_joint_limit_violation),
    }


def _about(curves, velocity):
    """(body momentum, segment momenta) about a travel velocity (3,): P − M V, p_i − m_i V."""
    m = curves.masses
    return (curves.body_momentum - m.sum() * velocity[None, :],
            curves.momentum - m[None, :, None] * velocity[None, None, :])


def momentum_problem_for(source_path: str, target_path: str, options: RetargetOptions | None = None, *,
                         source_prim: str | None = None, target_prim: str | None = None):
    """The steps of `run` up to the optimisation: the MomentumProblem a run would solve (for
    benchmarks and scripts). Returns (problem, travel plan)."""
    o = options or RetargetOptions()
    source, target = _read_pair(source_path, target_path, source_prim, target_prim)
    src_seg, tgt_seg, carried_t2s, pairing = _segment_both(source, target, o)
    src, ini, carried_t2s, pairing = _analyse_both(source, target, src_seg, tgt_seg, carried_t2s, pairing, o)
    match, target_to_source, weights, _ = _match(source, target, src, ini, carried_t2s, o)
    plan = _travel_plan(src, ini, source, target, o.travel)
    return _momentum_problem(src, ini, target, target_to_source, weights, plan, o), plan


def retarget(source_path: str, target_path: str | None, output: str, options: RetargetOptions | None = None, *,
             source_prim: str | None = None, target_prim: str | None = None,
             target_rest: str | None = None, markers: str | None = None, source_rest: str | None = None,
             force: bool = False, plots: str | None = None, progress: bool = True, say=None,
             cache: str | None = None) -> RetargetResult:
    """`usd-retarget run`: the paper's method from two animated stages to a layer over the target.

    cache: the correspondence cache for the transfer shortcut (default: beside the output).

    The steps: read (transfer first when given a target rest mesh), segment both bodies, measure
    masses and COM curves, match segments, optimise J on the motion about the travel path, carry
    the optimum onto the mesh with the requested travel, measure the written points, write.
    Physics is measured on the mesh (the physical-truth rule of usd_retarget.com): the report's
    "after" figures come from the points as written.
    """
    import os

    from .com import body_moments, body_triangles, carried_cubes, vertex_weights
    from .deformation import deform_to_coms, edge_change_figures
    from .errors import StageError
    from .kinematics import com_curves
    from .optimisation import optimise
    from .rigid import vertex_labels_from_triangles
    from .writing import OverrideLayer, check_output_path, stored_precision

    o = options or RetargetOptions()
    say = say or (lambda text: None)
    timer = Timer(progress, ("transfer",) * bool(target_rest) + ("read", "segment", "mass_and_curves", "match",
                                                                  "optimise", "deform", "write")
                  + ("plots",) * bool(plots), "run")
    out = check_output_path(output, inputs=[p for p in (source_path, target_path, target_rest, markers,
                                                         source_rest) if p],
                            force=force)
    if plots:
        _check_plotting(plots)                           # before any work, not after the write
    transfer_report = None
    if target_rest:
        # the shortcut: make the target animation first, as a complete stage beside the output
        target_path = os.path.splitext(out)[0] + ".target.usdc"
        say(f"transfer: {source_path} -> {target_rest} -> {target_path}")
        with timer("transfer"):
            tr = transfer_stage(source_path, source_rest, target_rest, target_path, markers_path=markers,
                                source_prim=source_prim, progress=progress, force=force, ground=o.ground,
                                cache=cache)
        transfer_report = tr.report
    if not target_path:
        raise StageError("no target: give a TARGET stage or --target-rest", out)

    with timer("read"):
        source, target = _read_pair(source_path, target_path, source_prim, target_prim)
    say(f"read: source {source.frame_count} x {source.vertex_count}, target {target.frame_count} x {target.vertex_count}")
    with timer("segment"):
        src_seg, tgt_seg, carried_t2s, pairing = _segment_both(source, target, o)
    say(f"segment: source {src_seg.count}, target {tgt_seg.count} segments, {pairing}")
    with timer("mass_and_curves"):
        src, ini, carried_t2s, pairing = _analyse_both(source, target, src_seg, tgt_seg, carried_t2s, pairing, o)
        tgt_seg = ini.segmentation
    say(f"mass: source {src.mass.total_mass:.3f} kg, target {ini.mass.total_mass:.3f} kg")
    with timer("match"):
        match, target_to_source, weights, pair_distance = _match(source, target, src, ini, carried_t2s, o)

    plan = _travel_plan(src, ini, source, target, o.travel)
    new_travel = plan.target.with_velocity(plan.new_velocity).offset()       # (F, 3) since frame 0
    tgt_ground = None
    articulated = None
    with timer("optimise"):
        problem = _momentum_problem(src, ini, target, target_to_source, weights, plan, o)
        if o.model == "articulated":
            articulated = _articulated(source, target, src, ini, src_seg, tgt_seg, target_to_source, weights,
                                       plan, problem, o)
            opt = _articulated_optimum(problem, articulated)
            if o.ground:                                 # measured in the report, not enforced
                with timer("ground"):
                    tgt_ground = _target_ground(source, target, src_seg, tgt_seg, target_to_source)
        else:
            if o.ground:
                with timer("ground"):
                    problem, tgt_ground = _ground_problem(problem, source, target, src_seg, tgt_seg,
                                                          target_to_source, plan, new_travel, o)
            opt = optimise(problem, o.method, **dict(o.solver))
    say(f"optimise ({opt.method}): J {opt.initial_fun:.6g} -> {opt.fun:.6g} in {opt.nit} iterations, "
        f"success {opt.success}: {opt.message}")

    height_src, height_tgt = _height_m(source), _height_m(target)
    mpu = target.meters_per_unit
    tri, tri_lab = target.topology.triangles, tgt_seg.triangle_labels
    periodic_t = ini.curves.periodic

    with timer("deform"):
        vlab = vertex_labels_from_triangles(tri, tri_lab, target.vertex_count)
        closed = body_triangles(tri, ini.mass.exact, target.vertex_count)
        reference = target.frame_m(0)
        cubes = carried_cubes(ini.mass, reference, vlab)               # the rule's cubes, made once

        def measure(points_m):                           # as the stage stores them: float32 (in place)
            return com_curves(stored_precision(points_m, mpu, out=points_m), tri, tri_lab, ini.mass,
                              target.seconds, periodic=periodic_t, reference=reference, method=o.com, cubes=cubes)

        if articulated is not None:
            moved = _articulated_mesh(target, articulated, vlab, closed, ini, opt.x + new_travel[:, None, :],
                                      plan.target.offset(), new_travel, measure, o)
        else:
            deform_options = {"rings": o.rings} if o.deform == "blend" else {"weights": vertex_weights(cubes, tri)}
            moved = deform_to_coms(target.points_m, tri, vlab, tgt_seg.count, opt.x + new_travel[:, None, :],
                                   ini.mass.masses, measure, lambda pts: body_moments(pts, closed)[1],
                                   method=o.deform, tolerance=1e-4 * height_tgt, start_com=ini.curves.com,
                                   **deform_options)
        after_L = None
        if articulated is not None:                      # measured on the mesh as written
            after_L = _solid_L(target, ini, moved.points)
        new_points = moved.points                        # measured as stored: float32 values
        if mpu != 1.0:
            new_points /= mpu
        after = moved.measured
        edge_change, edge_p99 = edge_change_figures(target.points, new_points, tri)

    P_goal, p_goal = problem.P_goal, problem.p_goal
    before_err = momentum_errors(P_goal, p_goal, *_about(ini.curves, plan.target.velocity))
    after_err = momentum_errors(P_goal, p_goal, *_about(after, after.travel.velocity))
    opt_err = momentum_errors(P_goal, p_goal, *reversed(problem.momenta(opt.x)))
    agreement = _agreement(after_err, opt_err, _rms(P_goal))
    report = {
        "source": {"stage": source.stage_path, "prim": source.prim_path},
        "target": {"stage": target.stage_path, "prim": target.prim_path},
        "output": None,
        "frames": target.frame_count,
        "periodic": bool(periodic_t),
        "options": o.stamp(),
        "segments": {"count": tgt_seg.count, "source_count": src_seg.count,
                     "target": segment_summary(tgt_seg), "source": segment_summary(src_seg),
                     "pairing": pairing,
                     "match": {tgt_seg.names[i]: (src_seg.names[j] if j >= 0 else None)
                               for i, j in enumerate(target_to_source)},
                     "pair_distance": pair_distance,
                     "match_rule": match.rule},
        "mass": {"units": "kg", "source_total": float(src.mass.total_mass),
                 "target_total": float(ini.mass.total_mass),
                 "ratio": float(ini.mass.total_mass / src.mass.total_mass),
                 "source": mass_summary(src), "target": mass_summary(ini),
                 "weights": {n: float(w) for n, w in zip(tgt_seg.names, problem.weights)}},
        "objective": {"initial": float(opt.initial_fun), "final": float(opt.fun), "iterations": int(opt.nit),
                      "success": bool(opt.success), "message": str(opt.message), "method": opt.method,
                      "c": o.c, "goal": o.goal,
                      "variables": int(articulated.problem.size if articulated is not None else problem.size),
                      "solve_seconds": float(opt.timings.get("solve", float("nan")))},
        "travel": plan.summary(after.travel.velocity),
        "momentum": {"units": "kg*m/s", "measured_by": o.com, "about": "the travel path of each body",
                     "before": before_err, "after": after_err, "optimiser": opt_err, "agreement": agreement},
        "constraints": {"epsilon": o.epsilon, "offset_bound": o.offset,
                        "max_length_violation": float(opt.max_length_violation),
                        "max_speed_violation": float(opt.max_speed_violation),
                        "max_offset_violation": float(opt.max_offset_violation),
                        "speed_bounds": {n: [float(a), float(b)] for n, a, b in
                                         zip(tgt_seg.names, problem.v_min, problem.v_max)}},
        "deformation": {"method": o.deform, "max_edge_change": float(edge_change),
                        "edge_change_p99": float(edge_p99), "com_passes": int(moved.passes),
                        "body_com_error_max": float(moved.body_error.max()),
                        "body_com_error_relative_to_height": float(moved.body_error.max() / height_tgt),
                        "segment_com_error_max": float(moved.segment_error.max(initial=0.0)),
                        "segment_com_error_relative_to_height":
                            float(moved.segment_error.max(initial=0.0) / height_tgt),
                        **({"blend_rings": o.rings} if o.deform == "blend" else {})},
        "motion": {"source": motion_figures(src.curves, height_src),
                   "initial_target": motion_figures(ini.curves, height_tgt),
                   "optimised_target": motion_figures(after, height_tgt),
                   "segments": segment_motion_table(tgt_seg.names, target_to_source, src_seg.names,
                                                    src.curves, ini.curves, after)},
        "transfer": transfer_report,
        "ground": (_run_ground_report(target, tgt_seg, tgt_ground, new_points, problem, opt, o)
                   if tgt_ground is not None else None),
        "timings": timer.seconds,
        "model": o.model,
    }
    if articulated is not None:
        extra = _articulated_report(articulated, after_L, tgt_seg.names)
        report["constraints"]["max_joint_limit_violation"] = extra.pop("max_joint_limit_violation")
        report.update(extra)
    problems = []
    if not np.isfinite(new_points).all():
        problems.append("NaN in the result")
    if not agreement["agree"]:
        problems.append(f"the written mesh's momentum error (total {after_err['total_rms']:.4g}, segments "
                        f"{after_err['segment_rms']:.4g} kg*m/s) differs from the optimiser's (total "
                        f"{opt_err['total_rms']:.4g}, segments {opt_err['segment_rms']:.4g}) by more than "
                        f"{AGREEMENT:.0%}: the deformation did not carry the optimum")
    if problems:
        opt = type(opt)(**{**opt.__dict__, "success": False, "message": "; ".join([opt.message] + problems)})
        report["objective"]["success"] = False
        report["objective"]["message"] = opt.message
    goal_written = P_goal + ini.mass.total_mass * plan.new_velocity[None, :]   # absolute, with the new travel
    written = None
    if opt.success or o.allow_unconverged:
        with timer("write"), OverrideLayer(target.stage_path, out, delta_only=o.delta_only) as layer:
            layer.set_metadata(target)
            layer.stamp({"source": source.stage_path, "target": target.stage_path,
                         "target_rest": target_rest, "markers": markers}, o.stamp(),
                        extra={"objective": {k2: v for k2, v in report["objective"].items()},
                               "travel": report["travel"],
                               "momentum": {"before_total_rms": before_err["total_rms"],
                                            "after_total_rms": after_err["total_rms"],
                                            "optimiser_total_rms": opt_err["total_rms"]},
                               "constraints": {"max_length_violation": report["constraints"]["max_length_violation"],
                                               "max_speed_violation": report["constraints"]["max_speed_violation"],
                                               "max_offset_violation": report["constraints"]["max_offset_violation"]},
                               "deformation": {"max_edge_change": float(edge_change)}})
            write_retarget_layer(layer, source, target, src, ini, after, new_points, target_to_source,
                                 problem, goal_written)
            if articulated is not None:
                report["skeleton"]["usd"] = write_skeleton_layer(layer, target, tgt_seg, articulated, new_travel,
                                                                 after_L)
            written = layer.save(force=force)
        report["output"] = written
    elif transfer_report is not None and os.path.exists(target_path):
        os.unlink(target_path)      # not converged: leave nothing behind, not even the transfer
        report["transfer"]["output"] = None
    report["timings"] = timer.seconds
    if plots:
        from .plots import motion_summary

        with timer("plots"):
            report["plots"] = write_plots(plots, source, target, src, ini, after, new_points, p_goal, P_goal,
                                          tgt_seg.names, plan, tgt_ground)
            report["plots"]["motion"] = motion_summary(report["motion"], os.path.join(plots, "motion.png"))
    timer.close()
    return RetargetResult(new_points, src, ini, after, match, opt, written, report)


def plotting_available() -> bool:
    """Whether matplotlib (the `plots` extra) is installed."""
    import importlib.util

    return importlib.util.find_spec("matplotlib") is not None


def _check_plotting(folder: str) -> None:
    from .errors import OutputError

    if not plotting_available():
        raise OutputError("plots need matplotlib: pip install 'usd-retarget[plots]' (or leave out --plots)", folder)


def source_reference_path(source: MeshAnimation) -> tuple[str, str]:
    """Where the source appears in the output: (root prim, mesh path) under /RetargetSource."""
    parts = source.prim_path.strip("/").split("/")
    return f"/{SOURCE_ROOT}", "/" + "/".join([SOURCE_ROOT] + parts[1:])


SOURCE_ROOT = "RetargetSource"


def write_retarget_layer(layer, source: MeshAnimation, target: MeshAnimation, src: Analysis,
                         ini: Analysis, after, new_points: np.ndarray, target_to_source, problem,
                         P_goal) -> None:
    """The retargeted layer: new points, both bodies' segments and masses, COM and momentum
    curves before (retarget:initial*) and after, and the relationships target → source.

    The source stage is referenced at /RetargetSource (purpose guide, so hidden in usdview's
    default view) so that its segments can be authored and pointed at within the output.
    """
    from pxr import Sdf, UsdGeom

    from .writing import set_relationship, set_vec3d_samples

    stage = layer.stage
    layer.set_points(target, new_points)
    tgt_paths = write_segmentation(layer, target, ini.segmentation)
    write_analysis(layer, Analysis(target, ini.segmentation, ini.mass, after), tgt_paths,
                   weights=problem.weights)
    write_analysis(layer, ini, tgt_paths, prefix="initial")
    set_vec3d_samples(schema.attribute(stage.GetPrimAtPath(target.prim_path), schema.GOAL_LINEAR_MOMENTUM),
                      target.time_codes, P_goal)

    root, src_mesh_path = source_reference_path(source)
    src_root_prim = source.prim_path.strip("/").split("/")[0]
    ref_prim = stage.DefinePrim(root)
    ref_prim.GetReferences().AddReference(Sdf.Reference(source.stage_path, Sdf.Path("/" + src_root_prim)))
    UsdGeom.Imageable(ref_prim).CreatePurposeAttr(UsdGeom.Tokens.guide)
    src_view = MeshAnimation(**{**source.__dict__, "prim_path": src_mesh_path})
    src_paths = write_segmentation(layer, src_view, src.segmentation)
    write_analysis(layer, Analysis(src_view, src.segmentation, src.mass, src.curves), src_paths,
                   com_scope="SourceMesh_comCurves")
    for i, path in enumerate(tgt_paths):
        if int(target_to_source[i]) >= 0:        # a segment without a partner has no source segment
            set_relationship(stage, path, schema.SOURCE_SEGMENT, [src_paths[int(target_to_source[i])]])
    set_relationship(stage, target.prim_path, schema.SOURCE_BODY, [src_mesh_path])


def write_skeleton_layer(layer, target: MeshAnimation, seg: Segmentation, run: ArticulatedRun,
                         path_after: np.ndarray, after_L: np.ndarray) -> str:
    """The articulated optimum as a guide UsdSkel skeleton beside the target mesh
    (writing.write_skeleton), one joint per segment in the tree's order, with RetargetSkeletonAPI:
    each joint's segment, limits and fit residual, and the angular momentum curves. Returns the
    Skeleton's path."""
    from pxr import Gf, Vt

    from .writing import set_vec3d_samples, write_skeleton

    p, res = run.problem, run.result
    skel = p.skeleton
    mpu = target.meters_per_unit
    order = skel.order
    at = np.empty((skel.segment_count, 3))
    at[skel.root] = p.pivot
    at[skel.joint_child] = skel.joints
    tokens = {}
    for s in order:
        tokens[s] = seg.names[s] if skel.parents[s] < 0 else f"{tokens[skel.parents[s]]}/{seg.names[s]}"
    place = np.empty(skel.segment_count, np.int64)
    place[order] = np.arange(order.size)
    parents = np.where(skel.parents[order] >= 0, place[np.maximum(skel.parents[order], 0)], -1)
    world = np.einsum("fsij,sj->fsi", res.rotations, at) + res.translations + path_after[:, None, :]
    prim = write_skeleton(layer.stage, target.prim_path, [tokens[s] for s in order], at[order] / mpu, parents,
                          res.rotations[:, order], world[:, order] / mpu, target.time_codes)
    prim.ApplyAPI(schema.SKELETON_API)
    lower = np.full((skel.segment_count, 3), -np.inf)
    upper = np.full((skel.segment_count, 3), np.inf)
    lower[skel.joint_child], upper[skel.joint_child] = p.joint_lower, p.joint_upper
    residual = np.zeros(skel.segment_count)
    residual[skel.joint_child] = skel.fit_residuals
    schema.attribute(prim, schema.JOINT_SEGMENTS).Set(Vt.TokenArray([seg.names[s] for s in order]))
    for name, values in ((schema.JOINT_LOWER_LIMITS, lower), (schema.JOINT_UPPER_LIMITS, upper)):
        schema.attribute(prim, name).Set(Vt.Vec3dArray([Gf.Vec3d(*map(float, v)) for v in values[order]]))
    schema.attribute(prim, schema.JOINT_FIT_RESIDUALS).Set(Vt.DoubleArray([float(r) for r in residual[order]]))
    bound = np.zeros(skel.segment_count)
    bound[skel.joint_child] = run.change_bounds
    schema.attribute(prim, schema.JOINT_CHANGE_BOUNDS).Set(Vt.DoubleArray([float(b) for b in bound[order]]))
    for name, values in ((schema.ANGULAR_MOMENTUM, after_L), (schema.INITIAL_ANGULAR_MOMENTUM, run.target_L),
                         (schema.GOAL_ANGULAR_MOMENTUM, run.source_L)):
        set_vec3d_samples(schema.attribute(prim, name), target.time_codes, values)
    return str(prim.GetPath())


def write_plots(folder: str, source, target, src: Analysis, ini: Analysis, after, new_points,
                p_goal, P_goal, names, plan: "TravelPlan", ground=None) -> dict:
    """The run's plots as PNG files in folder; returns {plot: path}. With the target's ground
    also its contact timeline and the body COM height against free fall in flight."""
    import os

    from . import plots

    os.makedirs(folder, exist_ok=True)
    seconds = target.seconds
    before_total, before_seg = _about(ini.curves, plan.target.velocity)
    after_total, after_seg = _about(after, after.travel.velocity)
    err_before = np.linalg.norm(p_goal - before_seg, axis=-1)
    err_after = np.linalg.norm(p_goal - after_seg, axis=-1)
    diff = np.linalg.norm(new_points - target.points, axis=-1).max(axis=1)
    frame = int(np.argmax(diff))
    out = {
        "total_momentum": plots.total_momentum(seconds, P_goal, before_total, after_total,
                                               os.path.join(folder, "total_momentum.png")),
        "segment_momentum_error": plots.segment_momentum_error(seconds, err_before, err_after, names,
                                                               os.path.join(folder, "segment_momentum_error.png")),
        "com_trajectories": plots.com_trajectories(src.curves.com, ini.curves.com, after.com, target.up_index,
                                                   os.path.join(folder, "com_trajectories.png"), names=names,
                                                   travel=(src.curves.travel.path(), ini.curves.travel.path(),
                                                           after.travel.path())),
        "overlay": plots.overlay(target.points[frame], new_points[frame], target.topology.triangles,
                                 target.up_index, os.path.join(folder, "overlay.png"),
                                 title=f"time code {target.time_codes[frame]:g}: initial target (green), "
                                       f"optimised (grey); largest vertex shift "
                                       f"{diff[frame] * target.meters_per_unit:.4f} m"),
    }
    if ground is not None:
        out["contact_timeline"] = plots.contact_timeline(target.time_codes, ground.contact, names, ground.flight,
                                                         os.path.join(folder, "contact_timeline.png"),
                                                         title="Contact timeline of the target")
        out["flight_height"] = plots.flight_height(seconds, ini.curves.body_com, after.body_com, ground.flight,
                                                   target.up_index, os.path.join(folder, "flight_height.png"))
    return out
