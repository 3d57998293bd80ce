"""The falsifier on objectives whose counter-examples are known."""

from __future__ import annotations

import contextlib
import dataclasses
import json

import numpy as np
import pytest
from scipy.optimize import minimize

from cegil_gym.problems import Box, make_problem
from cegil_gym.rollout import trace_robustness
from cegil_gym.specs import PSTLParameter, PSTLSpec
from cegil_gym.stl import parse
from trainers.certificate import Certificate, judge
from trainers.falsify import DEFAULT_METHOD, METHODS, falsify, from_unit, nelder_mead

FLYING_ROBOT = make_problem("FlyingRobot-v0")
X0 = FLYING_ROBOT.x0
FREE = ~X0.fixed
SPAN = X0.high[FREE] - X0.low[FREE]
TARGET = np.array([0.3, 0.7, 0.6, 0.4])  # in X0's free dimensions scaled to [0, 1]
RADIUS = 0.12  # a ball of ~0.1% of X0: uniform sampling needs ~1000 simulations per hit


class Coast:
    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.zeros((*obs.shape[:-1], 2), np.float32), state


def distance_signals(states: np.ndarray) -> dict[str, np.ndarray]:
    """y(t) = distance of the trace's start from TARGET, held over the trace."""
    start = (states[..., :1, FREE] - X0.low[FREE]) / SPAN
    distance = np.linalg.norm(start - TARGET, axis=-1)
    return {"y": np.broadcast_to(distance, states.shape[:-1])}


# Violated exactly when the start lies within RADIUS of TARGET; rho = distance - RADIUS.
BALL = dataclasses.replace(
    FLYING_ROBOT,
    spec=PSTLSpec(
        parse("always(y >= r)"), (PSTLParameter("r", RADIUS, 0, 1, -1),), distance_signals
    ),
)


def funnel(radius: float, flat: float) -> PSTLSpec:
    """Violated within ``radius`` of TARGET; rho = min(distance, ``flat``) - ``radius``: flat
    (no hint where to look) farther than ``flat`` from TARGET, descending inside."""

    def signals(states: np.ndarray) -> dict[str, np.ndarray]:
        return {"y": np.minimum(distance_signals(states)["y"], flat)}

    return PSTLSpec(parse("always(y >= r)"), (PSTLParameter("r", radius, -1, 1, -1),), signals)


# A ball of 6.4e-5 of X0 (pi^2 r^4 / 2) in a funnel of 1.9% (r = 0.25) on a plateau.
RARE = dataclasses.replace(FLYING_ROBOT, spec=funnel(0.06, 0.25))
RARE_SHARE = np.pi**2 / 2 * 0.06**4


def ball_robustness(starts: np.ndarray) -> np.ndarray:
    """rho of BALL by hand: the distance of each start from TARGET (X0 scaled), less RADIUS."""
    return np.linalg.norm((starts[:, FREE] - X0.low[FREE]) / SPAN - TARGET, axis=1) - RADIUS


@pytest.mark.parametrize("method", ["global-nelder-mead", "cmaes"])
def test_finds_a_small_interior_region(method):
    """The ball holds ~0.1% of X0, so 300 uniform starts hit it 0.3 times on average (seed 1's
    random search: 0); a search that descends rho keeps sampling inside once it got there."""
    result = falsify(Coast(), BALL, budget=300, method=method, batch_size=16, seed=1)
    assert result.simulations == len(result.starts) == 300  # no stop_after: the whole budget
    np.testing.assert_allclose(result.robustness, ball_robustness(result.starts), atol=1e-12)
    inside = result.starts[ball_robustness(result.starts) < 0]
    assert len(inside) >= 20, f"{method}: {len(inside)} of 300 starts in the ball"
    rho = [t.robustness for t in result.counter_examples]
    assert rho == sorted(rho) and len(rho) == len(inside)
    found = {tuple(t.initial_state) for t in result.counter_examples}
    assert found == {tuple(s) for s in inside}


def test_cross_entropy_finds_a_rare_region_that_uniform_sampling_misses():
    """600 uniform starts meet the ball with probability 1 - (1 - 6.4e-5)^600 = 4%; the
    kernels around the lowest-rho starts lead into the funnel, then down it, into the ball."""
    assert 1 - (1 - RARE_SHARE) ** 600 < 0.04
    for seed in range(3):
        result = falsify(Coast(), RARE, budget=600, method="cross-entropy", seed=seed)
        assert result.simulations == 600
        assert len(result.counter_examples) >= 5, f"seed {seed}: {result.min_robustness}"
        inside = ball_robustness(result.starts) + RADIUS < 0.06  # within the ball
        assert inside.sum() == len(result.counter_examples)
    uniform = falsify(Coast(), RARE, budget=600, method="random", seed=0)
    assert not uniform.counter_examples  # as likely as 96%: seed 0 is one such


