"""Batch retargeting on Dask: many shots from one manifest, on one machine or on a cluster.

A manifest is JSON: ``{"shots": [{"name", "source", "source_rest"?, "target" | "target_rest",
"markers"?, "options"?}, ...]}``. Paths are relative to the manifest's folder, and `options`
takes the names of `run`'s options (``pipeline.RetargetOptions`` fields). The whole manifest is
checked before any work starts: a bad one is a ManifestError naming the shot and the field.

The engine is ``dask.distributed``:
- without a scheduler address, a ``LocalCluster`` of `workers` processes with one thread each;
- with one (``tcp://host:port``), an existing cluster, whose workers must see the same paths.

Every shot is one task (``retries`` for failures; a worker that dies mid-shot is rescheduled by
the scheduler). Shots that transfer between the same rest meshes with the same markers depend on
one correspondence task, which computes the correspondence once into ``DIR/_correspondence``.
The other shots wait for it through the task graph.

Each shot writes into ``DIR/<name>/``:
- ``<name>.usdc``, the layer, over ``<name>.target.usdc`` when the transfer shortcut is used;
- ``report.json``;
- ``plots/``, when matplotlib is installed;
- ``stamp.json`` last: the content hashes of its inputs and its options.

A shot whose output exists, and whose stamp matches, is ``skipped`` (``force`` redoes it). A shot
that fails records its one-line error, and the other shots go on.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import time
from dataclasses import dataclass

from .version import __version__
from .errors import RetargetError

PATH_FIELDS = ("source", "source_rest", "target", "target_rest", "markers")
FIELDS = ("name",) + PATH_FIELDS + ("options",)
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
CORRESPONDENCE_FOLDER = "_correspondence"


class ManifestError(RetargetError):
    """A batch manifest that cannot be run: it names the shot and the field."""


@dataclass(frozen=True)
class Shot:
    """One shot of a manifest, with absolute paths (None where the field is not given)."""

    name: str
    source: str
    source_rest: str | None = None
    target: str | None = None
    target_rest: str | None = None
    markers: str | None = None
    options: tuple = ()          # (name, value) pairs, as given

    def retarget_options(self):
        from .pipeline import RetargetOptions

        return RetargetOptions(**dict(self.options))

    def inputs(self) -> dict:
        return {f: getattr(self, f) for f in PATH_FIELDS if getattr(self, f)}


def load_manifest(path) -> list[Shot]:
    """The shots of a manifest, checked (ManifestError names the shot and the field)."""
    from .pipeline import RetargetOptions
    from .pipeline.options import OPTION_NAMES

    path = os.path.abspath(os.fspath(path))
    if not os.path.isfile(path):
        raise ManifestError("no such manifest file", path)
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, ValueError) as exc:
        raise ManifestError(f"not a JSON manifest ({str(exc).splitlines()[0]})", path) from None
    shots = data.get("shots") if isinstance(data, dict) else None
    if not isinstance(shots, list) or not shots:
        raise ManifestError('needs a non-empty "shots" list', path)
    folder = os.path.dirname(path)
    known = set(OPTION_NAMES)
    out, names = [], set()
    for i, entry in enumerate(shots):
        label = f"shot {i + 1}"
        if not isinstance(entry, dict):
            raise ManifestError(f"{label}: is not an object", path)
        name = entry.get("name")
        if not isinstance(name, str) or not NAME.match(name):
            raise ManifestError(f"{label}: field 'name' must be a folder name (letters, digits, _ . -), "
                                f"got {name!r}", path)
        label = f"shot {name!r}"
        if name in names:
            raise ManifestError(f"{label}: field 'name' is used by another shot", path)
        names.add(name)
        unknown = sorted(set(entry) - set(FIELDS))
        if unknown:
            raise ManifestError(f"{label}: unknown field {unknown[0]!r} (fields: {', '.join(FIELDS)})", path)
        values = {}
        for field in PATH_FIELDS:
            value = entry.get(field)
            if value is None:
                continue
            if not isinstance(value, str) or not value:
                raise ManifestError(f"{label}: field {field!r} must be a path", path)
            full = os.path.normpath(os.path.join(folder, value))
            if not os.path.isfile(full):
                raise ManifestError(f"{label}: field {field!r}: no such file {full}", path)
            values[field] = full
        if "source" not in values:
            raise ManifestError(f"{label}: field 'source' is missing", path)
        if ("target" in values) == ("target_rest" in values):
            raise ManifestError(f"{label}: give exactly one of the fields 'target' and 'target_rest'", path)
        for field in ("markers", "source_rest"):
            if field in values and "target_rest" not in values:
                raise ManifestError(f"{label}: field {field!r} needs 'target_rest' (the transfer shortcut)", path)
        options = entry.get("options", {})
        if not isinstance(options, dict):
            raise ManifestError(f"{label}: field 'options' must be an object", path)
        bad = sorted(set(options) - known)
        if bad:
            raise ManifestError(f"{label}: field 'options': unknown option {bad[0]!r}", path)
        try:
            RetargetOptions(**options)
        except (TypeError, ValueError, RetargetError) as exc:      # RetargetError: an option the model does not use
            raise ManifestError(f"{label}: field 'options': {str(exc).replace('RetargetOptions: ', '')}",
                                path) from None
        out.append(Shot(name=name, options=tuple(sorted(options.items())), **values))
    return out


# ------------------------------------------------------------------ stamps and shared work

def file_digest(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def shot_stamp(shot: Shot) -> dict:
    """What a shot's output depends on: its inputs' content hashes, its options, the tool's version."""
    return {"tool_version": __version__,
            "inputs": {field: file_digest(p) for field, p in shot.inputs().items()},
            "options": shot.retarget_options().stamp()}


