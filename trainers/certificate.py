"""Validation and the statistical certificate: i.i.d. uniform starts of X0, judged in batches.

The falsifier's samples are chosen adversarially, so "No counter-example found." after its
budget says nothing about how often a start violates the requirement. Uniform i.i.d. starts
do: with k violations in N starts, the exact (Clopper-Pearson) one-sided upper bound on

    p = P(x0 ~ Uniform(X0) gives a closed loop that violates Phi(p_bar))

at confidence 1 - delta is the p for which P(Binomial(N, p) <= k) = delta. It bounds a
probability over starts drawn uniformly from X0; it is not a guarantee for every start.

Two uses, each on its own seed stream so that neither reuses the other's starts:

* :func:`validate` after the falsifier finds nothing (the trainer's loop): violating traces
  are counter-examples that go through fixAndMerge like the falsifier's;
* :func:`certify` once at the end of a run, on fresh starts that no decision of the loop
  has seen (a bound computed on the sample that ended the loop would be biased by that stop).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from cegil_gym.errors import ConfigurationError
from cegil_gym.executors import IN_PROCESS, Executor
from cegil_gym.problems import Box, Problem
from cegil_gym.rollout import Policy, RolloutOptions, Trajectory, rollout
from cegil_gym.stl import violated, worst_first

HELD_OUT_SEED = 12345
"""Seed of the held-out certificate starts: the same documented set for every learner."""
BATCH_SIZE = 2048
"""Closed loops simulated together (the vector env): as fast per loop as 4,096 a batch at half
the memory (docs/design.md, "Why the defaults are what they are"). A worker process that grows
by 300 MB past its first task is restarted by loky's leak check, with a warning in the log."""
KEPT_VIOLATIONS = 8192
"""Violating starts a certificate keeps, worst first, for the loop to replay: one validation
round's worth (a network that violates more often never passed its validation)."""
ROUND = 4
"""Batches per round of a judging that stops at its first violation (8,192 starts at
:data:`BATCH_SIZE`): a fixed count, so that which starts are judged, and which
counter-examples go on to fixAndMerge, is the same on any executor and worker count."""


def uniform_starts(x0: Box, samples: int, rng: np.random.Generator) -> np.ndarray:
    """``samples`` i.i.d. uniform starts in X0, (samples, dim); fixed dimensions stay fixed."""
    return rng.uniform(x0.low, x0.high, size=(samples, x0.dim))


def upper_bound(violations: int, samples: int, confidence: float) -> float:
    """Clopper-Pearson one-sided upper bound on the violation probability.

    >>> round(upper_bound(0, 10_000, 0.95), 7)
    0.0002995
    """
    from scipy.stats import binomtest  # here: 62 MB that validation's workers need not load

    if samples < 1:
        raise ConfigurationError(f"a bound needs at least one sample, got {samples}")
    if not 0 < confidence < 1:
        raise ConfigurationError(f"confidence must lie in (0, 1), got {confidence}")
    test = binomtest(violations, samples, alternative="less")
    return float(test.proportion_ci(confidence_level=confidence, method="exact").high)


@dataclass(frozen=True)
class Judgement:
    """rho(Phi(p_bar)) of a policy's closed loop from each of a set of starts.

    :param starts: the initial states, (N, dim).
    :param robustness: rho at t = 0 from each, (N,).
    :param counter_examples: the traces with rho < 0, worst first (when kept).
    """

    starts: np.ndarray
    robustness: np.ndarray
    counter_examples: list[Trajectory]

    @property
    def violations(self) -> int:
        return int(violated(self.robustness).sum())

    @property
    def worst_start(self) -> np.ndarray:
        return self.starts[int(np.argmin(self.robustness))]