def test_cross_entropy_keeps_exploring_a_loop_that_never_violates():
    """With no violation to find, the kernels go down to rho's minimum and the defensive
    uniform share keeps sampling the rest of X0."""
    safe = dataclasses.replace(FLYING_ROBOT, spec=funnel(-0.01, 0.25))  # rho >= 0.01
    result = falsify(Coast(), safe, budget=3000, method="cross-entropy", seed=0)
    assert result.simulations == 3000 and not result.counter_examples
    assert result.min_robustness < 0.05  # down the funnel: 0.26 at its rim, 0.01 at its bottom
    u = (result.starts[:, FREE] - X0.low[FREE]) / SPAN
    far = np.linalg.norm(u - TARGET, axis=1) > 0.5
    assert 0.1 < far.mean() < 0.5  # and looked elsewhere too, a quarter of the batch uniform


def nan_inside(states: np.ndarray) -> dict[str, np.ndarray]:
    """y = the distance to TARGET, except NaN (a signal gone non-finite) within 0.3."""
    y = distance_signals(states)["y"]
    return {"y": np.where(y < 0.3, np.nan, y)}


NAN_BALL = dataclasses.replace(
    FLYING_ROBOT,
    spec=PSTLSpec(parse("always(y >= r)"), (PSTLParameter("r", 0, 0, 1, -1),), nan_inside),
)


def test_a_nan_robustness_is_a_violation_everywhere_it_is_counted():
    """A trace whose signals were not finite (rho NaN) is not one that satisfies: the
    falsifier, the judging and the certificate all count it."""
    starts = from_unit(X0, TARGET + np.array([[0, 0, 0, 0], [0.5, 0, 0, 0], [0, 0.01, 0, 0]]))
    judgement = judge(Coast(), NAN_BALL, starts, keep_counter_examples=True)
    assert np.isnan(judgement.robustness[[0, 2]]).all() and judgement.robustness[1] > 0
    assert judgement.violations == 2 and len(judgement.counter_examples) == 2
    certificate = Certificate.from_robustness(judgement.robustness, 0.95, seed=0)
    assert certificate.violations == 2 and np.isnan(certificate.rho_min)
    # the first round of a stopping validation ends at its first (NaN) violation
    assert judge(Coast(), NAN_BALL, starts, batch_size=1, stop_at_violation=True).violations
    result = falsify(Coast(), NAN_BALL, budget=2000, method="random", stop_after=1, seed=0)
    assert len(result.counter_examples) == 1 and np.isnan(result.min_robustness)
    assert np.isnan(result.counter_examples[0].robustness)


@pytest.mark.parametrize("method", METHODS)
def test_results_are_consistent(method):
    result = falsify(Coast(), BALL, budget=40, method=method, batch_size=16, seed=0)
    assert result.simulations == len(result.starts) == len(result.robustness) == 40
    assert X0.contains(result.starts).all()
    again = trace_robustness([np.repeat(s[None], 2, 0) for s in result.starts], BALL)
    np.testing.assert_allclose(result.robustness, again, atol=1e-12)
    assert result.min_robustness == result.robustness.min()
    n_cex = int((result.robustness < 0).sum())
    assert len(result.counter_examples) == n_cex


def test_stops_at_the_requested_count():
    everything = dataclasses.replace(
        FLYING_ROBOT,
        spec=PSTLSpec(
            parse("always(y >= r)"), (PSTLParameter("r", 2.0, 0, 5, -1),), distance_signals
        ),
    )
    result = falsify(Coast(), everything, budget=300, method="random", batch_size=8, stop_after=5)
    assert result.simulations == 8 and len(result.counter_examples) == 8


def test_corners_come_first_in_global_nelder_mead():
    result = falsify(Coast(), BALL, budget=16, method="global-nelder-mead", batch_size=16)
    corners = (result.starts[:, FREE] - X0.low[FREE]) / SPAN
    assert {tuple(c) for c in corners} == {tuple(c) for c in np.ndindex(2, 2, 2, 2)}


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown falsification method 'breach'"):
        falsify(Coast(), BALL, method="breach")
    with pytest.raises(ValueError, match="budget and batch_size must be >= 1"):
        falsify(Coast(), BALL, budget=0)
    with pytest.raises(ValueError, match="no free dimension"):
        falsify(Coast(), dataclasses.replace(BALL, x0=Box(X0.low, X0.low)))


