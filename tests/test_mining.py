"""PSTL mining: Pareto fronts against closed forms, False-domain volumes, similarity sigma."""

from __future__ import annotations

import dataclasses
import json
import warnings

import numpy as np
import pytest

from cegil_gym.flying_robot.requirement import flying_robot_requirement
from cegil_gym.specs import PSTLParameter, PSTLSpec, state_norm_signals
from cegil_gym.stl import parse, robustness
from cegil_gym.stl.mining import (
    ParetoFront,
    check_monotone,
    false_volume,
    mine_front,
    similarity,
    similarity_from_fronts,
)

DT = 0.05
SPEC = flying_robot_requirement()


def random_traces(seed: int, n: int = 3) -> list[np.ndarray]:
    """Decaying, jittery norms y >= 0 of random lengths (a ragged batch)."""
    rng = np.random.default_rng(seed)
    traces = []
    for _ in range(n):
        t = np.arange(rng.integers(40, 200)) * DT
        envelope = rng.uniform(4, 8) * np.exp(-rng.uniform(0.3, 1.0) * t)
        traces.append(envelope * rng.uniform(0.3, 1.0, t.size))
    return traces


def tau_closed_form(y: np.ndarray, s_st: float) -> float:
    """Least tau_tr with G((y >= s_st) -> F[0, tau] G(y < s_st)) on one trace; inf if none.

    With L the last sample at or above s_st and t0 the first, the binding time is t0: from
    there G(y < s_st) first holds at L + 1, which must be a sample of the trace.
    """
    above = np.flatnonzero(y >= s_st)
    if above.size == 0:
        return 0.0
    if above[-1] == len(y) - 1:
        return np.inf
    return (above[-1] + 1 - above[0]) * DT


STABILISATION = parse("always((y >= s_st) -> eventually[0, tau_tr] always(y < s_st))")


@pytest.mark.parametrize("seed", range(5))
def test_tau_closed_form_agrees_with_engine(seed: int) -> None:
    for y in random_traces(seed):
        for s_st in (0.5, 1.0, 2.0, 3.0):
            tau = tau_closed_form(y, s_st)
            if not np.isfinite(tau):
                rho = robustness(STABILISATION, {"y": y}, DT, {"s_st": s_st, "tau_tr": 1e3})
                assert rho < 0
                continue
            assert robustness(STABILISATION, {"y": y}, DT, {"s_st": s_st, "tau_tr": tau}) > 0
            if tau > 0:
                before = {"s_st": s_st, "tau_tr": tau - DT}
                assert robustness(STABILISATION, {"y": y}, DT, before) < 0


@pytest.mark.parametrize("seed", range(5))
def test_front_along_tau_matches_closed_form(seed: int) -> None:
    traces = random_traces(seed)
    grid = {"s_ov": [5.0, 7.5, 10.0], "s_st": np.linspace(0.0, 5.0, 11)}
    front = mine_front(SPEC, {"y": traces}, DT, bisect="tau_tr", grid=grid, tol=0.01)
    max_y = max(y.max() for y in traces)
    s_ov, tau, s_st = front.points.T
    expected = np.array([max(tau_closed_form(y, s) for y in traces) for s in s_st])
    expected[s_ov < max_y] = np.inf
    expected[expected > SPEC.ranges["tau_tr"][1]] = np.inf
    unsat = ~np.isfinite(expected)
    np.testing.assert_array_equal(front.unsatisfiable, unsat)
    np.testing.assert_array_equal(tau[unsat], SPEC.ranges["tau_tr"][1])
    assert np.all(tau[~unsat] >= expected[~unsat] - 1e-9)
    assert np.all(tau[~unsat] <= expected[~unsat] + front.tol)


