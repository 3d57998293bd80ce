"""Grids over boxes and the dataset type of the CEGIL loop (paper, Sections III-B and IV).

* Boxes (:class:`cegil_gym.problems.Box`): the initial set X0 or the state box B_r.
* :func:`get_init_samples` is ``getInitSamples`` (Algorithm 2): an epsilon-net of X0, or
  (``--init-samples sobol:N``) a scrambled Sobol design of N starts, whose size does not grow
  as a product over X0's free coordinates.
* :class:`StateGrid` partitions a box into cells and implements ``gridFilter``, ``Cover`` and
  ``selectNeigh`` (Algorithms 2 and 3).
* :func:`coverage` and :func:`visited_cells` are the two coverage numbers the trainer reports.

The partition. Along a free dimension of side ``s`` a grid has ``n = ceil(s / (2 eps))`` equal
cells of side ``h = s / n <= 2 eps``, anchored at the box's lower corner. When ``s`` is a multiple
of ``2 eps`` (the paper's assumption) ``h = 2 eps`` exactly; otherwise the cells shrink evenly
instead of overhanging the box, so every point of the box lies within ``h / 2 <= eps``
(inf-norm) of its cell's centre and the centres form an epsilon-net. A fixed dimension
(``low == high``) has a single cell. Cells are named by integer indices, and each cell by one
int64 mixed-radix key, so that set operations on cells are ``np.unique``/``np.searchsorted`` on keys
rather than Python loops over samples. A *cover* (a set of cells) is a sorted 1-D array of
unique keys: sparse, so a 6-D grid never allocates its cells.
"""

from __future__ import annotations

import math
import warnings
from itertools import product

import numpy as np
from scipy.stats import qmc

from cegil_gym.errors import ConfigurationError
from cegil_gym.problems import Box, check_points

# Relative slack when counting cells, so that a side meant to be a multiple of 2 eps
# (e.g. 5.0 / 0.8 = 6.250000000000001) does not gain a sliver cell from rounding.
_CELL_COUNT_RTOL = 1e-9
# Number of (candidate, neighbour) key pairs held in memory at once by select_neigh.
_NEIGHBOUR_CHUNK = 1 << 20