def correspondence_key(shot: Shot) -> str | None:
    """The shared-work key of a transfer shot: its rest meshes (or the source's first frame) and
    markers, by content; None for a shot that needs no transfer."""
    if not shot.target_rest:
        return None
    parts = [("rest", file_digest(shot.source_rest)) if shot.source_rest else ("first frame", file_digest(shot.source)),
             file_digest(shot.target_rest), file_digest(shot.markers) if shot.markers else "named markers"]
    return hashlib.sha256(json.dumps(parts).encode()).hexdigest()[:16]


def shot_paths(folder: str, name: str) -> dict:
    base = os.path.join(folder, name)
    return {"folder": base, "output": os.path.join(base, f"{name}.usdc"), "report": os.path.join(base, "report.json"),
            "stamp": os.path.join(base, "stamp.json"), "plots": os.path.join(base, "plots")}


def is_done(folder: str, shot: Shot, stamp: dict) -> bool:
    paths = shot_paths(folder, shot.name)
    if not (os.path.exists(paths["output"]) and os.path.exists(paths["stamp"])):
        return False
    try:
        with open(paths["stamp"], encoding="utf-8") as fh:
            return json.load(fh) == json.loads(json.dumps(stamp))
    except (OSError, ValueError):
        return False


# ------------------------------------------------------------------ tasks (run on the workers)

def correspondence_task(shot: Shot, cache: str) -> dict:
    """Compute one shared correspondence into `cache` (pipeline.prepare_correspondence)."""
    from .pipeline import prepare_correspondence

    os.makedirs(os.path.dirname(cache), exist_ok=True)
    return {**prepare_correspondence(shot.source, shot.source_rest, shot.target_rest, shot.markers, cache),
            "pid": os.getpid()}