@pytest.mark.parametrize("seed", range(5))
def test_front_along_s_ov_is_the_maximum_of_y(seed: int) -> None:
    traces = random_traces(seed)
    front = mine_front(SPEC, {"y": traces}, DT, bisect="s_ov", grid=6, tol=1e-3)
    s_ov, tau, s_st = front.points.T
    needed = np.array([max(tau_closed_form(y, s) for y in traces) for s in s_st])
    stabilises = tau >= needed
    np.testing.assert_array_equal(front.unsatisfiable, ~stabilises)
    max_y = max(y.max() for y in traces)
    assert np.all(s_ov[stabilises] >= max_y)
    assert np.all(s_ov[stabilises] <= max_y + front.tol)


def test_a_spec_of_one_parameter_has_a_front_of_one_point() -> None:
    """G(y <= s): the least valid s is max y, within tol (a one-parameter spec has no grid)."""
    spec = PSTLSpec(
        parse("always(y <= s)"), (PSTLParameter("s", 1.0, 0.0, 10.0, 1),), state_norm_signals
    )
    traces = random_traces(0)
    front = mine_front(spec, {"y": traces}, DT, tol=1e-3)
    max_y = max(y.max() for y in traces)
    assert front.points.shape == (1, 1) and not front.unsatisfiable.any()
    assert max_y <= front.points[0, 0] <= max_y + 1e-3


def test_direction_minus_one() -> None:
    """G[0, t_end](y <= c): a longer horizon is harder; the front is the first exceedance."""
    spec = PSTLSpec(
        formula=parse("always[0, t_end](y <= c)"),
        parameters=(
            PSTLParameter("c", default=2.0, low=0.0, high=4.0, direction=1),
            PSTLParameter("t_end", default=1.0, low=0.0, high=4.0, direction=-1),
        ),
        signals=lambda states: {"y": states[..., 0]},
    )
    y = np.linspace(0.0, 3.0, 61)
    front = mine_front(spec, {"y": y}, DT, grid={"c": [0.5, 1.0, 2.9]}, tol=1e-3)
    c, t_end = front.points.T
    first_over = np.array([np.flatnonzero(y > v)[0] * DT for v in c])
    assert np.all(t_end < first_over)
    assert np.all(t_end >= first_over - DT - front.tol)  # valid iff floor(t_end / dt) < index
    assert not front.unsatisfiable.any()
    # False: for each c, horizons from the front point up to the (hard) upper end.
    staircase = sum((4.0 - t) * w for t, w in zip(t_end, np.diff([0.0, *c]), strict=True))
    assert front.false_volume == pytest.approx(staircase)


def test_grid_holds_p_bar_and_slices_are_fronts() -> None:
    traces = random_traces(7)
    full = mine_front(SPEC, {"y": traces}, DT, grid=9)
    assert np.isclose(full.points[:, 0], SPEC.default["s_ov"]).any()
    slice_ = full.slice("s_ov", SPEC.default["s_ov"])
    tau_values = np.unique(full.points[:, 1])
    direct = mine_front(SPEC, {"y": traces}, DT, grid={"s_ov": [15.0], "tau_tr": tau_values})
    np.testing.assert_allclose(slice_.points, direct.points)
    np.testing.assert_array_equal(slice_.low, direct.low)
    assert slice_.false_volume == pytest.approx(direct.false_volume)
    with pytest.raises(ValueError, match="not a grid value"):
        full.slice("s_ov", 15.3)
    with pytest.raises(ValueError, match="bisected"):
        full.slice("s_st", 1.0)


def test_state_traces_and_json_round_trip() -> None:
    rng = np.random.default_rng(3)
    states = [rng.normal(size=(n, 6)) * np.exp(-0.02 * np.arange(n))[:, None] for n in (80, 120)]
    front = mine_front(SPEC, states, DT, grid=4)
    y = [np.linalg.norm(s, axis=1) for s in states]
    np.testing.assert_array_equal(front.points, mine_front(SPEC, {"y": y}, DT, grid=4).points)
    back = ParetoFront.from_dict(json.loads(json.dumps(front.to_dict())))
    for field in dataclasses.fields(ParetoFront):
        np.testing.assert_array_equal(getattr(back, field.name), getattr(front, field.name))


