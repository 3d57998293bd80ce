"""Judging a learner against the expert: the paper's sigma and Pareto fronts, from one set of
judging starts for every run.

The judging starts are ``max_starts`` i.i.d. uniform starts of X0 drawn with
:data:`JUDGING_SEED`: one held-out set for every run, whatever its epsilon-net or seed, so that
the sigmas of two learners compare. The expert is slow, so its traces are simulated once per
run and cached in ``expert_traces.npz``. The trainer judges each iteration with these pieces
(:meth:`trainers.helpers.Helpers.judge`), the report its final network (:func:`judge_run`)::

    reference = expert_reference(run.dir, run.problem)  # once, cached
    front = learner_front(run.policy, reference.starts, run.problem)
    row["front"], row["sigma"] = front.to_dict(), similarity_from_fronts(reference.front, front)
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cegil_gym.executors import Executor, local
from cegil_gym.problems import Box, Problem, make_problem
from cegil_gym.rollout import Policy, RolloutOptions, judged_states, rollout
from cegil_gym.stl.mining import ParetoFront, check_monotone, mine_front, similarity_from_fronts
from trainers.certificate import Certificate, certify, uniform_starts
from trainers.config import Config
from trainers.environment import usable_cores
from trainers.iteration import IterationReport
from trainers.policies import judging_form, load_policy
from trainers.state import read_report, run_config
from trainers.storage import atomic_write

EXPERT_TRACES = "expert_traces.npz"
"""The expert's traces from the judging starts, cached in the run directory."""
CERTIFICATE_RHO = "certificate.npz"
"""The final policy's rho from each held-out start, beside report.json's certificate."""
JUDGING_SEED = 271828
"""Seed of sigma's judging starts: not the certificate's (``HELD_OUT_SEED``) nor a run's."""


@dataclass(frozen=True, eq=False)
class ExpertReference:
    """What a learner is judged against: the expert's traces from the judging starts.

    :param starts: the judging starts whose traces are kept, (N, n).
    :param traces: the expert's closed-loop states from each, (T_i, n) every ``problem.dt``.
    :param front: their Pareto front (:func:`cegil_gym.stl.mining.mine_front` defaults).
    :param failures: judging traces that a failure of the expert cut short (left out of
        ``starts`` and ``traces`` unless all were).
    """

    starts: np.ndarray
    traces: list[np.ndarray]
    front: ParetoFront
    failures: int = 0


def judging_starts(x0: Box, samples: int, seed: int = JUDGING_SEED) -> np.ndarray:
    """``samples`` i.i.d. uniform starts of X0 from ``seed``: the same set for every learner.

    A set of its own, not the run's epsilon-net: learners trained with different eps were
    judged on different starts, so their sigmas did not compare. The first ``n`` starts of a
    larger set are the ``n`` of a smaller one.

    :param x0: the initial set.
    :param samples: how many (each costs one expert trace, ~0.2 s).
    :param seed: seed of ``numpy.random.default_rng`` that draws them.
    """
    return uniform_starts(x0, samples, np.random.default_rng(seed))


def closed_loop_states(policy: Policy, problem: Problem, starts: np.ndarray) -> list[np.ndarray]:
    """States (T_i, n) of a learner's closed loop from each start, batched (the expert's
    reference traces go through :func:`expert_reference`, one episode at a time); an episode
    that left the state box ends in NaN (:func:`~cegil_gym.rollout.judged_states`), so that
    no valuation holds on it."""
    return [judged_states(t, problem) for t in rollout(policy, problem, starts)]


def expert_reference(
    directory: Path,
    problem: Problem,
    *,
    max_starts: int = 32,
    executor: Executor | None = None,
) -> ExpertReference:
    """The expert's traces from the run's judging starts (cached in the run) and their front.

    A trace that the expert's failure (one of the problem's ``expert_failures``) cut short
    would bias the front (its robustness is that of a shorter trace), so such traces and their
    starts are left out and counted in ``failures``, unless every trace failed: then all are
    kept, a biased front rather than none.

    :param directory: the run directory; ``expert_traces.npz`` there is reused when it holds
        the same starts and plant, else (re)written.
    :param problem: the run's problem (X0, spec, expert).
    :param max_starts: how many judging starts (:func:`judging_starts`).
    :param executor: where the expert runs (None: :func:`~trainers.environment.usable_cores`
        local processes, as the trainer's default ``--n-jobs``).
    """
    starts = judging_starts(problem.x0, max_starts)
    path = Path(directory) / EXPERT_TRACES
    plant = _plant(problem)
    cached = _load_traces(path, starts, plant)
    if cached is None:
        expert, catch = problem.make_expert(), problem.expert_failures
        options = RolloutOptions(batched=False, catch=catch)
        trajectories = rollout(
            expert, problem, starts, options, executor=executor or local(usable_cores())
        )
        cached = (
            [t.states for t in trajectories],
            np.array([t.failure is not None for t in trajectories]),
        )
        _save_traces(path, starts, plant, *cached)
    traces, failed = cached
    if failed.any():
        kept = ~failed if not failed.all() else np.ones_like(failed)
        print(
            f"the expert failed on {failed.sum()} of {len(starts)} judging starts; "
            + ("those are left out of its front" if not failed.all() else "all are kept"),
            file=sys.stderr,
        )
        starts, traces = starts[kept], [t for t, k in zip(traces, kept, strict=True) if k]
    front = mine_front(problem.spec, traces, problem.dt)
    return ExpertReference(starts, traces, front, failures=int(failed.sum()))


