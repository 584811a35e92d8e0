"""The stages a command runs alone: segment, transfer, analyse and ground a stage, each written as a layer over its input."""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..usd import schema
from ..errors import RetargetError, SegmentationError
from ..geometry.mesh import MeshAnimation, lowest as lowest_points
from ..usd.reading import read_subset_family
from ..usd.writing import check_output_path
from ..segmentation.partition import DEFAULT_METHOD, Segmentation, from_face_labels
from ..segmentation.segment import segment
from ..models.base import Analysis
from .report import ground_summary, mass_summary, segment_summary
from ..usd.layers import write_analysis, write_segmentation


def _terminal() -> bool:
    """Whether stderr is a terminal: a progress bar is drawn only there (a log file or a pipe gets
    no escape codes)."""
    import sys

    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


class Timer:
    """Seconds per named stage, in the order the stages ran, and optionally a progress bar.

    stages: with progress (and stderr a terminal), the names of the top-level stages expected; a tqdm bar on stderr then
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
        if progress and stages and _terminal():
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
    return type(exc)(exc.what, anim.stage_path, anim.prim_path, detail=exc.detail)


def segment_animation(anim: MeshAnimation, k: int | None = None, method: str = DEFAULT_METHOD,
                      resegment: bool = False, family: str = schema.SEGMENT_FAMILY, names: str | None = None,
                      **options) -> Segmentation:
    """The animation's segments: an authored `family` as given (validated), else a new segmentation
    with body-part names (name_segments). names: a JSON file {name: new name} renaming them
    (segmentation.naming.rename_segments)."""
    try:
        existing = None if resegment else read_subset_family(anim.stage_path, anim.prim_path, family)
        if existing is not None:
            given, labels = existing
            seg = from_face_labels(anim.points, anim.topology, labels, names=given)
        else:
            seg = name_segments(anim, segment(anim.points, anim.topology, k, method, **options), family)
    except SegmentationError as exc:
        raise _located(exc, anim) from None
    if names:
        from ..segmentation.naming import read_names_map, rename_segments
        from ..usd.reading import other_child_names

        seg = dataclasses.replace(seg, names=rename_segments(seg.names, read_names_map(names), names,
                                                             other_child_names(anim.stage_path, anim.prim_path,
                                                                               family)))
    return seg


def name_segments(anim: MeshAnimation, seg: Segmentation, family: str = schema.SEGMENT_FAMILY) -> Segmentation:
    """seg with body-part names (segmentation.naming.body_part_names) from the animation's first
    frame, its segments' tree and their ground contacts (ground_of), none of them the name of
    another prim under the mesh (naming.avoid)."""
    from ..geometry.rigid import vertex_labels_from_triangles
    from ..segmentation.naming import avoid, body_part_names
    from ..usd.reading import other_child_names

    g = ground_of(anim, seg)
    vlab = vertex_labels_from_triangles(anim.triangles, seg.triangle_labels, anim.vertex_count)
    names = body_part_names(anim.points, anim.seconds, anim.triangles, vlab, seg.adjacency, anim.up_index,
                            g.contact, g.belt)
    return dataclasses.replace(seg, names=avoid(names, other_child_names(anim.stage_path, anim.prim_path, family)))


@dataclass(frozen=True)
class StageResult:
    """What a single-stage command produced: the output path, its report and timings."""

    output: str | None
    report: dict
    timings: dict = field(default_factory=dict)


def _layer_for(anim: MeshAnimation, output: str, delta_only: bool, inputs: dict, options: dict):
    """The OverrideLayer over anim's stage, with its metadata and stamp; use it in a with block,
    so that a streamed layer's temporary file goes when the write fails."""
    from ..usd.writing import OverrideLayer

    layer = OverrideLayer(anim.stage_path, output, delta_only=delta_only)
    layer.set_metadata(anim)
    layer.stamp(inputs, options)
    return layer


def segment_stage(stage_path: str, output: str, *, prim: str | None = None, k: int | None = None,
                  method: str = DEFAULT_METHOD, resegment: bool = False, delta_only: bool = False,
                  force: bool = False, progress: bool = False, names: str | None = None) -> StageResult:
    """`usd-retarget segment`: segments of an animated mesh, written as a layer over the stage.
    progress: a bar over the stages on stderr; names: a JSON file renaming the segments."""
    from ..usd.reading import read_animation

    timer = Timer(progress, ("read", "segment", "write"), "segment")
    with timer("read"):
        anim = read_animation(stage_path, prim)
    options = {"segments": k, "method": method, "resegment": resegment, "delta_only": delta_only,
               "segment_names": names or ""}
    check_output_path(output, inputs=[anim.stage_path] + ([names] if names else []), force=force)
    with timer("segment"):
        seg = segment_animation(anim, k, method, resegment, names=names)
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
    from ..transfer.markers import load_marker_json, pair_named_markers, validate_markers
    from ..usd.reading import read_markers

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
    from ..usd.reading import read_animation, read_rest
    from ..transfer.correspondence import compute_correspondence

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
    from ..geometry.mesh import RestMesh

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
                   progress: bool = False, force: bool = False, ground: bool = True, retime: str = "none",
                   froude_length=None) -> StageResult:
    """`usd-retarget transfer`: a complete target animation stage by deformation transfer.

    Without a source rest stage the source animation's first frame is the source rest pose.
    With ground (the default) the target is then placed on the source's ground
    (ground.analysis.grounded_offset: one constant offset; the report's `ground` block).
    retime "froude" writes it on its Froude timeline (motion.retime: k from the source's and the
    transferred target's heights, or froude_length (source, target) m; the report's `retime`).
    """
    from ..errors import TopologyError
    from ..usd.reading import read_animation, read_rest
    from ..transfer.deformation_transfer import transfer_animation
    from ..usd.writing import check_output_path, write_animation_stage

    from ..geometry.mesh import body_height_m, height_m
    from ..motion.retime import check_retime, retime_of

    inputs = {"source": source_path, "source_rest": source_rest_path, "target_rest": target_rest_path,
              "markers": markers_path}
    check_retime(retime, froude_length)                  # before any work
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
    lengths = froude_length or (None if retime == "none" else (     # the heights run will measure
        body_height_m(source), height_m(result.points, "XYZ".index(target_rest.up_axis), target_rest.meters_per_unit)))
    timing = retime_of(retime, source, None, lengths)
    extra = {"correspondenceKey": result.correspondence.key}
    if timing.active:
        options["retime"] = retime
        extra["retime"] = timing.block()
    with timer("write"):
        write_animation_stage(out, target_rest.stage_path, target_rest.prim_path, result.points,
                              timing.codes(source.time_codes), source.time_codes_per_second, None, target_rest,
                              inputs=inputs, options=options, force=force, extra_layer_data=extra)
    if preview:
        with timer("preview"):
            from ..viz.preview import contact_sheet

            contact_sheet(source.points, source.topology.triangles, result.points,
                          target_rest.topology.triangles, preview, up_axis=target_rest.up_axis)
    report = {"output": out, "inputs": inputs, "cache": cache or None, **result.summary(),
              "ground": ground_report, "retime": timing.block(), "timings": timer.seconds}
    return StageResult(out, report, timer.seconds)



