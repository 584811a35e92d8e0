"""Marker pairs tying source vertices to target vertices: reading, pairing by name and checking.

A marker pair is ``[source_vertex, target_vertex]``, zero-based indices into the points of
the source rest mesh and of the target rest mesh.  Pairs come from

- a JSON file: either a bare list ``[[s, t], ...]`` or an object with key ``"pairs"``
  (as ``../shared/stages/horse_camel_markers.json``); an optional ``"index_base": 1`` in the
  object marks one-based indices, which are converted;
- the stages themselves: each mesh carries ``retarget:markerIndices`` (int[]) and
  ``retarget:markerNames`` (token[] or string[], same length); equal names pair up
  (:func:`pair_named_markers`; the reading module does the USD part).

When the source and target topologies differ, deformation transfer needs at least
:data:`MIN_MARKERS` (= 4) pairs whose positions are not coplanar on either mesh: four
non-coplanar points are what it takes to pin down the affine placement of the source on
the target (:func:`check_marker_spread`).
"""

from __future__ import annotations

import json
import pathlib
import warnings

import numpy as np

from ..errors import MarkerError

MIN_MARKERS = 4
"""Fewest marker pairs accepted when topologies differ; they must not be coplanar."""

_COPLANAR_TOL = 1e-3
"""Smallest singular value of the centred marker cloud, relative to the largest, below which
the markers count as coplanar (or collinear)."""


def load_marker_json(path) -> np.ndarray:
    """Read marker pairs from a JSON file: returns (pairs, 2) int64, zero-based.

    Accepts ``[[s, t], ...]`` or ``{"pairs": [[s, t], ...], "index_base": 0|1, ...}``.
    Raises MarkerError naming the file for unreadable or malformed JSON, entries that are
    not pairs of integers, and negative indices.  Range checks need the meshes:
    see :func:`validate_markers`.
    """
    path = pathlib.Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise MarkerError(f"cannot read marker file ({exc.strerror or exc})", path=path) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MarkerError(f"malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}",
                          path=path) from None
    base = 0
    if isinstance(data, dict):
        if "pairs" not in data:
            raise MarkerError('JSON object has no "pairs" key (expected [[source, target], ...] '
                              'or {"pairs": [...]})', path=path)
        base = data.get("index_base", 0)
        if isinstance(base, bool) or base not in (0, 1):
            raise MarkerError(f'"index_base" must be 0 or 1, not {base!r}', path=path)
        data = data["pairs"]
    if not isinstance(data, list):
        raise MarkerError(f"marker pairs must be a JSON list of [source, target] pairs, "
                          f"not {type(data).__name__}", path=path)
    pairs = _as_pairs(data, path)
    if base == 1:
        if pairs.size and pairs.min() < 1:
            raise MarkerError('"index_base" is 1 but an index is 0 or negative', path=path)
        pairs = pairs - 1
    if pairs.size and pairs.min() < 0:
        row = int(np.argwhere(pairs < 0)[0, 0])
        raise MarkerError(f"pair {row} {pairs[row].tolist()} has a negative index", path=path)
    return pairs


def _as_pairs(items: list, path) -> np.ndarray:
    """Validate a list of [int, int] items into (n, 2) int64 (JSON integers only, no bools)."""
    for row, item in enumerate(items):
        if not (isinstance(item, (list, tuple)) and len(item) == 2):
            raise MarkerError(f"pair {row} is {json.dumps(item)[:60]}, not [source, target]", path=path)
        for value in item:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise MarkerError(f"pair {row} {json.dumps(item)[:60]} holds a non-integer index",
                                  path=path)
    return np.asarray(items, dtype=np.int64).reshape(-1, 2)