def learner_front(policy: Policy, starts: np.ndarray, problem: Problem) -> ParetoFront:
    """The Pareto front of ``policy``'s traces from ``starts`` (batched rollouts: cheap)."""
    return mine_front(problem.spec, closed_loop_states(policy, problem, starts), problem.dt)


def _plant(problem: Problem) -> str:
    """What the cached expert traces depend on besides their starts: the problem and env."""
    return json.dumps([problem.id, problem.env_id, dict(problem.env_kwargs)], sort_keys=True)


def _save_traces(
    path: Path, starts: np.ndarray, plant: str, traces: list[np.ndarray], failed: np.ndarray
) -> None:
    lengths = np.array([len(s) for s in traces])
    padded = np.full((len(traces), lengths.max(), traces[0].shape[1]), np.nan)
    for row, states in zip(padded, traces, strict=True):
        row[: len(states)] = states
    with atomic_write(path) as fh:
        np.savez(
            fh, starts=starts, plant=np.array(plant), states=padded, lengths=lengths, failed=failed
        )


def _load_traces(
    path: Path, starts: np.ndarray, plant: str
) -> tuple[list[np.ndarray], np.ndarray] | None:
    """The cached traces and which the expert's failure cut short, if ``path`` holds them for
    these starts and plant (a cache from before ``failed`` was kept is stale), else None."""
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as data:
        if "plant" not in data or str(data["plant"]) != plant or "failed" not in data:
            return None
        if not np.array_equal(data["starts"], starts):
            return None
        traces = [row[:n] for row, n in zip(data["states"], data["lengths"], strict=True)]
        return traces, data["failed"]


@dataclass(frozen=True, eq=False)
class RunJudgement:
    """A finished run's final network judged against the expert, with what the run recorded.

    :param config: the run's settings.
    :param problem: its problem.
    :param iterations: its iterations' records (report.json), in order.
    :param reference: the expert's traces from the judging starts and their front.
    :param learner_traces: the final network's closed loops from the same starts.
    :param front: their Pareto front.
    :param sigma: sigma(expert, network) over the whole parameter box.
    :param certificate: the run's certificate (computed here if it has none).
    :param robustness: rho of each of the certificate's held-out starts.
    :param looks: every certificate the run took (``report.json``'s ``certificate_looks``).
    """

    config: Config
    problem: Problem
    iterations: list[IterationReport]
    reference: ExpertReference
    learner_traces: list[np.ndarray]
    front: ParetoFront
    sigma: float
    certificate: Certificate
    robustness: np.ndarray
    looks: list[Certificate]


def judge_run(
    directory: Path,
    *,
    max_starts: int | None = None,
    samples: int = 10_000,
    executor: Executor | None = None,
) -> RunJudgement:
    """Judge the final network of the finished run in ``directory``, as the trainer judged it
    (its judging form, :func:`~trainers.policies.judging_form`).

    :param max_starts: how many judging starts (expert traces, cached); None: the run's.
    :param samples: held-out uniform starts of the certificate, when the run has none.
    :param executor: where the expert runs (None: :func:`~trainers.environment.usable_cores`
        local processes, as the trainer's default ``--n-jobs``).
    :raises CheckpointError: no finished run in ``directory`` (:func:`trainers.state.read_report`).
    """
    _, run = read_report(directory)
    config = run_config(directory, run)
    problem = make_problem(config.problem, **config.problem_kwargs)
    policy = judging_form(load_policy(directory / "policy.pt"))
    reference = expert_reference(
        directory,
        problem,
        max_starts=config.judging if max_starts is None else max_starts,
        executor=executor,
    )
    check_monotone(problem.spec, reference.traces, problem.dt)
    learner_traces = closed_loop_states(policy, problem, reference.starts)
    front = mine_front(problem.spec, learner_traces, problem.dt)
    certificate, robustness = run_certificate(directory, run, policy, problem, config, samples)
    return RunJudgement(
        config=config,
        problem=problem,
        iterations=[IterationReport(**r) for r in run["iterations"]],
        reference=reference,
        learner_traces=learner_traces,
        front=front,
        sigma=similarity_from_fronts(reference.front, front),
        certificate=certificate,
        robustness=robustness,
        looks=[Certificate(**look) for look in run.get("certificate_looks", [])],
    )


def run_certificate(
    directory: Path,
    run: dict[str, Any],
    policy: Policy,
    problem: Problem,
    config: Config,
    samples: int,
) -> tuple[Certificate, np.ndarray]:
    """The run's certificate and rho per held-out start; computed here if the run has none."""
    path = Path(directory) / CERTIFICATE_RHO
    if run.get("certificate") and path.exists():
        with np.load(path) as saved:
            return Certificate(**run["certificate"]), saved["robustness"]
    certificate, judgement = certify(
        policy, problem, samples, confidence=config.certificate.confidence
    )
    return certificate, judgement.robustness
