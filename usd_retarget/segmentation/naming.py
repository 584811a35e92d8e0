"""Body-part names for segments, from the first frame, the segments' tree and the ground contacts.

The rules, in order (docs/method.md, "Segment names"):

1. **Axes.** Up is the stage's. Forward is the body's travel along the ground when it travels
   (its mean vertex moves faster than TRAVEL_SPEED body heights per second), else against the
   ground's belt (a treadmill clip's feet move backwards), else the longest horizontal axis of
   the first frame. Left is up × forward (right-handed).
2. **Trunk:** the segment with the largest surface area. The segments' tree is the
   breadth-first tree of their adjacency from it.
3. **Feet:** segments that touch the ground in some frame (ground.Ground.contact) with no such
   segment below them in the tree. Each foot's **leg** runs up the tree while a segment holds
   that foot alone below it and its centre is below the trunk's; from the top, its parts are
   `upper`, `lower` (`lower_2`, …) and `foot`. With three or more legs each is `fore` or `hind`
   (its top segment's centre ahead of the legs' median or not: a trunk segment that holds the
   neck and head has its centre forward of the hips, so the trunk's centre does not split them);
   a leg whose centre is off the
   trunk's by more than SIDE_OFFSET of the body height to one side is `left` or `right`:
   `fore_left_foot`.
4. **The rest:** a segment whose centre is more than PART_REACH of the body's length ahead of the
   trunk's, or PART_REACH of its height above it, is on the head: `head` where nothing of the
   head is below it in the tree, `neck` otherwise. One as far behind is `tail`. One as far to a
   side is that side's `arm`. Any other is `chest` (ahead of the trunk's centre) or `hips`.
5. A name given twice gets `_2`, `_3`, … in segment order; so does one that another prim under
   the mesh already has (avoid: the subsets are prims named by it).

A JSON map {name: new name} overrides any of them (rename_segments).
"""

from __future__ import annotations

import json

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order

__all__ = ["body_part_names", "rename_segments", "read_names_map", "avoid", "TRAVEL_SPEED", "SIDE_OFFSET", "PART_REACH"]

TRAVEL_SPEED = 0.1     # body heights per second: slower travel or belt does not set forward
SIDE_OFFSET = 0.02     # of the body height: a leg this far to one side of the trunk's centre has a side
PART_REACH = 0.15      # of the body's length (height, width): how far from the trunk's centre a part starts


