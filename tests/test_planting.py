"""ground.planting: stance feet brought onto the ground by the legs alone."""

from __future__ import annotations

import numpy as np
import pytest

from usd_retarget.ground.planting import best_offset, leg_corrections, plant


def _strip(frames_low, height=1.0, rows=41, cols=3, width=0.1):
    """A body row on top of two vertical strips ("legs", each `rows` vertices tall), triangulated,
    translated per frame so that the left leg's foot is at frames_low[t] and the right one's 0.3 m
    higher (F, V, 3); returns points, triangles, the legs' vertex sets and the body's."""
    grids, tris, legs, start = [], [], [], 0
    for k, x0 in enumerate((0.0, 0.5)):
        y = np.linspace(0.3 * k, height, rows)
        x = x0 + np.linspace(0.0, width, cols)
        gx, gy = np.meshgrid(x, y, indexing="xy")                       # (rows, cols)
        grids.append(np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1))
        idx = start + np.arange(rows * cols).reshape(rows, cols)
        a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
        tris.append(np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]))
        legs.append(idx[:-1].ravel())                                   # the top row is the body's
        start += rows * cols
    rest = np.concatenate(grids)
    body = np.setdiff1d(np.arange(start), np.concatenate(legs))
    low = np.asarray(frames_low, dtype=np.float64)
    points = np.repeat(rest[None], low.size, axis=0)
    points[:, :, 1] += low[:, None]
    return points, np.concatenate(tris), legs, body


def test_best_offset_meets_the_deepest_and_the_highest_halfway():
    low, stance = np.array([-0.022, 0.023, 0.005, 0.0, 0.06]), np.array([True, True, True, True, False])
    assert best_offset(low, stance, 0.011) == pytest.approx(0.005)
    assert best_offset(np.array([-0.003, 0.004]), np.ones(2, bool), 0.011) == pytest.approx(0.003)


def test_leg_corrections_raise_sunk_legs_and_lower_the_lowest_floating_one():
    c = leg_corrections(np.array([[-0.01, 0.3], [0.02, 0.3], [0.02, -0.005]]), 0.0, np.array([True, True, False]), 0.004)
    np.testing.assert_allclose(c, [[0.01, 0.0], [-0.016, 0.0], [0.0, 0.005]])


def test_plant_puts_every_stance_frame_on_the_ground_through_the_legs_alone():
    """The left foot sinks 30 mm in one frame and floats 25 mm in another: after the plant every
    frame's lowest vertex is on the ground within the cap, the body row has moved by the one
    constant offset only, the strain of the field stays small (a change spread over the leg's
    metre), and a frame that needed nothing is not solved."""
    low = np.array([-0.003, -0.03, 0.025, -0.002])
    points, tri, legs, body = _strip(low)
    floor, cap = 0.0, 0.004
    out, info = plant(points, tri, legs, 1, floor, np.ones(low.size, bool), cap)
    lowest = out[:, :, 1].min(axis=1) - floor
    assert (lowest >= -1e-9).all() and (lowest <= cap + 1e-9).all(), lowest
    np.testing.assert_allclose(out[:, body, 1] - points[:, body, 1], info.offset, atol=1e-12)
    np.testing.assert_allclose(out[:, :, [0, 2]], points[:, :, [0, 2]])          # vertical only
    assert info.frames_solved == 2                      # the first and the last fit after the offset
    assert info.max_strain < 0.06
    assert np.array_equal(points[:, :, 1].min(axis=1), low)                      # the input is not modified


def test_only_a_standing_leg_is_lowered_when_the_stance_is_given():
    """leg_corrections(standing=...): the lowest standing leg is lowered, never a swinging one, and
    a frame with no standing leg is lowered nowhere; sunk legs are raised either way."""
    lows = np.array([[0.02, 0.03], [0.02, 0.03], [-0.01, 0.02]])
    standing = np.array([[False, True], [False, False], [False, False]])
    c = leg_corrections(lows, 0.0, np.ones(3, bool), 0.004, standing)
    np.testing.assert_allclose(c, [[0.0, -0.026], [0.0, 0.0], [0.01, 0.0]])