def judge(
    policy: Policy,
    problem: Problem,
    starts: np.ndarray,
    *,
    keep_counter_examples: bool = False,
    batch_size: int = BATCH_SIZE,
    executor: Executor = IN_PROCESS,
    stop_at_violation: bool = False,
) -> Judgement:
    """Simulate ``policy`` from every start in batches; keep only rho (and violating traces).

    Memory stays at one batch of traces per process: 100,000 full traces would take ~1.5 GB.
    With an ``executor`` of several workers the batches run there, the policy pickled to
    each: the same batches, so the same rho, as in this process.

    With ``stop_at_violation`` the batches count in rounds of :data:`ROUND`, and the first
    round that holds a violation is the last: the judgement covers the starts judged so far
    (a prefix of ``starts``, the same whatever the workers' timing). The batches are drawn
    by the executor as workers free up, so no worker waits for a round to end; once the last
    round is known, no further batch starts, and those already running past it are dropped.
    """
    batches = [starts[b : b + batch_size] for b in range(0, len(starts), batch_size)]
    tasks = [(policy, problem, batch, keep_counter_examples) for batch in batches]
    judged = len(tasks)  # lowered to the end of the first round that holds a violation

    def until_judged() -> Iterator[tuple[Any, ...]]:
        """The tasks in order, none past ``judged`` as it stands when the next is drawn."""
        for index, task in enumerate(tasks):
            if index >= judged:
                return
            yield task

    results: list[tuple[np.ndarray, list[Trajectory]]] = []
    if executor.workers < 2 or len(tasks) < 2:
        outcomes: Iterator[tuple[np.ndarray, list[Trajectory]]] = (
            _judge_batch(*task) for task in until_judged()
        )
    else:
        outcomes = executor.map(_judge_batch, until_judged())
    for index, (rho, kept) in enumerate(outcomes):
        if index >= judged:
            continue  # running when the last round became known: past the prefix
        results.append((rho, kept))
        if stop_at_violation and violated(rho).any():  # the first one's round end is the least
            judged = min(judged, (index // ROUND + 1) * ROUND)
    rho = np.concatenate([r for r, _ in results]) if results else np.zeros(0)
    cex = [t for _, kept in results for t in kept]
    return Judgement(starts[: len(rho)], rho, sorted(cex, key=_rho))


def _judge_batch(
    policy: Policy, problem: Problem, starts: np.ndarray, keep_counter_examples: bool
) -> tuple[np.ndarray, list[Trajectory]]:
    """rho of each start of one batch, and its violating traces if kept."""
    traces = rollout(policy, problem, starts, RolloutOptions(robustness=True))
    rho = np.array([t.robustness for t in traces], dtype=np.float64)
    return rho, [t for t in traces if keep_counter_examples and violated(t.robustness)]


def _rho(trace: Trajectory) -> float:
    return worst_first(float(trace.robustness))


def validate(
    policy: Policy,
    problem: Problem,
    samples: int,
    rng: np.random.Generator,
    executor: Executor = IN_PROCESS,
    stop_at_violation: bool = True,
) -> Judgement:
    """The loop's check after an unsuccessful falsification: violating traces, worst first.

    By default it stops at the first round of batches that holds a violation (see
    :func:`judge`): those counter-examples send the loop on, and the rest of the starts would
    judge a network that is about to be retrained. Only a clean validation ends the loop, and
    that one has judged all ``samples`` starts.
    """
    starts = uniform_starts(problem.x0, samples, rng)
    return judge(
        policy, problem, starts, keep_counter_examples=True, executor=executor,
        stop_at_violation=stop_at_violation,
    )  # fmt: skip


@dataclass(frozen=True)
class Certificate:
    """The bound on the violation probability from N i.i.d. uniform starts of X0.

    :param samples: N.
    :param violations: k, the starts whose closed loop violates Phi(p_bar).
    :param confidence: 1 - delta.
    :param upper_bound: the Clopper-Pearson one-sided upper bound at that confidence.
    :param seed: seed of ``numpy.random.default_rng`` that drew the starts.
    :param rho_min: the lowest robustness over the starts.
    :param rho_q01: its 1% quantile.
    :param rho_median: its median.
    :param look: which of the run's certificates this is, 1 for the first (:func:`certify`).
    :param looks: the most certificates the run may take, L; each look's bound is at
        confidence 1 - delta / L, so that every bound the run reports holds at 1 - delta
        (Bonferroni), however many looks it took.
    :param iteration: the iteration whose network it certifies (None: not a run's).
    :param violating_starts: the violating starts, worst first (at most
        :data:`KEPT_VIOLATIONS`): the loop replays them as counter-examples.
    :param drawn_from: the set the starts were drawn from: X0, or X0 and a margin
        (``trainers.evaluate --x0 margin``), as :func:`~cegil_gym.problems.margin_label`
        names it.
    """

    samples: int
    violations: int
    confidence: float
    upper_bound: float
    seed: int
    rho_min: float
    rho_q01: float
    rho_median: float
    look: int = 1
    looks: int = 1
    iteration: int | None = None
    violating_starts: list[list[float]] = field(default_factory=list)
    drawn_from: str = "X0"

    @classmethod
    def from_robustness(
        cls, robustness: np.ndarray, confidence: float, seed: int, **look: Any
    ) -> Certificate:
        """The bound of rho over i.i.d. starts; ``look`` holds the look's own fields."""
        k, n = int(violated(robustness).sum()), len(robustness)
        q01, median = np.quantile(robustness, [0.01, 0.5])
        return cls(
            samples=n,
            violations=k,
            confidence=confidence,
            upper_bound=upper_bound(k, n, confidence),
            seed=seed,
            rho_min=float(robustness.min()),
            rho_q01=float(q01),
            rho_median=float(median),
            **look,
        )

    @property
    def run_confidence(self) -> float:
        """1 - delta: the confidence of the run's bound, over all its L looks."""
        return 1 - self.looks * (1 - self.confidence)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def summary(self) -> str:
        """One sentence that says what the bound is and what it is not."""
        looks = (
            f"; look {self.look} of at most {self.looks}, each at 1 - delta / {self.looks} "
            f"(Bonferroni: {100 * self.run_confidence:.3g}% for the run)"
            if self.looks > 1
            else ""
        )
        return (
            f"{self.violations} of {self.samples:,} uniform starts of {self.drawn_from} violate "
            f"Phi(p_bar) (seed {self.seed}): P(violation) <= {self.upper_bound:.2e} at "
            f"{100 * self.confidence:.4g}% confidence, for a start drawn uniformly from "
            f"{self.drawn_from} "
            f"(not a guarantee for every start){looks}; rho min {self.rho_min:+.3f}, "
            f"1% {self.rho_q01:+.3f}, median {self.rho_median:+.3f}"
        )


def worst_violators(starts: np.ndarray, robustness: np.ndarray) -> list[list[float]]:
    """The violating starts, lowest rho first, at most :data:`KEPT_VIOLATIONS` of them."""
    bad = np.flatnonzero(violated(robustness))
    order = np.argsort(worst_first(robustness[bad]), kind="stable")
    return starts[bad[order][:KEPT_VIOLATIONS]].tolist()


def look_seed(look: int) -> int:
    """The seed of look ``look``'s held-out starts: :data:`HELD_OUT_SEED` for the first (the
    same documented set for every learner), the next integers for later looks (fresh starts
    that no decision of the loop has seen)."""
    return HELD_OUT_SEED + look - 1


def certify(
    policy: Policy,
    problem: Problem,
    samples: int,
    *,
    confidence: float = 0.95,
    look: int = 1,
    looks: int = 1,
    iteration: int | None = None,
    seed: int | None = None,
    drawn_from: str = "X0",
    executor: Executor = IN_PROCESS,
) -> tuple[Certificate, Judgement]:
    """The certificate of ``policy`` on ``samples`` held-out uniform starts of the problem's
    X0 (named ``drawn_from``), and their rho: look ``look`` of at most ``looks``, on starts
    of its own (``seed``, by default :func:`look_seed`), its bound at confidence
    1 - (1 - ``confidence``) / ``looks``."""
    seed = look_seed(look) if seed is None else seed
    starts = uniform_starts(problem.x0, samples, np.random.default_rng(seed))
    judgement = judge(policy, problem, starts, executor=executor)
    certificate = Certificate.from_robustness(
        judgement.robustness, 1 - (1 - confidence) / looks, seed, look=look, looks=looks,
        iteration=iteration, violating_starts=worst_violators(starts, judgement.robustness),
        drawn_from=drawn_from,
    )  # fmt: skip
    return certificate, judgement
