"""Behaviour cloning: one fit to the expert's epsilon-net traces, then only checked.

The imitation baseline below DAgger and CEGIL: iteration 1 is CEGIL's (``simNominal`` from
the epsilon-net of X0, ``gridFilter``, ``Train``); a later iteration checks the network as
CEGIL does and ends the run, since behaviour cloning asks the expert nothing more.
"""

from __future__ import annotations

from trainers.cegil import epsilon_net_data
from trainers.helpers import Helpers
from trainers.iteration import IterationWork
from trainers.run import NEW_DATA, NO_COUNTER_EXAMPLE, NO_NEW_DATA, Algorithm, StepResult
from trainers.state import LoopState


def bc_step(state: LoopState, paper: Helpers, work: IterationWork) -> StepResult:
    """Iteration 1: N_1 <- Train(gridFilter(simNominal(epsilon-net))); then the status of N_1:
    "No counter-example found." or, if the checks find any, "Counter-examples do not add new
    data." (behaviour cloning adds none)."""
    if len(state.dataset) == 0:
        data = epsilon_net_data(paper, work)
        return StepResult(NEW_DATA, data, paper.train(None, data, work))
    found = paper.counter_examples(state.policy, work)
    return StepResult(NO_NEW_DATA if found else NO_COUNTER_EXAMPLE, state.dataset)


BC = Algorithm("bc", bc_step)
