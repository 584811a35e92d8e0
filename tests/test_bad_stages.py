"""Property (issue 28): a stage broken in random ways, through `inspect`, `segment` and `run`.

Each command ends in exit status 0 with a valid output, or 2 with one line on stderr (starting
"usd-retarget", no traceback) and no output or temporary file left. Never another status, never an
uncaught exception, and the inputs' bytes never change. One more outcome is allowed for `run`
alone: its documented exit status 1 (the optimisation did not converge or its result failed the
check on the written mesh), with one "nothing written" line and no output. Warnings count as the
lines they are on stderr when run as a program.

The cases are deterministic (derandomize=True); each test prints how many it ran (`pytest -rP`).
"""

from __future__ import annotations

import collections
import hashlib
import math
import pathlib
import tempfile
import traceback
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from pxr import Usd, UsdGeom, Vt

from conftest import box, hinged_boxes, write_mesh_stage
from usd_retarget.cli import main
from usd_retarget.usd import schema

#: cases run and exit statuses seen, per property (the summary line each test prints)
TALLY: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)

NONFINITE = [math.nan, math.inf, -math.inf, 1e30, -1e30, 3.4e38]


# -- the cases: a base mesh, frames, and a tuple of (break, parameter) -------------------------------

BREAKS = {
    "points": st.sampled_from(["remove", "static", "block"]),
    "vertex_count": st.tuples(st.integers(0, 7), st.sampled_from([-1, 1, 5, "empty"])),
    "nonfinite": st.tuples(st.integers(0, 7), st.integers(0, 99), st.integers(0, 2), st.sampled_from(NONFINITE)),
    "scale": st.sampled_from([1e18, 1e30, 1e-30, 0.0]),
    "zero_area": st.tuples(st.integers(0, 99), st.sampled_from(["repeat", "collapse", "flat", "all_flat"])),
    "index": st.tuples(st.integers(0, 999), st.sampled_from(["over", "far", "negative"])),
    "small_face": st.tuples(st.integers(0, 99), st.sampled_from([0, 1, 2])),
    "count_sum": st.sampled_from([-1, 1, 4]),
    "time_range": st.sampled_from(["empty", "reversed", "outside", "one_frame", "none"]),
    "up_axis": st.sampled_from(["X", "Q", "", "y"]),
    "meters_per_unit": st.sampled_from([0.0, -1.0, math.nan, math.inf]),
    "tcps": st.sampled_from([0.0, -24.0, math.nan]),
    "few_frames": st.integers(1, 3),
}


@st.composite
def bad_cases(draw):
    base = draw(st.sampled_from(["hinged", "boxes"]))
    frames = draw(st.integers(6, 8))
    names = draw(st.lists(st.sampled_from(sorted(BREAKS)), min_size=1, max_size=3, unique=True))
    return base, frames, tuple((n, draw(BREAKS[n])) for n in names)


def base_mesh(base: str, frames: int):
    """(points (frames, V, 3), counts, indices) of a tiny animated mesh."""
    if base == "hinged":
        pts, counts, idx, _ = hinged_boxes(frames=frames, rings=3)
        return pts, counts, idx
    a, ca, ia = box((0.5, 0.25, 0.25), (1.0, 0.5, 0.5))
    b, cb, ib = box((1.6, 0.25, 0.25), (1.0, 0.5, 0.5))
    t = np.linspace(0.0, 1.0, frames)[:, None, None]
    pts = np.concatenate([np.broadcast_to(a, (frames, 8, 3)), b + t * [0.0, 0.4, 0.0]], axis=1)
    return pts, np.concatenate([ca, cb]), np.concatenate([ia, ib + 8])