def shot_task(shot: Shot, folder: str, stamp: dict, correspondence: dict | None = None) -> dict:
    """Run one shot in a child process of its own (run_shot), and return its row.

    A Dask task runs in a worker thread, and pymeshlab (the mass step's hole capping) corrupts
    the heap when it runs outside a process's main thread: glibc then aborts the worker with
    "malloc_consolidate(): unaligned fastbin chunk detected" (reproduced with a plain
    threading.Thread). In the child the shot runs on the main thread, and a shot that crashes
    takes only its child down. The child dies with its worker (PR_SET_PDEATHSIG)."""
    import signal
    import subprocess
    import sys
    import tempfile

    def die_with_parent():                 # Linux: the child gets SIGKILL when the worker dies
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)
        except OSError:                    # pragma: no cover - not Linux
            pass

    with tempfile.TemporaryDirectory(prefix="usd-retarget-shot-") as tmp:
        job, out = os.path.join(tmp, "job.json"), os.path.join(tmp, "row.json")
        with open(job, "w", encoding="utf-8") as fh:
            json.dump({"shot": dataclasses.asdict(shot), "folder": folder, "stamp": stamp,
                       "correspondence": correspondence}, fh)
        proc = subprocess.run([sys.executable, "-m", "usd_retarget.batch", job, out], capture_output=True,
                              text=True, preexec_fn=die_with_parent if sys.platform.startswith("linux") else None)
        if proc.returncode == 0 and os.path.exists(out):
            with open(out, encoding="utf-8") as fh:
                return json.load(fh)
        tail = (proc.stderr or "").strip().splitlines()
        return {"name": shot.name, "status": "failed", "output": None, "momentum": None, "success": False,
                "seconds": 0.0, "error": f"the shot's process ended with status {proc.returncode}"
                                         + (f": {tail[-1]}" if tail else "")}


def run_shot(shot: Shot, folder: str, stamp: dict, correspondence: dict | None = None) -> dict:
    """Run one shot into folder/<name>/; a bad shot returns its one-line error, never raises."""
    import shutil

    from .usd.files import write_json_atomic
    from .pipeline import retarget, stages

    paths = shot_paths(folder, shot.name)
    t0 = time.perf_counter()
    row = {"name": shot.name, "status": "failed", "output": None, "error": None, "momentum": None,
           "success": False, "seconds": 0.0}
    try:
        os.makedirs(paths["folder"], exist_ok=True)
        if os.path.exists(paths["stamp"]):             # stale until this run completes
            os.unlink(paths["stamp"])
        if os.path.isdir(paths["plots"]):
            shutil.rmtree(paths["plots"])
        result = retarget(shot.source, shot.target, paths["output"], shot.retarget_options(),
                          target_rest=shot.target_rest, source_rest=shot.source_rest, markers=shot.markers,
                          force=True, progress=False, plots=paths["plots"] if stages.plotting_available() else None,
                          cache=correspondence["cache"] if correspondence else None)
        report = result.report
        write_json_atomic(paths["report"], report)
        row["momentum"] = {k: report["momentum"][k]["total_rms"] for k in ("before", "after")}
        row["success"] = bool(report["objective"]["success"])
        if result.output:
            write_json_atomic(paths["stamp"], stamp)           # last: the shot is complete
            row.update(status="ok", output=result.output)
        else:
            row["error"] = f"not converged: {report['objective']['message']}"
    except RetargetError as exc:
        row["error"] = str(exc)
    except Exception as exc:  # noqa: BLE001 - one shot's bug must not stop the others
        row["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    row["seconds"] = time.perf_counter() - t0
    return row


# ------------------------------------------------------------------ the batch

def run_batch(manifest, folder, *, workers: int | None = None, scheduler: str | None = None,
              force: bool = False, progress: bool = False, say=None, retries: int = 2) -> dict:
    """Run every shot of a manifest; returns the report
    {"scheduler", "workers", "correspondences", "shots": [{name, status, output, error, momentum,
    success, seconds}]}. Writes folder/summary.md."""
    from distributed import Client, LocalCluster, as_completed

    say = say or (lambda text: None)
    shots = load_manifest(manifest)                    # every check before any work
    folder = os.path.abspath(os.fspath(folder))
    os.makedirs(folder, exist_ok=True)
    stamps = {s.name: shot_stamp(s) for s in shots}
    todo = [s for s in shots if force or not is_done(folder, s, stamps[s.name])]
    rows = {s.name: {"name": s.name, "status": "skipped", "output": shot_paths(folder, s.name)["output"],
                     "error": None, "momentum": None, "success": True, "seconds": 0.0}
            for s in shots if s not in todo}
    for name in rows:
        say(f"{name}: skipped (its output and stamp match)")
    cluster = None
    address = scheduler
    correspondences = []
    if todo:
        if scheduler:
            client = Client(scheduler)
        else:
            cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                                   processes=True, dashboard_address=None)
            client = Client(cluster)
            address = cluster.scheduler_address
        try:
            shared, groups = {}, {}                  # key -> its task's future, and its report entry
            keys = {shot.name: correspondence_key(shot) for shot in todo}
            for shot in todo:
                key = keys[shot.name]
                if key is None:
                    continue
                if key not in shared:
                    cache = os.path.join(folder, CORRESPONDENCE_FOLDER, f"{key}.correspondence.npz")
                    shared[key] = client.submit(correspondence_task, shot, cache, key=f"correspondence-{key}",
                                                retries=retries, pure=False)
                    groups[key] = {"key": key, "cache": cache, "shots": []}
                    correspondences.append(groups[key])
                groups[key]["shots"].append(shot.name)
            futures = {client.submit(shot_task, shot, folder, stamps[shot.name],
                                     shared.get(keys[shot.name]), key=f"shot-{shot.name}",
                                     retries=retries, pure=False): shot.name for shot in todo}
            bar = None
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=len(futures), desc="shots", unit="shot")
            for future in as_completed(futures):
                name = futures[future]
                try:
                    row = future.result()
                except Exception as exc:  # noqa: BLE001 - e.g. its correspondence failed
                    row = {"name": name, "status": "failed", "output": None, "momentum": None, "success": False,
                           "seconds": 0.0, "error": str(exc).splitlines()[0] if str(exc) else type(exc).__name__}
                rows[name] = row
                if bar is not None:
                    bar.update(1)
                say(_line(row))
            if bar is not None:
                bar.close()
            for c in correspondences:
                f = shared[c["key"]]
                c["computed"] = f.status == "finished"
                if c["computed"]:
                    c.update({k: v for k, v in f.result().items() if k in ("seconds", "pid")})
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    report = {"scheduler": address, "workers": workers, "correspondences": correspondences,
              "shots": [rows[s.name] for s in shots]}
    write_summary(os.path.join(folder, "summary.md"), report)
    return report


