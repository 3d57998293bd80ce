"""The work a trainer run did, and what it cost: judge a lever by work, not by the host's wall.

The trainer is deterministic, so the work of a run (expert solves, sample-epochs trained,
validation starts, falsifier and final-search simulations judged, networks judged) is the
same on any host, while its wall time is not: the default run took 4.9 to 6.5 minutes on the
same 2-core machine at different hours. Runs of two settings are therefore compared on their
work, each phase priced at the seconds per unit that all the compared runs took together
(:func:`unit_costs`): the host's drift over the hours between them is shared by both, not
credited to a lever.

Everything is read from the runs' ``report.json`` (:func:`iteration_work`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from trainers.policies import VAL_FRACTION

UNITS = {
    "expert": "expert solve",
    "training": "sample-epoch",
    "validation": "validation start",
    "falsification": "falsifier simulation",
    "final search": "final-search simulation",
    "judging": "network judged",
}
"""Each timed phase of an iteration (``report.json``'s ``phases``) and its unit of work. The
``writing`` phase (checkpoints, milliseconds) has none."""

Work = dict[str, float]


def iteration_work(row: Mapping[str, Any]) -> Work:
    """The work of one iteration of ``report.json``, per phase of :data:`UNITS`.

    A trained iteration fitted ``epochs`` passes over the ``train_samples`` of its training
    split and judged the new network (sigma and its front); an untrained one did neither. A
    report made before it held ``train_samples`` split off exactly ``round(n * VAL_FRACTION)``
    of its ``n`` samples for validation.
    """
    trained = row["epochs"] is not None
    if not trained:
        train_samples = 0
    elif row.get("train_samples") is not None:
        train_samples = row["train_samples"]
    else:
        train_samples = row["dataset_size"] - round(row["dataset_size"] * VAL_FRACTION)
    return {
        "expert": row["expert_solves"],
        "training": row["epochs"] * train_samples if trained else 0,
        "validation": row["validation_samples"],
        "falsification": row["simulations"],
        "final search": row.get("final_search_simulations", 0),
        "judging": int(trained),
    }


def total(works: Iterable[Work]) -> Work:
    """The phases' work summed over iterations (or runs)."""
    works = list(works)
    return {phase: sum(w[phase] for w in works) for phase in UNITS}


def run_work(iterations: Sequence[Mapping[str, Any]]) -> Work:
    """The work of a whole run, from its ``report.json`` iterations."""
    return total(iteration_work(row) for row in iterations)


def unit_costs(runs: Iterable[Sequence[Mapping[str, Any]]]) -> dict[str, float]:
    """Seconds per unit of each phase's work, pooled over every iteration of ``runs``: the
    phase's seconds over its work (0 where no run did that phase's work)."""
    rows = [row for iterations in runs for row in iterations]
    work = total(iteration_work(row) for row in rows)
    seconds = {phase: sum(row["phases"].get(phase, 0.0) for row in rows) for phase in UNITS}
    return {phase: seconds[phase] / work[phase] if work[phase] else 0.0 for phase in UNITS}


def modelled_seconds(work: Work, costs: Mapping[str, float]) -> float:
    """What ``work`` costs at ``costs`` (:func:`unit_costs`)."""
    return sum(costs[phase] * work[phase] for phase in UNITS)


def describe_costs(costs: Mapping[str, float]) -> str:
    """The unit costs as a sentence's list, e.g. ``2.45 ms per expert solve, ...``; a phase
    that no run did is left out."""

    def amount(seconds: float) -> str:
        if seconds >= 1.0:
            return f"{seconds:.2f} s"
        return f"{seconds * 1e6:.1f} us" if seconds < 1e-3 else f"{seconds * 1e3:.2f} ms"

    return ", ".join(
        f"{amount(costs[phase])} per {unit}" for phase, unit in UNITS.items() if costs[phase]
    )