class StateGrid:
    """A grid of cells of side ``<= 2 eps`` over a box (see the module docstring).

    States outside the box belong to no cell: :meth:`keys` gives them -1 and
    :meth:`grid_filter`, :meth:`cover` and :meth:`select_neigh` ignore them, because the paper's
    grid partitions B_r only (the env ends an episode whose state leaves its box).

    :param box: the box B_r (or X0) to partition.
    :param eps: half the cell side, a positive scalar or one value per dimension.
    """

    def __init__(self, box: Box, eps: float | np.ndarray) -> None:
        self.box = box
        self.eps = _check_eps(eps, box.dim)
        side = box.high - box.low
        self.shape = np.maximum(np.ceil(side / (2 * self.eps) * (1 - _CELL_COUNT_RTOL)), 1).astype(
            np.int64
        )
        """Number of cells along each dimension, shape (d,)."""
        self.cell_side = side / self.shape
        """Actual cell side along each dimension, ``<= 2 eps`` (0 along fixed dimensions)."""
        if math.prod(int(n) for n in self.shape) >= np.iinfo(np.int64).max:
            raise ConfigurationError(
                f"a grid of {self.shape.tolist()} cells does not fit int64 keys; increase eps"
            )
        # Mixed radix, last dimension fastest (C order), as np.ravel_multi_index would do.
        self._strides = np.concatenate([np.cumprod(self.shape[:0:-1])[::-1], [1]]).astype(np.int64)

    @property
    def n_cells(self) -> int:
        """Total number of cells of the grid."""
        return math.prod(int(n) for n in self.shape)

    def cells(self, states: np.ndarray) -> np.ndarray:
        """Integer cell indices of states; meaningful only where :meth:`in_box` holds.

        :param states: shape (N, d).
        :return: int64 indices, shape (N, d), each in ``[0, shape)`` for states in the box.
        """
        states = check_points(states, self.box.dim, "states")
        # Fixed dimensions have zero side; dividing by 1 there maps their single value to 0.
        side = np.where(self.box.fixed, 1.0, self.cell_side)
        index = np.floor((states - self.box.low) / side).astype(np.int64)
        # The upper face of the box belongs to the last cell, not to a cell beyond it.
        return np.minimum(index, self.shape - 1)

    def in_box(self, states: np.ndarray) -> np.ndarray:
        """Boolean mask (N,) of the states that lie in the grid's box."""
        return self.box.contains(states)

    def keys(self, states: np.ndarray) -> np.ndarray:
        """One int64 key per state naming its cell, -1 for states outside the box.

        :param states: shape (N, d).
        :return: shape (N,).
        """
        keys = self.cells(states) @ self._strides
        return np.where(self.in_box(states), keys, -1)

    def cell_centres(self, cells: np.ndarray) -> np.ndarray:
        """Centres of cells given by their indices, shape (N, d) -> (N, d) float."""
        return self.box.low + (np.asarray(cells) + 0.5) * self.cell_side

    def grid_filter(self, states: np.ndarray, covered: np.ndarray | None = None) -> np.ndarray:
        """``gridFilter``: keep the first state in each cell, optionally skipping covered cells.

        Order matters: in ``gridFilter(D ∪ FixedTraces)`` put the existing data first so that it
        keeps its cells.

        :param states: shape (N, d).
        :param covered: a cover (sorted unique keys) whose cells are excluded, or None.
        :return: ascending indices into ``states``, at most one per cell, none outside the box.
        """
        keys = self.keys(states)
        keep = keys >= 0
        if covered is not None:
            keep &= ~_in_cover(keys, covered)
        candidates = np.flatnonzero(keep)
        _, first = np.unique(keys[candidates], return_index=True)
        return np.sort(candidates[first])

    def cover(self, states: np.ndarray) -> np.ndarray:
        """``Cover``: the cells that hold at least one of the states, as a cover (sorted keys)."""
        keys = self.keys(states)
        return np.unique(keys[keys >= 0])

    def select_neigh(
        self,
        states: np.ndarray,
        covered: np.ndarray,
        budget: int,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """``selectNeigh``: pick up to ``budget`` new cells, neighbours of covered cells first.

        The candidates are ``grid_filter(states, covered)``: one state per uncovered cell. A
        candidate cell is a neighbour if one of its 3^d - 1 surrounding cells (inf-norm distance
        one cell, diagonals included, matching the inf-norm of the epsilon-net) is covered.

        :param states: candidate states, shape (N, d), e.g. from counter-example traces.
        :param covered: the cover of the current dataset (sorted unique keys).
        :param budget: maximum number of states to return, ``>= 0``.
        :param rng: if given, shuffles each priority group so that the budget takes a random
            subset; if None the input order (e.g. worst counter-example first) is kept.
        :return: indices into ``states`` in priority order.
        """
        if budget < 0:
            raise ValueError(f"budget must be >= 0, got {budget}")
        states = check_points(states, self.box.dim, "states")
        candidates = self.grid_filter(states, covered)
        if rng is not None:
            candidates = rng.permutation(candidates)
        near = self._touches(self.cells(states[candidates]), covered)
        # A stable sort on "not near" keeps the order within each group.
        order = np.argsort(~near, kind="stable")
        return candidates[order[:budget]]

    def _touches(self, cells: np.ndarray, covered: np.ndarray) -> np.ndarray:
        """Boolean mask (N,): which cells have a covered cell among their 3^d - 1 neighbours.

        Two ways to the same mask, the cheaper taken: look up each cell's 3^f - 1 neighbour
        keys in the cover (f the dimensions of more than one cell), or compare each cell with
        every covered cell. In 12 dimensions a cell has 531,440 neighbours, far more than a
        dataset covers cells, so the comparison wins there; in 4 the lookup does.
        """
        free = np.flatnonzero(self.shape > 1)
        if covered.size < 3**free.size - 1:
            return self._touches_covered(cells, covered)
        offsets = np.zeros((3**free.size - 1, self.box.dim), dtype=np.int64)
        offsets[:, free] = [o for o in product((-1, 0, 1), repeat=free.size) if any(o)]
        offset_keys = offsets @ self._strides
        touches = np.zeros(len(cells), dtype=bool)
        step = max(1, _NEIGHBOUR_CHUNK // max(1, len(offsets)))
        for start in range(0, len(cells), step):
            chunk = cells[start : start + step]
            # Neighbours past the grid's border would alias other cells' keys; mask them out.
            inside = np.ones((len(chunk), len(offsets)), dtype=bool)
            for i in free:
                moved = chunk[:, i, None] + offsets[None, :, i]
                inside &= (moved >= 0) & (moved < self.shape[i])
            neighbour_keys = (chunk @ self._strides)[:, None] + offset_keys[None, :]
            hit = inside & _in_cover(neighbour_keys, covered)
            touches[start : start + step] = hit.any(axis=1)
        return touches

    def _touches_covered(self, cells: np.ndarray, covered: np.ndarray) -> np.ndarray:
        """:meth:`_touches` by comparison: a cell touches a covered cell at inf-norm distance
        one in cell indices (the candidates are uncovered, so never at distance zero)."""
        covered_cells = np.stack(np.unravel_index(covered, tuple(self.shape)), axis=-1)
        touches = np.zeros(len(cells), dtype=bool)
        step = max(1, _NEIGHBOUR_CHUNK // max(1, len(covered_cells)))
        for start in range(0, len(cells), step):
            chunk = cells[start : start + step]
            distance = np.abs(chunk[:, None, :] - covered_cells[None, :, :]).max(axis=-1)
            touches[start : start + step] = (distance == 1).any(axis=1)
        return touches


NET = "net"
"""The paper's initial design: the epsilon-net of ``eps``."""
SOBOL = "sobol"
"""A scrambled Sobol design of a given size (``sobol:N``)."""


def parse_init_samples(text: str) -> tuple[str, int]:
    """``--init-samples``: ``"net"`` -> ("net", 0), ``"sobol:N"`` -> ("sobol", N), N >= 1.

    :raises ConfigurationError: any other text, naming what was expected.
    """
    design, _, size = text.partition(":")
    if design == NET and not size:
        return NET, 0
    if design == SOBOL and size.isdigit() and int(size) >= 1:
        return SOBOL, int(size)
    raise ConfigurationError(
        f"init_samples must be 'net' (the epsilon-net of eps) or 'sobol:N' with N >= 1 "
        f"starts, got {text!r}"
    )


def get_init_samples(
    x0: Box, eps: float | np.ndarray, design: str = NET, seed: int = 0
) -> np.ndarray:
    """``getInitSamples``: the starts of the first nominal traces.

    ``"net"`` is the paper's epsilon-net, the centres of the cells of a grid over X0: every
    point of X0 lies within ``eps`` (inf-norm) of a sample (see the module docstring for how a
    side that is not a multiple of ``2 eps`` is split); its size is the product of the cells
    per free coordinate, 3^6 = 729 starts for 3 per side of 6. ``"sobol:N"`` is N points of a
    scrambled Sobol sequence over X0's free coordinates (:func:`sobol_samples`), a size chosen
    for the budget, not by the dimension. Fixed dimensions keep their value in both.

    :param x0: the initial set.
    :param eps: half the cell side of the net, a positive scalar or one value per dimension.
    :param design: ``"net"`` or ``"sobol:N"`` (:func:`parse_init_samples`).
    :param seed: the Sobol design's scrambling seed (the net has none).
    :return: samples, shape (N, d); the net's last dimension varies fastest.
    """
    kind, size = parse_init_samples(design)
    if kind == SOBOL:
        return sobol_samples(x0, size, seed)
    grid = StateGrid(x0, eps)
    cells = np.indices(grid.shape).reshape(x0.dim, -1).T
    return grid.cell_centres(cells)


def sobol_samples(x0: Box, n: int, seed: int) -> np.ndarray:
    """``n`` points of a scrambled Sobol sequence (Owen scrambling, ``scipy.stats.qmc``) over
    X0's free coordinates, fixed ones at their value.

    A low-discrepancy design fills every projection of the box evenly at any ``n``; its
    balance is exact when ``n`` is a power of two (scipy warns otherwise: the points are still
    the sequence's first ``n``, so no warning is shown).

    :raises ConfigurationError: ``n < 1``.
    """
    if n < 1:
        raise ConfigurationError(f"a Sobol design needs n >= 1 starts, got {n}")
    free = np.flatnonzero(~x0.fixed)
    samples = np.tile(x0.low, (n, 1))
    if free.size:
        sampler = qmc.Sobol(d=free.size, scramble=True, seed=seed)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "The balance properties", UserWarning)
            unit = sampler.random(n)
        samples[:, free] = qmc.scale(unit, x0.low[free], x0.high[free])
    return samples


def coverage(x0: Box, eps_fine: float | np.ndarray, start_states: np.ndarray) -> float:
    """Share of the cells of a fine grid over X0 that hold a simulated start state.

    This is the paper's coverage of the tested behaviours (Section III-B): the start states of
    the nominal traces and of the falsifier's simulations, counted on a grid finer than the
    epsilon-net's.

    :param x0: the initial set.
    :param eps_fine: half the side of the fine cells.
    :param start_states: initial states that were simulated, shape (N, d); those outside X0
        are ignored.
    :return: a number in [0, 1].
    """
    grid = StateGrid(x0, eps_fine)
    return len(grid.cover(start_states)) / grid.n_cells


def visited_cells(grid: StateGrid, states: np.ndarray) -> int:
    """Number of cells of ``grid`` that hold at least one of the states, e.g. of all traces."""
    return len(grid.cover(states))


def _in_cover(keys: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """Elementwise membership of ``keys`` in a cover.

    A binary search in the sorted cover, rather than ``np.isin``, which would sort the many
    neighbour keys of :meth:`StateGrid.select_neigh` on every call.
    """
    covered = np.asarray(covered, dtype=np.int64)
    if covered.ndim != 1 or np.any(np.diff(covered) <= 0):
        raise ValueError("a cover must be a 1-D array of sorted unique keys, as cover() returns")
    if covered.size == 0:
        return np.zeros(np.shape(keys), dtype=bool)
    position = np.minimum(np.searchsorted(covered, keys), covered.size - 1)
    return covered[position] == keys


def _check_eps(eps: float | np.ndarray, dim: int) -> np.ndarray:
    """Broadcast ``eps`` to shape (dim,), requiring finite positive values."""
    eps_array = np.asarray(eps, dtype=np.float64)
    if eps_array.ndim > 1 or eps_array.size not in (1, dim):
        raise ConfigurationError(
            f"eps must be a scalar or have shape ({dim},), got {eps_array.shape}"
        )
    if not (np.isfinite(eps_array).all() and (eps_array > 0).all()):
        raise ConfigurationError(f"eps must be finite and > 0, got {eps}")
    return np.broadcast_to(eps_array, (dim,)).copy()