# --------------------------------------------------------------------------------------------
# Volumes


@pytest.mark.parametrize(
    ("points", "directions", "expected"),
    [
        ([[2.0, 3.0]], [1, 1], 6.0),  # one box
        ([[2.0, 3.0], [3.0, 2.0]], [1, 1], 8.0),  # two overlapping: 6 + 6 - 4
        ([[2.0, 3.0], [1.0, 1.0]], [1, 1], 6.0),  # nested
        ([[2.0, 3.0]], [1, -1], 4.0),  # [0, 2] x [3, 5]
        ([[2.0, 4.0], [4.0, 2.0]], [-1, -1], 5.0),  # [2, 5] x [4, 5] u [4, 5] x [2, 5]
        (np.zeros((0, 2)), [1, 1], 0.0),
    ],
)
def test_volume_by_hand(points, directions, expected: float) -> None:
    assert false_volume(points, [0.0, 0.0], [5.0, 5.0], directions) == pytest.approx(expected)


def test_volume_skips_fixed_dimensions() -> None:
    volume = false_volume([[2.0, 7.0, 3.0]], [0.0, 7.0, 0.0], [5.0, 7.0, 5.0], [1, 1, 1])
    assert volume == pytest.approx(6.0)
    assert false_volume([[2.0, 1.0], [3.0, 1.0]], [0.0, 1.0], [5.0, 1.0], [-1, 1]) == 3.0


@pytest.mark.parametrize("seed", range(3))
def test_volume_agrees_with_monte_carlo_in_3d(seed: int) -> None:
    rng = np.random.default_rng(seed)
    low, high = rng.uniform(-2, 0, 3), rng.uniform(1, 3, 3)
    directions = rng.choice([-1, 1], 3)
    points = rng.uniform(low, high, (12, 3))
    samples = rng.uniform(low, high, (200_000, 3))
    # u is in the box [hard corner, p] iff it is harder than p in every coordinate.
    inside = (samples[:, None, :] * directions <= points[None] * directions).all(-1).any(-1)
    box = np.prod(high - low)
    share = inside.mean()
    exact = false_volume(points, low, high, directions)
    assert exact == pytest.approx(box * share, abs=5 * box * np.sqrt(share * (1 - share) / 2e5))
    assert exact < sum(np.prod(np.where(directions > 0, points - low, high - points), axis=1))
    front = ParetoFront(
        ("a", "b", "c"), points, np.zeros(12, bool), low, high, directions, "c", 1e-3
    )
    np.testing.assert_array_equal(front.is_false(samples), inside)


# --------------------------------------------------------------------------------------------
# Similarity and monotonicity


def test_similarity_with_itself_is_one_and_worse_traces_score_higher() -> None:
    traces = random_traces(11, n=6)
    assert similarity({"y": traces}, {"y": traces}, SPEC, DT, grid=7) == pytest.approx(1.0)
    worse = [1.2 * y for y in traces]
    assert similarity({"y": traces}, {"y": worse}, SPEC, DT, grid=7) > 1.0


def test_similarity_needs_one_grid() -> None:
    traces = {"y": random_traces(2)}
    with pytest.raises(ValueError, match="same grid"):
        similarity_from_fronts(
            mine_front(SPEC, traces, DT, grid=5), mine_front(SPEC, traces, DT, grid=6)
        )


def test_check_monotone() -> None:
    traces = {"y": random_traces(5)}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_monotone(SPEC, traces, DT)
    tau = dataclasses.replace(SPEC.parameters[1], direction=-1)
    wrong = dataclasses.replace(SPEC, parameters=(SPEC.parameters[0], tau, SPEC.parameters[2]))
    with pytest.warns(UserWarning, match="not monotone"):
        assert not check_monotone(wrong, traces, DT)