def drive(run, fun):
    """Every point a Nelder-Mead coroutine asks for, evaluated by ``fun`` until it converges."""
    points = [next(run)]
    with contextlib.suppress(StopIteration):
        while True:
            points.append(run.send(fun(points[-1])))
    return np.array(points)


@pytest.mark.parametrize(
    ("minimum", "x0"),
    [
        ([0.3, 0.6, 0.45, 0.8], [0.9, 0.1, 0.5, 0.5]),  # inside the box
        ([1.2, -0.1, 0.5, 1.0], [0.2, 0.4, 0.6, 0.3]),  # outside: clipped steps
    ],
)
def test_nelder_mead_takes_scipys_steps(minimum, x0):
    weights = np.array([1.0, 2.0, 3.0, 4.0])

    def fun(x):
        return float((x - minimum) ** 2 @ weights)

    x0 = np.array(x0)
    points = drive(nelder_mead(x0, size=0.1), fun)
    steps = np.where(x0 + 0.1 <= 1.0, 0.1, -0.1)
    reference = minimize(
        fun,
        x0,
        method="Nelder-Mead",
        bounds=[(0.0, 1.0)] * 4,
        options={
            "xatol": 1e-3,
            "fatol": 1e-4,
            "initial_simplex": np.vstack([x0, x0 + np.diag(steps)]),
        },
    )
    assert len(points) == reference.nfev
    best = points[np.argmin([fun(p) for p in points])]
    np.testing.assert_allclose(best, reference.x, atol=1e-12)
    np.testing.assert_allclose(best, np.clip(minimum, 0, 1), atol=2e-3)


def test_command_line_falsifies_a_run_and_a_policy_file(tiny_run, capsys):
    """``python -m trainers.falsify``: the JSON of a run directory, and the same search of its
    ``policy.pt`` given as a file, with exit 1 iff a counter-example was found."""
    from trainers.falsify.__main__ import main

    directory, _ = tiny_run
    flags = ["--budget", "128", "--seed", "3", "--json"]
    code = main([str(directory), *flags])
    found = json.loads(capsys.readouterr().out)
    keys = {"method", "budget", "simulations", "simulations_to_first", "counter_examples",
            "cells", "min_robustness", "worst_start"}  # fmt: skip
    assert keys <= found.keys() and found["method"] == DEFAULT_METHOD
    assert found["budget"] == found["simulations"] == 128
    assert code == (1 if found["counter_examples"] else 0)
    assert (found["simulations_to_first"] is None) == (found["counter_examples"] == 0)
    assert 0 < found["cells"] <= found["counter_examples"] or found["counter_examples"] == 0
    assert found["min_robustness"] < 0 or found["counter_examples"] == 0
    assert main([str(directory / "policy.pt"), "--problem", "FlyingRobot-v0", *flags]) == code
    assert json.loads(capsys.readouterr().out) == found
    assert main([str(directory), "--budget", "128", "--seed", "3"]) == code
    assert f"counter-examples: {found['counter_examples']:,}" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["{run}/nothing.pt"], "no such run directory or policy file"),
        (["{run}", "--method", "breach"], "invalid choice: 'breach'"),
        (["{run}", "--problem", "FlyingRobot-v0"], "a run directory says its own problem"),
        (["{run}/policy.pt", "--problem", "AdaptiveCruise-v0"], "does not take"),
        (["{run}/report.json"], "is not a policy"),
        (["{run}", "--budget", "0"], "--budget and --stop-after must be >= 1"),
    ],
)
def test_command_line_bad_input_exits_2_before_simulating(
    tiny_run, capsys, monkeypatch, args, message
):
    from trainers.falsify import __main__ as cli

    monkeypatch.setattr(cli, "falsify", lambda *a, **k: pytest.fail("it simulated"))
    with pytest.raises(SystemExit) as exit_:
        cli.main([a.format(run=tiny_run[0]) for a in args])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_command_line_lets_a_bug_through(tmp_path, monkeypatch):
    """A TypeError that is no InputError is a bug: its traceback, not exit 2."""
    from trainers import targets
    from trainers.falsify import __main__ as cli

    def broken(*args, **kwargs):
        raise TypeError("boom")

    monkeypatch.setattr(targets, "configure", broken)
    policy = tmp_path / "policy.pt"
    policy.write_bytes(b"")
    with pytest.raises(TypeError, match="boom"):
        cli.main([str(policy)])