def build(folder: pathlib.Path, case):
    """Write the broken stage and its valid companion (same mesh, same frame times); their paths."""
    base, frames, breaks = case
    pts, counts, idx = base_mesh(base, frames)
    times = np.arange(1, frames + 1, dtype=float)
    companion = write_mesh_stage(folder / "companion.usda", pts * 1.1, counts, idx, times=times)
    pts, counts, idx = pts.copy(), counts.copy(), idx.copy()
    n_vert, n_face = pts.shape[1], len(counts)
    extras = []
    keep_frames = frames
    for name, p in breaks:
        if name == "points":
            def edit(stage, mesh, mode=p):
                attr = mesh.GetPointsAttr()
                if mode == "remove":
                    mesh.GetPrim().RemoveProperty("points")
                elif mode == "static":
                    first = attr.Get(attr.GetTimeSamples()[0]) if attr.GetNumTimeSamples() else None
                    attr.Clear()
                    if first is not None:
                        attr.Set(first)
                else:                                   # blocked: no value at all
                    attr.Block()
            extras.append(edit)
        elif name == "vertex_count":
            frame, delta = p

            def edit(stage, mesh, frame=frame, delta=delta):
                attr = mesh.GetPointsAttr()
                samples = attr.GetTimeSamples()
                if not samples:
                    return
                t = samples[frame % len(samples)]
                value = np.asarray(attr.Get(t), dtype=np.float32)
                if delta == "empty":
                    value = value[:0]
                elif delta < 0:
                    value = value[:delta]
                else:
                    value = np.concatenate([value, np.repeat(value[:1], delta, axis=0)])
                attr.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(value)), t)
            extras.append(edit)
        elif name == "nonfinite":
            frame, vertex, coord, value = p
            pts[frame % frames, vertex % n_vert, coord] = value
        elif name == "scale":
            pts = pts * p
        elif name == "zero_area":
            face, mode = p
            face %= n_face
            start, size = int(counts[:face].sum()), int(counts[face])
            if start + size <= len(idx):
                corners = idx[start:start + size]
                if mode == "repeat":
                    corners[1] = corners[0]
                elif mode == "collapse":
                    corners[:] = corners[0]
                elif mode == "flat":                    # the face's corners at one place, every frame
                    pts[:, corners] = pts[:, corners[:1]]
            if mode == "all_flat":                      # every point at one place: a mesh of no size
                pts[:] = pts[:, :1]
        elif name == "index":
            pos, mode = p
            idx[pos % len(idx)] = {"over": n_vert, "far": n_vert + 1000, "negative": -1}[mode]
        elif name == "small_face":
            face, size = p
            face %= n_face
            removed = int(counts[face]) - size
            counts[face] = size
            counts[(face + 1) % n_face] += removed      # the sum still matches the indices
        elif name == "count_sum":
            counts[0] = max(counts[0] + p, 3)
            if counts.sum() == len(idx):
                counts[1] += 1
        elif name == "time_range":
            def edit(stage, mesh, mode=p):
                first, last = float(times[0]), float(times[keep_frames - 1])
                if mode == "empty":
                    stage.SetStartTimeCode(first + 0.5)
                    stage.SetEndTimeCode(first + 0.5)
                elif mode == "reversed":
                    stage.SetStartTimeCode(last)
                    stage.SetEndTimeCode(first)
                elif mode == "outside":
                    stage.SetStartTimeCode(last + 100)
                    stage.SetEndTimeCode(last + 200)
                elif mode == "one_frame":
                    stage.SetStartTimeCode(first)
                    stage.SetEndTimeCode(first)
                else:
                    stage.GetRootLayer().ClearStartTimeCode()
                    stage.GetRootLayer().ClearEndTimeCode()
            extras.append(edit)
        elif name == "up_axis":
            extras.append(lambda stage, mesh, v=p: stage.SetMetadata("upAxis", v))
        elif name == "meters_per_unit":
            extras.append(lambda stage, mesh, v=p: stage.SetMetadata("metersPerUnit", v))
        elif name == "tcps":
            extras.append(lambda stage, mesh, v=p: stage.SetTimeCodesPerSecond(v))
        elif name == "few_frames":
            keep_frames = p
        else:  # pragma: no cover
            raise AssertionError(name)
    pts = pts[:keep_frames]

    def extra(stage, mesh):
        for edit in extras:
            edit(stage, mesh)

    broken = write_mesh_stage(folder / "broken.usda", pts, counts, idx, times=times[:keep_frames], extra=extra)
    return broken, companion


# -- running a command and the checks ----------------------------------------------------------------

def _digest(path: pathlib.Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _call(argv) -> tuple[int, list[str]]:
    """The exit status, and the warnings the command showed (run as a program, each is a line
    "usd-retarget: warning: ..." on stderr; in-process, pytest's capture takes them)."""
    with warnings.catch_warnings(record=True) as shown:
        try:
            status = main(argv)
        except SystemExit as exc:                       # argparse
            status = exc.code if isinstance(exc.code, int) else 2
        except BaseException:                           # noqa: BLE001 - the property: never one
            raise AssertionError(f"uncaught exception from {argv}:\n{traceback.format_exc()}") from None
    return status, [f"usd-retarget: warning: {w.message}" for w in shown]


def check(tally, capfd, argv, inputs, output: pathlib.Path | None, folder: pathlib.Path, *,
          subsets: bool = False) -> int:
    """Run argv (writing `output` into `folder`, or nothing); assert the property; the exit status."""
    before = {p: _digest(p) for p in inputs}
    capfd.readouterr()
    status, shown = _call(argv)
    err = capfd.readouterr().err + "".join(line + "\n" for line in shown)
    tally[f"{argv[0]} {status}"] += 1
    if status == 1 and argv[0] == "run":
        # run's own documented outcome: the optimisation did not converge (or its result failed the
        # check on the written mesh), so nothing is written, and one line says why
        assert err.startswith("usd-retarget run: nothing written: ") and err.count("\n") == 1, err
    else:
        assert status in (0, 2), f"{argv}: exit status {status}, stderr:\n{err}"
    left = sorted(p.name for p in folder.iterdir() if p != output)
    assert not left, f"{argv}: files left in the output folder: {left}"
    if output is None:
        pass
    elif status == 0:
        assert output.exists(), f"{argv}: status 0 but no {output.name}"
        stage = Usd.Stage.Open(str(output))
        assert stage, f"{argv}: {output.name} does not open"
        if subsets:
            mesh = next(p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh))
            families = UsdGeom.Subset.GetAllGeomSubsetFamilyNames(UsdGeom.Mesh(mesh))
            assert schema.SEGMENT_FAMILY in families, f"{argv}: no {schema.SEGMENT_FAMILY} family"
        output.unlink()
    else:
        assert not output.exists(), f"{argv}: status {status} but {output.name} was written"
    if status == 2:
        lines = err.splitlines()
        assert len(lines) == 1 and lines[0].strip(), f"{argv}: stderr is not one line:\n{err}"
        assert lines[0].startswith("usd-retarget") and "Traceback" not in err, f"{argv}: {err}"
    for p, digest in before.items():
        assert _digest(p) == digest, f"{argv}: the input {p.name} changed"
    return status


