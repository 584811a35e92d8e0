"""The shot matrix: `run` on variants of the shared horse gallop that a user's shots look like.

Each case writes a source and a target stage in a fixture (scaled, phase-shifted, travelling,
cut short, tiled long, a different build) and runs the whole method. The 480-frame case uses
the sample quadruped (sample_stages/, made by our generator: 2402 vertices) to keep the suite
short, and runs without the ground's terms so that it exercises the splitting solver on a long
clip. Every case must converge,
pass the physical-truth rule on the written mesh by the outside measure (tests/physics_check.py,
momenta about each body's travel path), give the travel --travel asks for (2 %), keep within the
constraint tolerances and keep the largest edge change at or below 10 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import SAMPLES, SHARED, horse_variant
from physics_check import momentum_error
from usd_retarget import pipeline
from usd_retarget.usd.reading import read_animation

HEADING = np.array([0.0, 0.0, 1.0])       # the horse faces +Z

#: name: (source variant, target variant, --travel, expected travel of the output)
#: expected: "target" (its own), "none", or a factor times the source's travel
CASES = {
    "in_place_to_travelling": ({}, {"scale": 1.5, "roll": 6, "travel": 2.0 * HEADING}, "keep", "target"),
    "travelling_to_in_place": ({"travel": 2.0 * HEADING}, {"scale": 1.5, "roll": 6}, "keep", "target"),
    "travelling_to_other_speed": ({"travel": 2.0 * HEADING}, {"scale": 1.5, "roll": 6, "travel": 5.0 * HEADING},
                                  "keep", "target"),
    "source_travel_scaled": ({"travel": 2.0 * HEADING}, {"scale": 1.5, "roll": 6}, "source", 1.5),
    "travel_removed": ({}, {"scale": 1.5, "roll": 6, "travel": 2.0 * HEADING}, "none", "none"),
    "ten_times_the_mass": ({}, {"scale": (2.0, 1.8, 2.78), "roll": 3}, "keep", "target"),
    "quarter_cycle_phase": ({}, {"roll": 6}, "keep", "target"),
    "not_looping": ({"frames": 30}, {"scale": 1.5, "roll": 6, "frames": 30}, "keep", "target"),
    "twenty_frames": ({"frames": 20}, {"scale": 1.5, "roll": 6, "frames": 20}, "keep", "target"),
    "four_hundred_eighty_frames": ({"tile": 10}, {"scale": 1.5, "roll": 6, "tile": 10}, "keep", "target"),
}
LONG = {"four_hundred_eighty_frames"}          # on the sample quadruped
#: each case's tests in one xdist group (pyproject: --dist loadgroup), so that one worker runs it
NAMES = [pytest.param(name, marks=pytest.mark.xdist_group(f"shot-{name}")) for name in CASES]


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    """run(name) -> (report, outside measure of the target, of the output, target path), each
    case run and measured once."""
    done = {}

    def run(name):
        if name not in done:
            src_kw, tgt_kw, travel, _ = CASES[name]
            if name in LONG:
                base = read_animation(SAMPLES / "quadruped_gallop.usdc")
            elif not SHARED.is_dir():
                pytest.skip("../shared/stages is absent")
            else:
                base = read_animation(SHARED / "horse_gallop.usdc")
            folder = tmp_path_factory.mktemp(name)
            source = horse_variant(folder / "source.usdc", base, prim="/Source/Mesh", **src_kw)
            target = horse_variant(folder / "target.usdc", base, prim="/Target/Mesh", **tgt_kw)
            out = folder / "out.usda"
            # the long case checks the splitting solver on a long clip. With the ground's terms its
            # ADMM run does not settle (the ballistic term against the stance constraints) and the
            # cone solver, whose cost grows with frames x segments, takes over (bench_ground.py)
            options = pipeline.RetargetOptions(travel=travel, ground=name not in LONG)
            res = pipeline.retarget(str(source), str(target), str(out), options, progress=False)
            periodic = res.report["periodic"]
            measured = ((momentum_error(str(source), str(target), periodic),
                         momentum_error(str(source), str(out), periodic)) if res.output else (None, None))
            done[name] = (res.report, *measured, target)
        return done[name]
    return run


@pytest.mark.parametrize("name", NAMES)
def test_shot_converges_within_constraints(shot, name):
    r, *_ = shot(name)
    assert r["objective"]["success"], r["objective"]["message"]
    assert r["output"]
    c = r["constraints"]
    assert c["max_length_violation"] <= 1e-3 * c["epsilon"]
    assert c["max_offset_violation"] <= 1e-3 * c["offset_bound"]
    top = max(b for _, b in c["speed_bounds"].values() if np.isfinite(b))
    assert c["max_speed_violation"] <= 1e-3 * top
    assert r["deformation"]["max_edge_change"] <= 0.10
    assert r["momentum"]["agreement"]["agree"]


@pytest.mark.parametrize("name", NAMES)
def test_shot_passes_the_physical_truth_rule(shot, name):
    r, before, after, _ = shot(name)
    if before["error_rms"] > 0.05 * before["source_rms"]:
        assert after["error_rms"] <= 0.5 * before["error_rms"], (before["error_rms"], after["error_rms"])
    else:
        assert after["error_rms"] <= before["error_rms"] + 0.01 * before["source_rms"]


@pytest.mark.parametrize("name", NAMES)
def test_shot_travels_as_asked(shot, name):
    r, initial, measured, target = shot(name)
    expected = CASES[name][3]
    if expected == "target":
        want = initial["target_travel"]
    elif expected == "none":
        want = np.zeros(3)
    else:
        want = expected * initial["source_travel"]
    # the outside measure of the written mesh and the report agree with the request along the
    # ground, within 2 % of the requested speed (and of 1 % of the body height per second for a
    # request of zero). Along up the ground decides: a clip cut mid-stride (twenty_frames) has a
    # vertical slope in its least-squares travel line that feet held on the ground cannot follow.
    anim = read_animation(str(target))
    along = [k for k in range(3) if k != anim.up_index]
    height = float(np.ptp(anim.points_m[0][:, anim.up_index]))
    slack = max(0.02 * float(np.linalg.norm(want[along])), 0.01 * height)
    assert np.linalg.norm((measured["target_travel"] - want)[along]) <= slack
    assert np.linalg.norm((np.asarray(r["travel"]["target_after"]["velocity"]) - want)[along]) <= slack
    assert r["travel"]["mode"] == CASES[name][2]


@pytest.mark.xdist_group("shot-in_place_to_travelling")
def test_travelling_cycle_is_periodic_in_its_co_moving_frame(shot):
    r, *_ = shot("in_place_to_travelling")
    assert r["periodic"] is True
    assert r["travel"]["target_before"]["speed"] == pytest.approx(2.0, rel=0.02)
    r, *_ = shot("not_looping")
    assert r["periodic"] is False
