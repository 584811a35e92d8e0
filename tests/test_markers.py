"""Tests for usd_retarget.markers: reading marker JSON, validation, pairing by name."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from usd_retarget.errors import MarkerError
from usd_retarget.transfer.markers import (
    MIN_MARKERS,
    check_marker_spread,
    load_marker_json,
    pair_named_markers,
    validate_markers,
)

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "stages"


def _write(tmp_path, content, name="m.json"):
    p = tmp_path / name
    p.write_text(content if isinstance(content, str) else json.dumps(content))
    return p


def test_bare_list_and_object_forms(tmp_path):
    bare = load_marker_json(_write(tmp_path, [[0, 5], [3, 7]], "a.json"))
    obj = load_marker_json(_write(tmp_path, {"pairs": [[0, 5], [3, 7]], "note": "x"}, "b.json"))
    assert bare.dtype == np.int64 and bare.shape == (2, 2)
    assert_array_equal(bare, [[0, 5], [3, 7]])
    assert_array_equal(obj, bare)


def test_one_based_index_base_is_converted(tmp_path):
    pairs = load_marker_json(_write(tmp_path, {"pairs": [[1, 1], [4, 9]], "index_base": 1}))
    assert_array_equal(pairs, [[0, 0], [3, 8]])


@pytest.mark.parametrize("content, fragment", [
    ("[[0, 1], [2, 3]", "malformed JSON"),
    ({"markers": [[0, 1]]}, '"pairs"'),
    ([[0, 1, 2]], "not [source, target]"),
    ([[0, 1.5]], "non-integer"),
    ([[0, "3"]], "non-integer"),
    ([[True, 3]], "non-integer"),
    ([[0, -3]], "negative"),
    ({"pairs": 3}, "JSON list"),
])
def test_malformed_files_name_the_file(tmp_path, content, fragment):
    path = _write(tmp_path, content)
    with pytest.raises(MarkerError) as info:
        load_marker_json(path)
    message = str(info.value)
    assert str(path) in message and fragment in message
    assert "\n" not in message


def test_missing_file(tmp_path):
    with pytest.raises(MarkerError, match="cannot read"):
        load_marker_json(tmp_path / "absent.json")


def test_validate_range_and_duplicates():
    pairs = np.array([[0, 1], [2, 3], [0, 1]])
    assert_array_equal(validate_markers(pairs, 5, 5), [[0, 1], [2, 3]])     # exact repeat dropped
    with pytest.raises(MarkerError, match=r"target index 9 out of range.*5 vertices"):
        validate_markers([[0, 9]], 5, 5, path="m.json")
    with pytest.raises(MarkerError, match="m.json"):
        validate_markers([[7, 1]], 5, 5, path="m.json")
    with pytest.raises(MarkerError, match="negative|out of range"):
        validate_markers([[-1, 1]], 5, 5)
    with pytest.raises(MarkerError, match=r"source vertex 0 is paired with different target vertices \[1, 2\]"):
        validate_markers([[0, 1], [0, 2]], 5, 5)
    with pytest.raises(MarkerError, match="target vertex 1 is paired"):
        validate_markers([[0, 1], [3, 1]], 5, 5)
    with pytest.raises(MarkerError, match="integers"):
        validate_markers(np.array([[0.5, 1.0]]), 5, 5)
    assert validate_markers([], 5, 5).shape == (0, 2)


def test_marker_spread_needs_four_non_coplanar():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]], float)
    check_marker_spread([[0, 0], [1, 1], [2, 2], [3, 3]], pts, pts)         # a tetrahedron: fine
    with pytest.raises(MarkerError, match=f"too few markers: 3 pair.*at least {MIN_MARKERS}"):
        check_marker_spread([[0, 0], [1, 1], [2, 2]], pts, pts)
    with pytest.raises(MarkerError, match="coplanar on the target"):
        check_marker_spread([[0, 0], [1, 1], [2, 2], [3, 4]], pts, pts)


def test_pair_named_markers():
    pairs = pair_named_markers(["nose", "tail", "hoofL"], [10, 20, 30],
                               ["hoofL", "nose", "tail"], [7, 8, 9])
    assert_array_equal(pairs, [[10, 8], [20, 9], [30, 7]])
    with pytest.warns(UserWarning, match="one mesh only"):
        pairs = pair_named_markers(["a", "b"], [1, 2], ["b", "c"], [5, 6])
    assert_array_equal(pairs, [[2, 5]])
    with pytest.raises(MarkerError, match="used more than once"):
        pair_named_markers(["a", "a"], [1, 2], ["a"], [5])
    with pytest.raises(MarkerError, match="2 marker names but 1"):
        pair_named_markers(["a", "b"], [1], ["a"], [5])
    with pytest.raises(MarkerError, match="no name in common"):
        pair_named_markers(["a"], [1], ["b"], [5])


def test_shared_horse_camel_markers():
    path = SHARED / "horse_camel_markers.json"
    if not path.exists():
        pytest.skip("../shared/stages is absent")
    pairs = validate_markers(load_marker_json(path), 8431, 21887, path=path)
    assert pairs.shape == (107, 2)
    assert_array_equal(pairs[0], [750, 3386])