def _folders(tmp_path):
    case_dir = pathlib.Path(tempfile.mkdtemp(dir=tmp_path))
    out = case_dir / "out"
    out.mkdir()
    return case_dir, out


SETTINGS = dict(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


# the bugs the property found, kept as examples: an upAxis USD does not allow (segment raised
# Tf.ErrorException writing it), timeCodesPerSecond 0 (segment wrote a layer USD cannot open),
# metersPerUnit 0, and a point at 1e30 (read as finite; run wrote an output from it)
REGRESSIONS = [("hinged", 6, (("up_axis", "X"),)), ("hinged", 6, (("tcps", 0.0),)),
               ("boxes", 6, (("meters_per_unit", 0.0),)), ("hinged", 6, (("nonfinite", (2, 3, 1, 1e30)),))]


def _with_regressions(test):
    for case in REGRESSIONS:
        test = example(case=case)(test)
    return test


@settings(max_examples=150, **SETTINGS)
@_with_regressions
@given(case=bad_cases())
def _inspect_and_segment(tmp_path, capfd, case):
    tally = TALLY["inspect/segment"]
    tally["cases"] += 1
    case_dir, out = _folders(tmp_path)
    broken, companion = build(case_dir, case)
    check(tally, capfd, ["inspect", str(broken)], [broken, companion], None, out)
    check(tally, capfd, ["segment", str(broken), "-o", str(out / "seg.usda"), "--quiet"],
          [broken, companion], out / "seg.usda", out, subsets=True)


@settings(max_examples=40, **SETTINGS)
@_with_regressions
@given(case=bad_cases())
def _run(tmp_path, capfd, case):
    tally = TALLY["run"]
    tally["cases"] += 1
    case_dir, out = _folders(tmp_path)
    broken, companion = build(case_dir, case)
    for source, target in ((broken, companion), (companion, broken)):
        check(tally, capfd, ["run", str(source), str(target), "-o", str(out / "out.usdc"), "--quiet"],
              [broken, companion], out / "out.usdc", out)


def _summary(name: str, wanted: int) -> str:
    tally = TALLY[name]
    line = f"bad stages ({name}): {tally['cases']} cases; exit statuses " + ", ".join(
        f"{k}: {v}" for k, v in sorted(tally.items()) if k != "cases")
    print(line)
    assert tally["cases"] >= wanted, line
    return line


def test_bad_stages_through_inspect_and_segment(tmp_path, capfd):
    TALLY["inspect/segment"].clear()
    _inspect_and_segment(tmp_path, capfd)
    _summary("inspect/segment", 150 + len(REGRESSIONS))


def test_bad_stages_through_run(tmp_path, capfd):
    TALLY["run"].clear()
    _run(tmp_path, capfd)
    _summary("run", 40 + len(REGRESSIONS))


@pytest.mark.parametrize("case, fragment", [
    (REGRESSIONS[0], "upAxis is 'X'"), (REGRESSIONS[1], "timeCodesPerSecond is 0"),
    (REGRESSIONS[2], "metersPerUnit is 0"), (REGRESSIONS[3], "point 3 has a coordinate beyond 1e+15"),
])
def test_the_bugs_found_are_named_errors(tmp_path, capfd, case, fragment):
    """Each bug the property found, as the one line `inspect` now ends with (exit status 2)."""
    broken, _ = build(tmp_path, case)
    status, shown = _call(["inspect", str(broken)])
    err = capfd.readouterr().err
    assert status == 2 and not shown, err
    assert err.startswith(f"usd-retarget: error: {broken}: /Root/Mesh: ") and fragment in err, err