def _grounded(source: MeshAnimation, source_rest, target_rest, result) -> tuple[np.ndarray, dict]:
    """The transferred points put on the source's ground by one constant offset for the clip
    (ground.analysis.grounded_offset), and the report's figures: the source's ground (one
    segment: the whole body), the offset, and the target's lowest point above the ground before
    and after. The points are result.points itself, moved in place (no second clip-sized array)."""
    from ..ground.analysis import grounded_offset

    g = ground_of(source)
    offset = grounded_offset(source.points, g, result.points, result.placement_scale)
    mpu = source.meters_per_unit

    def lowest(p):
        clearance = (lowest_points(p, g.up) - g.height) * mpu
        return [float(clearance.min()), float(clearance.max())]

    before = lowest(result.points)
    points = result.points                               # the transfer's own float64 array: moved in place
    points += offset[None, None, :]
    return points, {"height": float(g.height * mpu), "belt_speed": float(np.linalg.norm(g.belt) * mpu),
                    "contact_frames": g.contact_frames, "flight_frames": g.flight_frames,
                    "offset": [float(v * mpu) for v in offset], "source_lowest": lowest(source.points),
                    "target_lowest_before": before, "target_lowest_after": lowest(points),
                    "units": "m above the ground"}


def analyse_animation(anim: MeshAnimation, seg: Segmentation, *, density: float = 1000.0,
                      total_mass: float | None = None, voxel_size: float | None = None,
                      periodic: bool | None = None, mass_method: str = "voxel",
                      com_method: str | None = None) -> Analysis:
    """Masses by voxel counting at the first frame, then COM curves through every frame (SI units).

    com_method: kinematics.COM_METHODS ("carried", the physical-truth rule, by default)."""
    from ..motion.curves import DEFAULT_COM_METHOD, com_curves
    from ..geometry.mass import segment_masses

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


def analyze_stage(stage_path: str, output: str, *, prim: str | None = None, k: int | None = None,
                  density: float = 1000.0, total_mass: float | None = None,
                  voxel_size: float | None = None, periodic: bool | None = None,
                  resegment: bool = False, delta_only: bool = False, force: bool = False,
                  com_method: str | None = None, progress: bool = False) -> StageResult:
    """`usd-retarget analyze`: segments (if missing), masses and COM curves as a layer over the stage.
    progress: a bar over the stages on stderr."""
    from ..usd.reading import read_animation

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


def ground_of(anim: MeshAnimation, seg: Segmentation | None = None, **tolerances):
    """ground.analyse_ground on an animation and its segments (loop and drift detected); without
    segments, the whole body is one."""
    from ..ground.analysis import analyse_ground
    from ..motion.loops import loop_of
    from ..geometry.rigid import vertex_labels_from_triangles

    if seg is None:
        labels, count = np.zeros(anim.vertex_count, np.int64), 1
    else:
        labels = vertex_labels_from_triangles(anim.triangles, seg.triangle_labels, anim.vertex_count)
        count = seg.count
    loop = loop_of(anim.points, anim.seconds)
    return analyse_ground(anim.points, anim.seconds, anim.up_index, labels, count, loops=loop.loops,
                          drift=loop.velocity if loop.drifting else None, **tolerances)


def ground_stage(stage_path: str, output: str, *, prim: str | None = None, k: int | None = None,
                 plant: bool = False, resegment: bool = False, delta_only: bool = False, force: bool = False,
                 height_tolerance: float | None = None, speed_tolerance: float | None = None,
                 progress: bool = False) -> StageResult:
    """`usd-retarget ground`: contacts, flight frames and support polygons as a layer over the
    stage; with plant, the in-place clip made to travel on its planted feet (ground.plant).
    progress: a bar over the stages on stderr."""
    from ..ground import analysis as _ground
    from ..usd.reading import read_animation
    from ..usd.writing import write_ground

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


def plotting_available() -> bool:
    """Whether matplotlib (the `plots` extra) is installed."""
    import importlib.util

    return importlib.util.find_spec("matplotlib") is not None


def _check_plotting(folder: str) -> None:
    from ..errors import OutputError

    if not plotting_available():
        raise OutputError("plots need matplotlib: pip install matplotlib, or the plots extra: pip install '.[plots]' in a checkout (or leave out --plots)", folder)