def validate_markers(pairs, source_vertex_count: int, target_vertex_count: int,
                     path=None) -> np.ndarray:
    """Check marker pairs against the meshes; returns the pairs with exact repeats removed.

    pairs: (n, 2) int-like [source vertex, target vertex]
    Raises MarkerError (message names `path` when given) for a wrong shape, non-integer,
    negative or out-of-range indices, and conflicting duplicates: one source vertex tied to
    two target vertices, or two source vertices tied to one target vertex (hard constraints
    that would collapse the source).  Order of first appearance is kept.
    """
    arr = np.asarray(pairs)
    if arr.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise MarkerError(f"marker pairs must have shape (n, 2), not {arr.shape}", path=path)
    if not np.issubdtype(arr.dtype, np.integer):
        if not np.issubdtype(arr.dtype, np.floating) or not np.all(np.isfinite(arr)) \
                or np.any(arr != np.round(arr)):
            raise MarkerError("marker indices must be integers", path=path)
    arr = arr.astype(np.int64)
    for column, count, side in ((0, source_vertex_count, "source"), (1, target_vertex_count, "target")):
        bad = np.flatnonzero((arr[:, column] < 0) | (arr[:, column] >= count))
        if bad.size:
            row = int(bad[0])
            raise MarkerError(f"pair {row} {arr[row].tolist()}: {side} index {int(arr[row, column])} "
                              f"out of range (the {side} mesh has {count} vertices; "
                              f"{bad.size} bad pair(s))", path=path)
    _, first = np.unique(arr, axis=0, return_index=True)
    arr = arr[np.sort(first)]
    for column, side, other in ((0, "source", "target"), (1, "target", "source")):
        values, counts = np.unique(arr[:, column], return_counts=True)
        if np.any(counts > 1):
            vertex = int(values[counts > 1][0])
            rows = np.flatnonzero(arr[:, column] == vertex)
            raise MarkerError(f"{side} vertex {vertex} is paired with different {other} vertices "
                              f"{arr[rows, 1 - column].tolist()}", path=path)
    return arr


def check_marker_spread(pairs, source_points, target_points, path=None,
                        minimum: int = MIN_MARKERS) -> None:
    """Raise MarkerError unless there are >= `minimum` pairs, non-coplanar on both meshes.

    pairs: (n, 2) int64 validated pairs; source_points: (Vs, 3); target_points: (Vt, 3)
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) < minimum:
        raise MarkerError(f"too few markers: {len(pairs)} pair(s) given, at least {minimum} "
                          f"non-coplanar pairs are needed when the source and target "
                          f"topologies differ", path=path)
    for side, pts in (("source", np.asarray(source_points)[pairs[:, 0]]),
                      ("target", np.asarray(target_points)[pairs[:, 1]])):
        sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
        if sv[0] <= 0 or sv[-1] < _COPLANAR_TOL * sv[0]:
            raise MarkerError(f"the {len(pairs)} markers are coplanar on the {side} mesh; "
                              f"at least {minimum} non-coplanar pairs are needed", path=path)


def pair_named_markers(src_names, src_idx, tgt_names, tgt_idx, path=None) -> np.ndarray:
    """Pair markers stored per mesh by equal names: returns (pairs, 2) int64.

    src_names: (n,) str, src_idx: (n,) int   (``retarget:markerNames``/``markerIndices``
    on the source mesh); tgt_names/tgt_idx likewise on the target.  Pairs come in the
    source's order.  Raises MarkerError for names/indices of different lengths, repeated
    names on one mesh, or no common name; names found on one mesh only are warned about.
    """
    sides = []
    for side, names, idx in (("source", src_names, src_idx), ("target", tgt_names, tgt_idx)):
        names = np.asarray([str(n) for n in names], dtype=object)
        idx = np.asarray(idx)
        if idx.size and not np.issubdtype(idx.dtype, np.integer):
            raise MarkerError(f"{side} marker indices must be integers", path=path)
        idx = idx.astype(np.int64).reshape(-1)
        if len(names) != len(idx):
            raise MarkerError(f"{side} has {len(names)} marker names but {len(idx)} marker indices",
                              path=path)
        uniq, counts = np.unique(names.astype(str), return_counts=True) if len(names) else ([], [])
        repeated = [str(u) for u, c in zip(uniq, counts) if c > 1]
        if repeated:
            raise MarkerError(f"{side} marker name(s) {repeated[:5]} used more than once", path=path)
        sides.append((names.astype(str), idx))
    (sn, si), (tn, ti) = sides
    common, s_pos, t_pos = np.intersect1d(sn, tn, assume_unique=True, return_indices=True)
    if common.size == 0:
        raise MarkerError("the source and target markers have no name in common", path=path)
    lonely = sorted(set(sn.tolist()) ^ set(tn.tolist()))
    if lonely:
        warnings.warn(f"{path + ': ' if path else ''}{len(lonely)} marker name(s) found on one "
                      f"mesh only, ignored: {lonely[:5]}", stacklevel=2)
    order = np.argsort(s_pos)
    return np.stack([si[s_pos[order]], ti[t_pos[order]]], axis=1).astype(np.int64)


__all__ = ["MIN_MARKERS", "load_marker_json", "validate_markers", "check_marker_spread",
           "pair_named_markers"]