def _line(row: dict) -> str:
    if row["status"] == "ok":
        m = row["momentum"]
        return f"{row['name']}: ok in {row['seconds']:.1f} s, momentum {m['before']:.4g} -> {m['after']:.4g} kg*m/s"
    return f"{row['name']}: {row['status']}: {row['error']}"


def write_summary(path: str, report: dict) -> None:
    """A readable table of the shots (Markdown)."""
    from .usd.files import write_text_atomic

    lines = ["# Batch summary", "", f"Scheduler: {report['scheduler'] or '(nothing to run)'}", "",
             "| shot | status | momentum before → after (kg·m/s) | seconds | output or error |",
             "|---|---|---|---|---|"]
    for row in report["shots"]:
        m = row["momentum"]
        moved = f"{m['before']:.4g} → {m['after']:.4g}" if m else ""
        where = row["output"] if row["status"] != "failed" else (row["error"] or "").replace("|", "\\|")
        lines.append(f"| {row['name']} | {row['status']} | {moved} | {row['seconds']:.1f} | {where} |")
    failed = sum(r["status"] == "failed" for r in report["shots"])
    lines += ["", f"{len(report['shots'])} shots: {len(report['shots']) - failed} ok or skipped, {failed} failed."]
    write_text_atomic(path, "\n".join(lines) + "\n")


def _main(argv) -> int:
    """`python -m usd_retarget.batch JOB.json ROW.json`: one shot (shot_task's child process),
    which is an entry point of its own: its process is tuned as the CLI's is
    (usd_retarget.cli.process; USD_RETARGET_TUNE_PROCESS=0 turns that off)."""
    from .cli.process import tuned_process

    with tuned_process():
        return _run_job(argv)


def _run_job(argv) -> int:
    import warnings

    from .usd.files import write_json_atomic

    with open(argv[0], encoding="utf-8") as fh:
        job = json.load(fh)
    spec = job["shot"]
    shot = Shot(**{**spec, "options": tuple(tuple(pair) for pair in spec["options"])})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        row = run_shot(shot, job["folder"], job["stamp"], job["correspondence"])
    write_json_atomic(argv[1], row)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(_main(sys.argv[1:]))
