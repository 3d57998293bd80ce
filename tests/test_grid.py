"""Tests of trainers.grid: epsilon-nets, the state grid's filters, coverage and the dataset."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cegil_gym.errors import ConfigurationError
from cegil_gym.problems import Box
from trainers.dataset import Dataset
from trainers.grid import (
    StateGrid,
    coverage,
    get_init_samples,
    parse_init_samples,
    visited_cells,
)

# The paper's X0 (Section V).
X0 = Box(
    low=np.array([3.8, 3.8, -2.5, -1.6, -1.6, -0.8]),
    high=np.array([3.8, 3.8, 2.5, 1.6, 1.6, 0.8]),
)
UNIT_SQUARE = Box(low=np.zeros(2), high=np.ones(2))


def test_box_properties() -> None:
    assert X0.dim == 6
    np.testing.assert_array_equal(X0.fixed, [True, True, False, False, False, False])
    inside = np.array([3.8, 3.8, 0.0, 1.6, -1.6, 0.0])
    outside = np.array([3.9, 3.8, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(X0.contains(np.stack([inside, outside])), [True, False])


@pytest.mark.parametrize(
    ("low", "high", "message"),
    [
        ([0.0, 0.0], [1.0], "same shape"),
        ([1.0], [0.0], "low <= high"),
        ([0.0], [np.inf], "finite"),
    ],
)
def test_box_rejects_bad_bounds(low: list[float], high: list[float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Box(np.array(low), np.array(high))


def test_init_samples_count_and_fixed_dims() -> None:
    samples = get_init_samples(X0, 0.4)
    # theta: 5 / 0.8 = 6.25 -> 7 cells; velocities 3.2 / 0.8 = 4; thetadot 1.6 / 0.8 = 2.
    assert samples.shape == (7 * 4 * 4 * 2, 6)
    np.testing.assert_array_equal(samples[:, :2], 3.8)
    assert X0.contains(samples).all()
    assert len(np.unique(samples, axis=0)) == len(samples)


def test_init_samples_are_cell_centres_when_side_is_a_multiple() -> None:
    samples = get_init_samples(UNIT_SQUARE, 0.25)
    np.testing.assert_allclose(np.unique(samples[:, 0]), [0.25, 0.75])
    assert samples.shape == (4, 2)


@settings(max_examples=50, deadline=None)
@given(
    low=st.lists(st.floats(-5, 5), min_size=3, max_size=3),
    side=st.lists(st.one_of(st.just(0.0), st.floats(0.01, 4)), min_size=3, max_size=3),
    eps=st.floats(0.1, 2.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_init_samples_are_an_eps_net(
    low: list[float], side: list[float], eps: float, seed: int
) -> None:
    box = Box(np.array(low), np.array(low) + np.array(side))
    samples = get_init_samples(box, eps)
    points = np.random.default_rng(seed).uniform(box.low, box.high, size=(200, 3))
    points = np.vstack([points, box.low, box.high])
    distance = np.abs(points[:, None, :] - samples[None, :, :]).max(axis=-1).min(axis=1)
    assert (distance <= eps * (1 + 1e-9)).all()


@pytest.mark.parametrize("eps", [0.0, -1.0, np.nan, [0.1, 0.2, 0.3]])
def test_bad_eps_is_rejected(eps: float | list[float]) -> None:
    with pytest.raises(ValueError, match="eps"):
        StateGrid(UNIT_SQUARE, eps)


def test_state_shape_mismatch_is_rejected() -> None:
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        StateGrid(UNIT_SQUARE, 0.25).grid_filter(np.zeros((4, 3)))


def test_cells_and_keys() -> None:
    grid = StateGrid(UNIT_SQUARE, 0.25)
    states = np.array([[0.1, 0.1], [0.9, 0.3], [1.0, 1.0], [1.5, 0.5]])
    np.testing.assert_array_equal(grid.cells(states[:3]), [[0, 0], [1, 0], [1, 1]])
    np.testing.assert_array_equal(grid.keys(states), [0, 2, 3, -1])
    assert grid.n_cells == 4


def test_per_dimension_eps() -> None:
    grid = StateGrid(UNIT_SQUARE, np.array([0.5, 0.125]))
    np.testing.assert_array_equal(grid.shape, [1, 4])


def test_grid_filter_keeps_the_first_sample_of_each_cell() -> None:
    grid = StateGrid(UNIT_SQUARE, 0.25)
    states = np.array([[0.6, 0.6], [0.1, 0.1], [0.7, 0.9], [0.2, 0.3], [2.0, 2.0], [0.9, 0.1]])
    kept = grid.grid_filter(states)
    np.testing.assert_array_equal(kept, [0, 1, 5])
    assert len(np.unique(grid.keys(states[kept]))) == len(kept)


def test_grid_filter_excludes_covered_cells() -> None:
    grid = StateGrid(UNIT_SQUARE, 0.25)
    covered = grid.cover(np.array([[0.1, 0.1]]))
    states = np.array([[0.2, 0.2], [0.9, 0.9], [0.8, 0.8]])
    np.testing.assert_array_equal(grid.grid_filter(states, covered), [1])


def test_cover_is_sorted_unique_keys_of_in_box_states() -> None:
    grid = StateGrid(UNIT_SQUARE, 0.25)
    states = np.array([[0.9, 0.9], [0.1, 0.1], [0.2, 0.2], [-1.0, 0.0]])
    np.testing.assert_array_equal(grid.cover(states), [0, 3])
    assert visited_cells(grid, states) == 2


def test_select_neigh_puts_neighbours_of_covered_cells_first() -> None:
    grid = StateGrid(Box(np.zeros(2), np.full(2, 5.0)), 0.5)  # 5 x 5 unit cells
    covered = grid.cover(np.array([[0.5, 0.5]]))  # cell (0, 0)
    candidates = np.array(
        [
            [4.5, 4.5],  # far
            [0.6, 0.4],  # covered cell: dropped
            [1.5, 1.5],  # diagonal neighbour
            [3.5, 0.5],  # far
            [0.5, 1.5],  # face neighbour
            [1.6, 1.4],  # same cell as index 2: dropped by grid_filter
        ]
    )
    np.testing.assert_array_equal(grid.select_neigh(candidates, covered, budget=10), [2, 4, 0, 3])
    np.testing.assert_array_equal(grid.select_neigh(candidates, covered, budget=3), [2, 4, 0])
    assert len(grid.select_neigh(candidates, covered, budget=0)) == 0
    shuffled = grid.select_neigh(candidates, covered, 10, rng=np.random.default_rng(0))
    assert set(shuffled[:2]) == {2, 4}
    assert set(shuffled[2:]) == {0, 3}


def test_select_neigh_does_not_wrap_around_the_border() -> None:
    # In mixed radix, cell (0, 4) + (0, 1) would alias (1, 0); it is outside, not a neighbour.
    grid = StateGrid(Box(np.zeros(2), np.full(2, 5.0)), 0.5)
    covered = grid.cover(np.array([[0.5, 4.5]]))
    np.testing.assert_array_equal(
        grid.select_neigh(np.array([[1.5, 0.5], [1.5, 3.5]]), covered, 2), [1, 0]
    )


def test_select_neigh_rejects_negative_budget() -> None:
    grid = StateGrid(UNIT_SQUARE, 0.25)
    with pytest.raises(ValueError, match="budget"):
        grid.select_neigh(np.zeros((1, 2)), grid.cover(np.zeros((0, 2))), -1)


def test_coverage_on_a_hand_example() -> None:
    # Fine grid over X0's free dims with eps 0.8: theta 5 / 1.6 -> 4 cells, the velocities 2
    # each, thetadot 1: 16 cells.
    starts = np.array(
        [
            [3.8, 3.8, -2.4, -1.0, -1.0, 0.0],
            [3.8, 3.8, -2.3, -1.1, -0.9, 0.7],  # same fine cell as the first
            [3.8, 3.8, 2.5, 1.6, 1.6, 0.8],  # upper corner
            [3.8, 3.8, 0.0, 3.0, 0.0, 0.0],  # outside X0: ignored
        ]
    )
    assert coverage(X0, 0.8, starts) == pytest.approx(2 / 16)
    assert coverage(X0, 0.8, get_init_samples(X0, 0.8)) == 1.0


def make_dataset(n: int, first_traj: int = 0) -> Dataset:
    rng = np.random.default_rng(n)
    return Dataset(
        obs=rng.normal(size=(n, 8)),
        actions=rng.uniform(-1, 1, size=(n, 2)),
        traj_id=first_traj + np.arange(n) // 3,
        time=0.4 * (np.arange(n) % 3),
    )


def test_dataset_round_trip(tmp_path) -> None:
    data = make_dataset(7)
    path = tmp_path / "data.npz"
    data.save(path)
    loaded = Dataset.load(path)
    for name in ("obs", "actions", "traj_id", "time"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(data, name))
    assert loaded.traj_id.dtype == np.int64
    assert [p.name for p in tmp_path.iterdir()] == ["data.npz"]


def test_dataset_concat_subset_and_ids() -> None:
    first = make_dataset(4)
    second = make_dataset(3, first_traj=first.next_traj_id)
    both = Dataset.concat(first, second)
    assert len(both) == 7
    assert both.next_traj_id == second.next_traj_id == 3
    np.testing.assert_array_equal(both.subset(np.array([4, 0])).obs, both.obs[[4, 0]])
    assert len(Dataset.empty(8, 2)) == 0
    assert Dataset.empty(8, 2).next_traj_id == 0


def test_dataset_rejects_inconsistent_fields() -> None:
    with pytest.raises(ValueError, match="differ in length"):
        Dataset(np.zeros((3, 8)), np.zeros((2, 2)), np.zeros(3, dtype=int), np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        Dataset(np.full((1, 8), np.nan), np.zeros((1, 2)), np.zeros(1, dtype=int), np.zeros(1))
    with pytest.raises(ValueError, match="integers"):
        Dataset(np.zeros((1, 8)), np.zeros((1, 2)), np.zeros(1), np.zeros(1))


def test_unsorted_cover_is_rejected() -> None:
    grid = StateGrid(UNIT_SQUARE, 0.25)
    with pytest.raises(ValueError, match="sorted unique"):
        grid.grid_filter(np.zeros((1, 2)), np.array([3, 0]))


def test_both_neighbour_tests_agree() -> None:
    # Few covered cells take the comparison, many the neighbour keys: the same mask either way.
    grid = StateGrid(Box(np.zeros(3), np.full(3, 6.0)), 0.5)  # 6 x 6 x 6 unit cells
    rng = np.random.default_rng(0)
    states = rng.uniform(0, 6, (400, 3))
    covered = grid.cover(states[:40])
    candidates = grid.grid_filter(states[40:], covered)
    cells = grid.cells(states[40:][candidates])
    assert covered.size > 3**3 - 1  # so _touches looks the neighbour keys up
    by_keys = grid._touches(cells, covered)
    np.testing.assert_array_equal(grid._touches_covered(cells, covered), by_keys)
    assert 0 < by_keys.sum() < len(by_keys)


def test_select_neigh_in_twelve_dimensions() -> None:
    # 3^12 - 1 neighbours a cell: the comparison path keeps this a fraction of a second.
    grid = StateGrid(Box(np.full(12, -2.0), np.full(12, 2.0)), 0.25)
    covered = grid.cover(np.zeros((1, 12)) + 0.1)
    candidates = np.array([np.full(12, 0.6), np.full(12, 1.9), np.r_[0.55, np.full(11, 0.1)]])
    np.testing.assert_array_equal(grid.select_neigh(candidates, covered, 3), [0, 2, 1])


def test_sobol_init_samples_fill_x0_and_keep_fixed_coordinates() -> None:
    x0 = Box(np.array([0.0, -1.0, 2.0]), np.array([1.0, 1.0, 2.0]))
    samples = get_init_samples(x0, 0.3, "sobol:64", seed=5)
    assert samples.shape == (64, 3)
    assert x0.contains(samples).all() and (samples[:, 2] == 2.0).all()
    # Balanced: each half of each free side holds exactly half of a power-of-two design.
    assert (samples[:, 0] < 0.5).sum() == 32 and (samples[:, 1] < 0).sum() == 32
    np.testing.assert_array_equal(samples, get_init_samples(x0, 0.3, "sobol:64", seed=5))
    assert not np.array_equal(samples, get_init_samples(x0, 0.3, "sobol:64", seed=6))
    assert get_init_samples(x0, 0.3, "sobol:10", seed=5).shape == (10, 3)


@pytest.mark.parametrize("text", ["sobol", "sobol:0", "sobol:-3", "grid", "net:4", "sobol:1.5"])
def test_bad_init_samples_are_named(text: str) -> None:
    with pytest.raises(ConfigurationError, match="init_samples must be 'net'"):
        parse_init_samples(text)
