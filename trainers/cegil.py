"""Algorithms 1-3 of Dang et al. (Section IV), to be read beside the paper.

* Algorithm 1 is :func:`cegil`: ``getNewData`` then ``Train`` until no new data or k > k_max;
* Algorithm 2 is :func:`get_new_data`: epsilon-net traces of the expert first (``simNominal``
  then ``gridFilter``), afterwards ``falsify`` the current network, and when that finds
  nothing, ``validation`` i.i.d. uniform starts of X0, and when they are clean, a ``final
  search``, the falsifier with a larger budget (beyond the paper: their violations are
  counter-examples too; :mod:`trainers.certificate`, :mod:`trainers.falsify`);
* Algorithm 3 is :func:`fix_and_merge`: ``gridFilter`` the counter-example traces minus
  ``Cover(D)``, ``selectNeigh``, ``simNominal`` from those states, ``gridFilter(D ∪ Fixed)``.

At k_max the last network is checked the same way (:func:`check_last_network`). The
helpers ``simNominal``, ``gridFilter``, ``Cover``, ``falsify`` and ``Train`` are methods of
:class:`trainers.run.Run`, bound to the run's problem and settings.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from cegil_gym.problems import Problem
from cegil_gym.rollout import Trajectory
from trainers.dataset import Dataset
from trainers.grid import StateGrid, get_init_samples
from trainers.run import NEW_DATA, NO_COUNTER_EXAMPLE, NO_NEW_DATA, Run


def get_new_data(run: Run) -> tuple[Dataset, str]:
    """Algorithm 2, ``getNewData(D, N)``."""
    if len(run.dataset) == 0:  # sample traces from the initial set
        init_samples = get_init_samples(run.problem.x0, run.config.eps)
        run.starts = np.concatenate([run.starts, init_samples])
        init_traces = run.sim_nominal(init_samples)
        return run.grid_filter(run.to_dataset(init_traces)), NEW_DATA
    cex_traces = run.counter_examples()  # search for counter-examples (then validate, search)
    if cex_traces:
        return fix_and_merge(run, run.dataset, cex_traces)
    return run.dataset, NO_COUNTER_EXAMPLE  # success


def fix_and_merge(run: Run, data: Dataset, cex_traces: list[Trajectory]) -> tuple[Dataset, str]:
    """Algorithm 3, ``fixAndMerge(D, CexTraces)``: replay the expert from counter-examples.

    The samples are the observations (x, u_{k-1}) at the control steps of the counter-example
    traces, ordered by how far each trace has gone since it left Cover(D) (see
    :func:`_departure_order`), so that the selectNeigh budget goes to where the learner leaves
    the data. The expert restarts from x with the learner's u_{k-1}. If the fixed traces land
    only in covered cells, the status is "Counter-examples do not add new data." (D is
    unchanged).
    """
    covered = run.cover(data)
    samples = _departure_order(run.grid, run.problem, cex_traces, covered)
    states, previous_actions = run.problem.split(samples)
    neigh = run.grid.grid_filter(states, covered)  # gridFilter(CexTraces) \ Cover(D)
    if len(neigh) == 0:
        return data, NO_NEW_DATA
    neigh = neigh[run.grid.select_neigh(states[neigh], covered, run.config.neigh_budget)]
    fixed_traces = run.sim_nominal(states[neigh], previous_actions[neigh])
    merged = Dataset.concat(data, run.to_dataset(fixed_traces))  # D first: it keeps its cells
    new_data = run.grid_filter(merged)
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


def cegil(run: Run) -> str:
    """Algorithm 1: aggregate data and retrain until no new data or k > k_max."""
    status = run.history[-1].status if run.history else NEW_DATA
    while status == NEW_DATA and run.iteration < run.config.k_max:
        run.iteration += 1  # k
        started = time.perf_counter()
        new_data, status = get_new_data(run)  # (D_k, Status) <- getNewData(N_{k-1}, D_{k-1})
        changed = status == NEW_DATA  # D_k != D_{k-1} (then D_{k-1} ⊂ D_k)
        run.dataset = new_data
        if changed:
            run.policy = run.train(run.dataset)  # N_k <- Train(D_k)
        run.end_iteration(status, started, trained=changed)
    if status == NEW_DATA and run.config.validation:
        status = check_last_network(run)
    return status  # the loop ends when D_k = D_{k-1}, i.e. the status is no longer NEW_DATA


def check_last_network(run: Run) -> str:
    """At k_max, check N_{k_max} (falsify, validate, final search), which the loop trained but
    never checked.

    If none finds anything, iteration k_max + 1 is recorded as the loop would have recorded it,
    "No counter-example found."; otherwise nothing is recorded (no expert time is spent on
    data that no network would be trained on) and the status stays "New data available",
    so that ``--resume DIR --k-max K`` goes on from iteration k_max + 1 as usual.
    """
    run.iteration += 1
    started = time.perf_counter()
    cex = run.counter_examples()
    if not cex:
        run.end_iteration(NO_COUNTER_EXAMPLE, started, trained=False)
        return NO_COUNTER_EXAMPLE
    print(f"k_max reached; the last network still fails: {len(cex)} counter-examples "
          f"(found by the {run.cex_source})")  # fmt: skip
    run.iteration -= 1
    run.discard_checks()
    return NEW_DATA
