"""The falsifier on objectives whose counter-examples are known."""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import pytest
from scipy.optimize import minimize

from cegil_gym.problems import Box, make_problem
from cegil_gym.rollout import trace_robustness
from cegil_gym.specs import PSTLParameter, PSTLSpec
from cegil_gym.stl import parse
from trainers.falsify import METHODS, falsify, nelder_mead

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