def body_part_names(points: np.ndarray, seconds: np.ndarray, triangles: np.ndarray, vertex_labels: np.ndarray,
                    adjacency: np.ndarray, up: int, contact: np.ndarray | None = None,
                    belt: np.ndarray | None = None) -> tuple:
    """Names (S,) for the segments (module docstring).

    points: (F, V, 3) any units (only the first and last frames and the heights are read);
    seconds (F,); triangles (T, 3); vertex_labels (V,) segment of each vertex; adjacency (P, 2);
    up: the up axis; contact: (F, S) bool, segments on the ground (None: the segments whose lowest
    point comes within PART_REACH of the body height of the clip's lowest); belt: (3,) the
    ground's belt velocity in the points' units per second (None: no belt)."""
    p0 = np.asarray(points[0], dtype=np.float64)
    lab = np.asarray(vertex_labels, dtype=np.int64)
    s = int(lab.max()) + 1 if lab.size else 0
    if s == 0:
        return ()
    along = [i for i in range(3) if i != up]
    count = np.maximum(np.bincount(lab, minlength=s), 1)
    centre = np.stack([np.bincount(lab, weights=p0[:, k], minlength=s) for k in range(3)], axis=1) / count[:, None]
    tri = np.asarray(triangles, dtype=np.int64)
    area = 0.5 * np.linalg.norm(np.cross(p0[tri[:, 1]] - p0[tri[:, 0]], p0[tri[:, 2]] - p0[tri[:, 0]]), axis=1)
    seg_area = np.bincount(lab[tri[:, 0]], weights=area, minlength=s)
    height = float(np.ptp(p0[:, up])) or 1.0
    # forward along the ground
    duration = float(seconds[-1] - seconds[0]) if len(seconds) > 1 else 0.0
    travel = (np.asarray(points[-1], np.float64).mean(axis=0) - p0.mean(axis=0)) / duration if duration > 0 \
        else np.zeros(3)
    travel[up] = 0.0
    b = np.zeros(3) if belt is None else np.asarray(belt, np.float64).copy()
    b[up] = 0.0
    if np.linalg.norm(travel) > TRAVEL_SPEED * height:
        forward = travel
    elif np.linalg.norm(b) > TRAVEL_SPEED * height:
        forward = -b
    else:
        flat = p0[:, along] - p0[:, along].mean(axis=0)
        axis = np.linalg.eigh(flat.T @ flat)[1][:, -1]
        forward = np.zeros(3)
        forward[along] = axis
    forward = forward / np.linalg.norm(forward)
    upv = np.zeros(3)
    upv[up] = 1.0
    left = np.cross(upv, forward)
    length = float(np.ptp(p0 @ forward)) or height
    width = float(np.ptp(p0 @ left)) or height
    # the tree from the trunk
    root = int(np.argmax(seg_area))
    adj = np.asarray(adjacency, dtype=np.int64).reshape(-1, 2)
    graph = sp.coo_matrix((np.ones(len(adj)), (adj[:, 0], adj[:, 1])), shape=(s, s)).tocsr()
    order, pred = breadth_first_order(graph, root, directed=False, return_predecessors=True)
    parent = np.where(pred < 0, -1, pred)
    parent[root] = -1
    reached = np.zeros(s, dtype=bool)
    reached[order] = True
    below = np.zeros((s, s), dtype=bool)                  # below[a, b]: b is in a's subtree (b = a too)
    for c in order[::-1]:                                 # a loop over segments, leaves first
        below[c, c] = True
        if parent[c] >= 0:
            below[parent[c]] |= below[c]
    # feet and legs
    if contact is not None and np.asarray(contact).any():
        touching = np.asarray(contact, dtype=bool).any(axis=0)
    else:
        low = np.full(s, np.inf)
        np.minimum.at(low, lab, np.asarray(points)[..., up].min(axis=0))
        touching = low <= low.min() + PART_REACH * height
    feet = [int(c) for c in order if c != root and touching[c] and touching[below[c]].sum() == 1]
    names = [None] * s
    names[root] = "trunk"
    legs = []
    for foot in feet:
        chain = [foot]
        p = parent[foot]
        while p >= 0 and p != root and below[p, feet].sum() == 1 and centre[p, up] < centre[root, up]:
            chain.append(int(p))
            p = parent[p]
        legs.append(chain[::-1])                          # from the top down to the foot
    tops = np.array([centre[chain[0]] @ forward for chain in legs])
    middle = float(np.median(tops)) if tops.size else 0.0
    for chain, top in zip(legs, tops):
        rel = centre[chain] - centre[root]
        parts = (["foot"] if len(chain) == 1 else ["upper"] + ["lower"] * (len(chain) - 2) + ["foot"])
        prefix = []
        if len(legs) >= 3:
            prefix.append("fore" if top > middle else "hind")
        side = float(rel.mean(axis=0) @ left)
        if abs(side) > SIDE_OFFSET * height:
            prefix.append("left" if side > 0 else "right")
        for c, part in zip(chain, parts):
            names[c] = "_".join(prefix + [part])
    head = np.zeros(s, dtype=bool)
    for c in range(s):
        if names[c] is None and reached[c]:
            rel = centre[c] - centre[root]
            ahead, side, rise = rel @ forward, rel @ left, rel[up]
            if ahead > PART_REACH * length or rise > PART_REACH * height:
                head[c] = True
            elif ahead < -PART_REACH * length:
                names[c] = "tail"
            elif abs(side) > PART_REACH * width:
                names[c] = "left_arm" if side > 0 else "right_arm"
            else:
                names[c] = "chest" if ahead > 0 else "hips"
    for c in np.flatnonzero(head):
        names[c] = "neck" if (head & below[c]).sum() > 1 else "head"
    for c in range(s):
        if names[c] is None:                              # not reached from the trunk: apart
            names[c] = "part"
    return avoid(names, ())


def avoid(names, taken) -> tuple:
    """names with each one that is in `taken` (other prims under the mesh) or repeated given the
    next free suffix `_2`, `_3`, …"""
    used = set(taken)
    out = []
    for n in names:
        new, k = n, 1
        while new in used:
            k += 1
            new = f"{n}_{k}"
        used.add(new)
        out.append(new)
    return tuple(out)


def read_json(path: str):
    """A segment file's JSON (--segment-names, --mapping); SegmentationError naming the file when
    it is missing or not JSON."""
    from ..errors import SegmentationError

    try:
        with open(path) as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise SegmentationError("no such file", path) from None
    except (OSError, ValueError) as exc:
        raise SegmentationError(f"not valid JSON ({exc})", path) from None


def read_names_map(path: str) -> dict:
    """--segment-names: a JSON object {segment name: new name}. Raises SegmentationError (naming
    the file) on unreadable JSON or a value that is not a non-empty string."""
    from ..errors import SegmentationError

    data = read_json(path)
    if not isinstance(data, dict) or not all(isinstance(v, str) and v for v in data.values()):
        raise SegmentationError("must be a JSON object {segment name: new name}", path)
    return data


def rename_segments(names, mapping: dict, path: str = "", taken=()) -> tuple:
    """names with mapping {old: new} applied; a key that names no segment, a new name that is not a
    USD identifier (the subsets are prims named by it) or a result with a name twice raises
    SegmentationError naming `path`."""
    from ..errors import SegmentationError

    unknown = [k for k in mapping if k not in names]
    if unknown:
        raise SegmentationError(f"no segment {unknown[0]!r} (segments: {', '.join(names)})", path)
    import re

    bad = [v for v in mapping.values() if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", v)]
    if bad:
        raise SegmentationError(f"{bad[0]!r} cannot name a segment's subset prim (letters, digits and _, "
                                "not first a digit)", path)
    clash = sorted(set(mapping.values()) & set(taken))
    if clash:
        raise SegmentationError(f"{clash[0]!r} is another prim under the mesh", path)
    out = tuple(mapping.get(n, n) for n in names)
    if len(set(out)) != len(out):
        twice = sorted({n for n in out if out.count(n) > 1})
        raise SegmentationError(f"the names would repeat {', '.join(twice)}", path)
    return out
