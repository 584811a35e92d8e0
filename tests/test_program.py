"""One program: every solver holds every term and constraint it is given, or refuses; models take
only their own options."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import SAMPLES
from usd_retarget import pipeline
from usd_retarget.cli import main
from usd_retarget.errors import OptionError
from usd_retarget.solvers.backends import BACKENDS, DEFAULT_TOL, METHODS, unheld


@pytest.fixture(scope="module")
def sample_target(tmp_path_factory, quadruped):
    """The sample camel made by the transfer (grounded, so the run has the ground's terms)."""
    folder = tmp_path_factory.mktemp("program")
    target = folder / "camel.target.usdc"
    assert main(["transfer", str(quadruped), "--source-rest", str(SAMPLES / "quadruped_rest.usdc"),
                 "--target-rest", str(SAMPLES / "camel_rest.usdc"), "--markers",
                 str(SAMPLES / "quadruped_camel_markers.json"), "-o", str(target), "--quiet"]) == 0
    return folder, target


def _run(quadruped, target, out, *flags):
    report = out.with_suffix(".json")
    status = main(["run", str(quadruped), str(target), "-o", str(out), "--report", str(report), "--quiet", *flags])
    return status, (json.loads(report.read_text()) if report.exists() else None)


@pytest.mark.parametrize("method", METHODS)
def test_ground_terms_through_every_method(sample_target, quadruped, method, capsys):
    """With the ground's terms each method holds every constraint, measured by name and on the
    written mesh, or refuses with exit 2, one line, and nothing written."""
    folder, target = sample_target
    out = folder / f"run_{method}.usdc"
    status, r = _run(quadruped, target, out, "--method", method)
    err = capsys.readouterr().err.strip()
    if method == "lm":                                  # not a COM-model method: refused at the options
        assert status == 2 and not out.exists() and r is None and len(err.splitlines()) == 1
        assert "--model com does not use --method lm" in err
    elif method in ("admm", "socp"):
        assert status == 0 and out.exists(), err
        c, g = r["constraints"], r["ground"]
        assert set(c["enforced"]) == set(c["violations"])
        assert {"skate", "floor", "stance_height", "stance_low"} <= set(g["enforced"])  # the ground's, named
        assert max(c["violations"].values()) <= DEFAULT_TOL                   # each within tolerance
        assert g["constraints"] and max(g["constraints"].values()) <= DEFAULT_TOL
        # and on the written mesh: no deeper under the ground, no more sliding, than the input
        assert g["after"]["penetration"] <= g["before"]["penetration"] + 1e-3
        assert g["after"]["skate_p95"] <= max(g["before"]["skate_p95"], 0.005) + 1e-4
        assert r["objective"]["method"] == "socp" or method == "admm"
    else:
        assert "general" not in BACKENDS[method].holds
        assert status == 2 and not out.exists() and r is None
        assert len(err.splitlines()) == 1, err
        assert str(target) in err and "--method bfgs cannot hold" in err
        assert "penetration" in err and "skate" in err and "use --method admm or socp" in err


def test_bfgs_runs_the_papers_problem(sample_target, quadruped):
    """Without the ground bfgs takes the problem and says so in the report."""
    folder, target = sample_target
    out = folder / "bfgs_no_ground.usdc"
    status, r = _run(quadruped, target, out, "--method", "bfgs", "--no-ground", "--allow-unconverged")
    assert status == 0 and out.exists()
    assert r["objective"]["method"] == "bfgs" and r["ground"] is None
    assert set(r["constraints"]["enforced"]) == set(r["constraints"]["violations"]) >= {"speed_max", "offset"}
    assert r["objective"]["final"] < r["objective"]["initial"]


def test_unheld_names_what_a_backend_cannot_hold():
    from usd_retarget.solvers.convex import AtLeast, LeastSquares
    import scipy.sparse as sp

    class _P:
        terms = [LeastSquares("total", sp.identity(3, format="csr"), np.zeros(3), form="momentum")]
        constraints = [AtLeast("penetration", "--no-penetration", ("a",), (1, 1), sp.csr_matrix(np.ones((1, 3))),
                               np.zeros(1), np.ones(1))]
    assert [c.name for c in unheld(_P, "bfgs")] == ["penetration"]
    assert unheld(_P, "admm") == [] and unheld(_P, "socp") == []
    from usd_retarget.solvers.convex import NormAtLeast

    _P.constraints = [NormAtLeast("reach", "--reach", ("a",), (1, 1), sp.identity(3, format="csr"), np.ones(1),
                                  np.ones(1))]                        # general and not convex
    assert [c.name for c in unheld(_P, "admm")] == ["reach"] and unheld(_P, "socp") == []


def test_every_model_method_pair_runs_or_is_refused():
    every = sorted({m for ms in pipeline.MODEL_METHODS.values() for m in ms})
    from usd_retarget.solvers.backends import methods_for

    assert set(pipeline.MODEL_METHODS["com"]) == set(methods_for("momentum")) == {"admm", "socp", "bfgs"}
    assert pipeline.MODEL_METHODS["articulated"] == ("lm",) and set(every) == set(METHODS)
    for model, methods in pipeline.MODEL_METHODS.items():
        assert pipeline.RetargetOptions(model=model).method == methods[0]      # the model's default
        for method in every:
            if method in methods:
                assert pipeline.RetargetOptions(model=model, method=method).method == method
            else:
                with pytest.raises(OptionError, match=f"--model {model} does not use --method {method}"):
                    pipeline.RetargetOptions(model=model, method=method)


@pytest.mark.parametrize("model, changes, flags", [
    ("articulated", {"epsilon": 0.1}, "--epsilon"),
    ("articulated", {"skate": False, "speed_factors": (0.2, 2.0)}, "--speed-factors, --no-skate"),
    ("articulated", {"time_limit": 5.0}, "--time-limit"),
    ("articulated", {"deform": "blend"}, "--deform"),
    ("com", {"angular_weight": 1.0}, "--angular-weight"),
    ("com", {"joint_limits": "limits.json", "seam_weight": 2.0}, "--joint-limits, --seam-weight"),
    ("com", {"contacts": "penetration"}, "--contacts"),
    ("articulated", {"penetration": False}, "--no-penetration"),
])
def test_options_a_model_does_not_use_are_refused(model, changes, flags):
    with pytest.raises(OptionError) as info:
        pipeline.RetargetOptions(model=model, **changes)
    assert f"--model {model} does not use {flags}" in str(info.value)
    pipeline.RetargetOptions(model=model)                                     # the defaults are fine


def test_cli_refuses_an_unused_option_before_any_work(sample_target, quadruped, capsys):
    folder, target = sample_target
    out = folder / "refused.usdc"
    assert main(["run", str(quadruped), str(target), "-o", str(out), "--model", "articulated",
                 "--epsilon", "0.1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--model articulated does not use --epsilon" in err
    assert not out.exists()


def _run_parser():
    from usd_retarget.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    return sub.choices["run"]


def test_run_flags_are_the_options_one_to_one():
    """Every option with a flag is a `run` flag with the option's own default and help, and every
    `run` flag that is not an input or output is an option."""
    from usd_retarget.pipeline.options import option_fields

    actions = {a.dest: a for a in _run_parser()._actions}
    flagged = {f.name: f for _, f in option_fields() if f.metadata["flag"]}
    for name, f in flagged.items():
        action = actions[name]
        assert f.metadata["flag"] in action.option_strings
        assert action.default == f.default and action.help == f.metadata["help"], name
    inputs = {"help", "source", "target", "prim", "target_rest", "source_rest", "markers", "plots", "output",
              "force", "delta_only", "report", "quiet", "verbose"}
    assert set(actions) - inputs == set(flagged)
    assert "delta_only" in pipeline.RetargetOptions().values()          # the shared output flag, an option too


def test_options_from_flags_and_groups():
    from usd_retarget.cli.run_cmd import options_of
    from usd_retarget.pipeline.options import GroundOptions

    args = _run_parser().parse_args(["s.usdc", "t.usdc", "-o", "o.usdc", "--segments", "9", "--no-skate",
                                     "--speed-factors", "0.2", "2", "--time-limit", "30", "--prim", "/S/Mesh"])
    o = options_of(args)
    assert (o.segments, o.skate, o.speed_factors, o.time_limit) == (9, False, (0.2, 2.0), 30.0)
    assert o.solver_settings == {"time_limit": 30.0} and o.groups["ground"].skate is False
    assert args.prim == ["/S/Mesh"]
    grouped = pipeline.RetargetOptions(ground_options=GroundOptions(balance=True), segments=9)
    assert grouped.balance and grouped.segments == 9 and grouped == grouped.replace()
    assert grouped.replace(balance=False) == pipeline.RetargetOptions(segments=9)
    with pytest.raises(AttributeError):
        grouped.segments = 3                                              # frozen
    with pytest.raises(TypeError, match="unknown option 'frobnicate'"):
        pipeline.RetargetOptions(frobnicate=1)


def test_run_takes_prim_for_both_stages(sample_target, quadruped, capsys):
    folder, target = sample_target
    out = folder / "prims.usdc"
    status = main(["run", str(quadruped), str(target), "-o", str(out), "--prim", "/Quadruped/Mesh", "/Nope",
                   "--quiet"])
    err = capsys.readouterr().err
    assert status == 2 and "/Nope" in err and not out.exists()


def _one_dimensional(bound: float, start: float = 0.0):
    """min ½ (x − 2)² per frame subject to x ≤ bound: a NonlinearProgram with a known answer
    (x = min(2, bound)); each frame's rows are [x − 2 (the term), x − bound (the inequality)]."""
    import scipy.sparse as sp

    from usd_retarget.solvers.nonlinear import Inequality, NonlinearProgram, ResidualTerm

    frames = 3

    def residuals(x):
        return np.stack([x - 2.0, x - bound], axis=1).ravel()

    def jacobian(x):
        return sp.csr_matrix(np.kron(np.eye(frames), np.ones((2, 1))))

    return NonlinearProgram((ResidualTerm("goal", 0, 1),), (), np.full(frames, start), frames, residuals, jacobian,
                            (Inequality("cap", "--cap", 1, 2, 1e-6),))


def test_lm_holds_an_inequality_by_augmented_lagrangian():
    from usd_retarget.solvers.nonlinear import solve_lm

    held = solve_lm(None, _one_dimensional(1.0), tol=1e-12, max_iter=200, outer=12)
    assert held.success and "cap" in held.enforced
    np.testing.assert_allclose(held.x, 1.0, atol=1e-5)                        # on the bound, not at 2
    assert held.violations["cap"] <= 1e-6
    free = solve_lm(None, _one_dimensional(5.0), tol=1e-12, max_iter=200)
    np.testing.assert_allclose(free.x, 2.0, atol=1e-6)                        # inactive: the plain optimum
    assert free.terms["goal"] < 1e-10


def test_lm_says_when_an_inequality_is_not_held():
    from usd_retarget.solvers.nonlinear import solve_lm

    res = solve_lm(None, _one_dimensional(1.0), tol=1e-12, max_iter=200, outer=1)    # one round: short of it
    assert not res.success and "cap" not in res.enforced
    assert "not held after 1 rounds: cap" in res.message and res.violations["cap"] > 1e-6


def test_lm_holds_inequalities_and_the_com_backends_refuse_them():
    from usd_retarget.solvers.backends import BACKENDS

    program = _one_dimensional(1.0)
    assert unheld(program, "lm") == []
    for method in ("admm", "socp", "bfgs"):
        assert [c.name for c in unheld(program, method)] == ["goal", "cap"]
    assert BACKENDS["lm"].can_hold(program.inequalities[0])


def test_ground_rows_see_each_vertex_as_the_carry_moves_it(sample_target, quadruped):
    """The COM model's ground rows (models.ground_terms.field_rows) are the carry's field: a row
    times the control points, less its start, is that vertex's height change under the field for
    any change of the COMs; "floor" and "stance_low" hold at the start; the sink term's start value
    is the weighted depth of the sunk frames."""
    import dataclasses

    from usd_retarget.models import ground_terms as gt
    from usd_retarget.models.com_model import carry_field, with_ground_terms
    from usd_retarget.pipeline.run import target_body
    from usd_retarget.pipeline.shot import build_shot, target_ground

    _, target = sample_target
    o = pipeline.RetargetOptions()
    shot = build_shot(str(quadruped), str(target), o)
    shot = dataclasses.replace(shot, ground=target_ground(shot))
    field = carry_field(shot, target_body(shot, o), o)
    prob = with_ground_terms(shot, o, field)
    g, up, f = shot.ground, shot.ground.up, prob.frames
    rng = np.random.default_rng(4)
    delta = rng.normal(size=prob.x0.shape) * 0.01
    z = prob.operator.coefficients(prob.x0 + delta).ravel()
    z0 = prob.operator.coefficients(prob.x0).ravel()
    frames = rng.integers(0, f, 40)
    vertices = rng.integers(0, shot.target.vertex_count, 40)
    rows = gt.field_rows(prob.operator, field, frames, vertices, up)
    moved = field.solve(delta)[frames, vertices, up]
    weights = field.rows(vertices)
    kept = np.where(np.abs(weights) >= gt.FIELD_PRUNE, weights, 0.0)
    expected = np.einsum("kj,kj->k", kept, delta[frames, :, up])          # the pruned field
    np.testing.assert_allclose(rows @ z - rows @ z0, expected, atol=1e-12)
    assert np.abs(expected - moved).max() <= 1e-3 * np.abs(delta).max() * prob.segments
    cons = {c.name: c for c in prob.extra}
    assert {"floor", "stance_low", "stance_height"} <= set(cons) and "penetration" not in cons
    assert ("flight" in cons) == bool(g.flight.any())
    for name in ("floor", "stance_low", "flight")[:2 + int("flight" in cons)]:
        assert cons[name].violation(z0).max() <= 1e-9, name                   # the start is feasible
    h = np.asarray(shot.target.points_m[:, :, up], np.float64) - g.height * shot.target.meters_per_unit
    m = h.min(axis=1)
    sink = {t.name: t for t in prob.extra_terms}.get("sink")
    if (m < 0).any():
        step = float(np.median(np.diff(shot.target.seconds)))
        rate = np.sqrt(gt.SINK_WEIGHT) * prob.masses.sum() / step
        assert sink.value(z0) == pytest.approx(float(((rate * m[m < 0]) ** 2).sum()), rel=1e-9)
    else:
        assert sink is None


def test_slide_angular_and_missed_floor_rows_through_the_field(sample_target, quadruped):
    """The COM model's slide term is the sum over every vertex near the ground in two frames of
    its slide under the field (to a constant), the angular rows are δL = Σ δ_j × b_j + a_j × δ̇_j
    (δ̇ by central differences),
    their bound holds at the start and their term is weight |L − L_goal|² / H² there, and
    missed_floor finds the vertices a sinking segment puts under the floor and none at the start,
    and missed_rows holds them."""
    import dataclasses

    from usd_retarget.models import com_model as cm
    from usd_retarget.models import ground_terms as gt
    from usd_retarget.pipeline.run import target_body
    from usd_retarget.pipeline.shot import build_shot, target_ground

    _, target = sample_target
    o = pipeline.RetargetOptions()
    shot = build_shot(str(quadruped), str(target), o)
    shot = dataclasses.replace(shot, ground=target_ground(shot))
    body = target_body(shot, o)
    field = cm.carry_field(shot, body, o)
    prob = cm.with_ground_terms(shot, o, field)
    g, op, unit = shot.ground, prob.operator, shot.target.meters_per_unit
    assert np.allclose(shot.new_travel, shot.plan.target.offset())        # the start is x0
    rng = np.random.default_rng(7)
    p = np.asarray(shot.target.points_m, np.float64)
    G = field.rows(np.arange(shot.target.vertex_count))
    along = list(g.along)
    limit = (g.height + gt.SLIDE_REACH * g.body_height) * unit
    dt = float(np.median(np.diff(shot.target.seconds)))
    rate2 = gt.SLIDE_WEIGHT * (prob.masses.sum() / dt) ** 2

    def vertex_sum(delta):
        total = 0.0
        for t, u in zip(range(prob.frames - 1), range(1, prob.frames)):
            near = (p[t, :, g.up] <= limit) & (p[u, :, g.up] <= limit)
            if near.any():
                s = p[u, near][:, along] - p[t, near][:, along] - np.asarray(g.belt)[along] * unit * dt
                s = s + G[near] @ (delta[u] - delta[t])[:, along]
                total += rate2 * (s ** 2).sum() / near.sum()
        return total

    slide = {t.name: t for t in prob.extra_terms if t is not None}["slide"]
    z0 = op.coefficients(prob.x0).ravel()
    deltas = [rng.normal(size=prob.x0.shape) * 0.005 for _ in range(2)]
    values = [slide.value(op.coefficients(prob.x0 + d).ravel()) - slide.value(z0) for d in deltas]
    assert values == pytest.approx([vertex_sum(d) - vertex_sum(0 * d) for d in deltas], rel=1e-6)

    ang = cm.angular_figures(shot, body, field)
    with_l = cm.with_angular_terms(prob, shot, ang)
    bound = [c for c in with_l.extra if c.name == "angular"][0]
    term = [t for t in with_l.extra_terms if t is not None and t.name == "angular"][0]
    assert bound.violation(z0).max() <= 1e-9
    gap = ang.start - ang.goal
    assert term.value(z0) == pytest.approx(cm.ANGULAR_WEIGHT / ang.height ** 2 * float((gap ** 2).sum()), rel=1e-9)
    d = deltas[0]
    z = op.coefficients(prob.x0 + d).ravel()
    from usd_retarget.geometry.com import central_differences

    d_rate = (central_differences(op.seconds, op.periodic) @ d.reshape(prob.frames, -1)).reshape(d.shape)
    predicted = np.cross(d, ang.b).sum(axis=1) + np.cross(ang.a, d_rate).sum(axis=1)
    np.testing.assert_allclose((bound.A @ (z - z0)).reshape(-1, 3), predicted, atol=1e-9 * np.abs(predicted).max())

    h = gt.up_coordinates(shot.target.points_m, g.up)
    start_up = gt.start_heights(prob, shot.plan.target.offset(), shot.new_travel, g.up)
    assert gt.missed_floor(field, h, g, start_up, prob.x0, unit)[0].size == 0
    sunk = prob.x0.copy()
    sunk[:, 0, g.up] -= 0.05 * g.body_height * unit                         # segment 0 down by 5 % of H
    frames, vertices = gt.missed_floor(field, h, g, start_up, sunk, unit)
    assert frames.size
    new = h[frames, vertices] - g.height * unit + G[vertices, 0] * (-0.05 * g.body_height * unit)
    floor = np.minimum(0.0, h.min(axis=1) - g.height * unit)[frames]
    assert np.all(new < floor)
    # their rows (the re-solve's "floor_missed" block) hold at the start and are broken, each of
    # them, by the sunk solution
    block = gt.missed_rows(op, field, h, g, start_up, unit, (frames, vertices))
    assert np.isfinite(block.bound).sum() == frames.size
    assert block.violation(z0).max() <= 1e-9
    broken = block.violation(op.coefficients(sunk).ravel())
    assert np.all(broken[np.isfinite(block.bound)] > 0)
