"""Algorithms 1-3 of Dang et al. (Section IV), to be read beside the paper.

* Algorithm 1 is :func:`cegil_step`, one iteration: ``getNewData`` then ``Train``; the loop
  around it (until no new data or k > k_max) is :meth:`trainers.run.Run.learn`;
* Algorithm 2 is :func:`get_new_data`: epsilon-net traces of the expert first (``simNominal``
  then ``gridFilter``), afterwards ``falsify`` the current network, and when that finds
  nothing, ``validation`` i.i.d. uniform starts of X0, and when they are clean, a ``final
  search``, the falsifier with a larger budget (beyond the paper: their violations are
  counter-examples too; :mod:`trainers.certificate`, :mod:`trainers.falsify`);
* Algorithm 3 is :func:`fix_and_merge`: ``gridFilter`` the counter-example traces minus
  ``Cover(D)``, ``selectNeigh``, ``simNominal`` from those states, ``gridFilter(D ∪ Fixed)``.

At k_max the last network is checked the same way (:meth:`trainers.run.Run.learn`). Beyond the
paper too: every phase samples X0 inflated by the run's ``margin`` (``paper.training``), and a
network that ends the loop is certified on held-out starts of X0; a certificate that finds
violations sends their starts into the next iteration's ``falsify`` as its first
counter-examples (:meth:`trainers.run.Run.learn`, the certificate's looks). The
helpers ``simNominal``, ``gridFilter``, ``Cover``, ``falsify`` and ``Train`` are methods of
:class:`trainers.helpers.Helpers` (``paper``), bound to the run's problem and settings; each
records its work in the iteration's :class:`~trainers.iteration.IterationWork`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cegil_gym.problems import Problem
from cegil_gym.rollout import Trajectory
from trainers.dataset import Dataset
from trainers.grid import StateGrid, get_init_samples
from trainers.helpers import Helpers
from trainers.iteration import IterationWork
from trainers.run import NEW_DATA, NO_COUNTER_EXAMPLE, NO_NEW_DATA, Algorithm, StepResult
from trainers.state import LoopState


def cegil_step(state: LoopState, paper: Helpers, work: IterationWork) -> StepResult:
    """One iteration of Algorithm 1: (D_k, Status) <- getNewData(N_{k-1}, D_{k-1}), then
    N_k <- Train(D_k) if D_k != D_{k-1}."""
    new_data, status = get_new_data(state, paper, work)
    if status != NEW_DATA:  # D_k = D_{k-1}: the loop ends
        return StepResult(status, new_data)
    return StepResult(status, new_data, paper.train(state.policy, new_data, work))


CEGIL = Algorithm("cegil", cegil_step)


def get_new_data(state: LoopState, paper: Helpers, work: IterationWork) -> tuple[Dataset, str]:
    """Algorithm 2, ``getNewData(D, N)``."""
    if len(state.dataset) == 0:  # sample traces from the initial set
        return epsilon_net_data(paper, work), NEW_DATA
    cex_traces = paper.counter_examples(state.policy, work)  # falsify (then validate, search)
    if cex_traces:
        return fix_and_merge(paper, state.dataset, cex_traces, work)
    return state.dataset, NO_COUNTER_EXAMPLE  # success


def epsilon_net_data(paper: Helpers, work: IterationWork, filtered: bool = True) -> Dataset:
    """``gridFilter(simNominal(getInitSamples(X0, eps)))``: the expert's traces from the
    epsilon-net of X0 (or the run's ``init_samples`` design; X0 inflated by its ``margin``),
    one sample per cell (all of them if not ``filtered``)."""
    config = paper.config
    init_samples = get_init_samples(paper.training.x0, config.eps, config.init_samples, config.seed)
    work.starts.append(init_samples)
    data = paper.to_dataset(paper.sim_nominal(init_samples, work))
    return paper.grid_filter(data) if filtered else data


def fix_and_merge(
    paper: Helpers, data: Dataset, cex_traces: list[Trajectory], work: IterationWork
) -> tuple[Dataset, str]:
    """Algorithm 3, ``fixAndMerge(D, CexTraces)``: replay the expert from counter-examples.

    The samples are the observations (x, u_{k-1}) at the control steps of the counter-example
    traces, ordered by how far each trace has gone since it left Cover(D) (see
    :func:`_departure_order`), so that the selectNeigh budget goes to where the learner leaves
    the data. The expert restarts from x with the learner's u_{k-1}. If the fixed traces land
    only in covered cells, the status is "Counter-examples do not add new data." (D is
    unchanged).
    """
    covered = paper.cover(data)
    samples = _departure_order(paper.grid, paper.problem, cex_traces, covered)
    states, previous_actions = paper.problem.split(samples)
    neigh = paper.grid.grid_filter(states, covered)  # gridFilter(CexTraces) \ Cover(D)
    if len(neigh) == 0:
        return data, NO_NEW_DATA
    neigh = neigh[paper.grid.select_neigh(states[neigh], covered, paper.config.neigh_budget)]
    fixed_traces = paper.sim_nominal(states[neigh], work, previous_actions[neigh])
    merged = Dataset.concat(data, paper.to_dataset(fixed_traces, after=data))  # D keeps its cells
    new_data = paper.grid_filter(merged)
    # The paper reports new data here even if every fixed sample fell in a covered cell; then
    # D_new = D and the loop stops, so say what happened.
    return (new_data, NEW_DATA) if len(new_data) > len(data) else (data, NO_NEW_DATA)


def _departure_order(
    grid: StateGrid, problem: Problem, traces: Sequence[Trajectory], covered: np.ndarray
) -> np.ndarray:
    """The traces' observations, ordered by their rank among the trace's uncovered states.

    Rank 0 is where a trace first leaves Cover(D), rank 1 the next uncovered state, and so on;
    ties go to the worse trace. A trace that drifts off after following the data for seconds
    thus gets its budget at the drift, not at its (covered or far) start or end.
    """
    obs = np.concatenate([t.observations for t in traces])
    trace = np.concatenate([np.full(t.steps, i) for i, t in enumerate(traces)])
    uncovered = ~np.isin(grid.keys(problem.split(obs)[0]), covered)
    # Rank of each uncovered state within its own trace (cumulative count restarted per trace).
    count = np.cumsum(uncovered)
    starts = np.concatenate([[0], np.cumsum([t.steps for t in traces])[:-1]])
    before = (count - uncovered)[starts][trace]
    rank = count - uncovered - before
    return obs[np.lexsort((trace, rank))]
