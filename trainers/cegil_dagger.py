"""The CEGIL trainer: Algorithms 1-3 of Dang et al., run as ``python -m trainers.cegil_dagger``.

Read it beside the paper (Section IV):

* Algorithm 1 is :func:`cegil`: ``getNewData`` then ``Train`` until no new data or k > k_max;
* Algorithm 2 is :func:`get_new_data`: epsilon-net traces of the expert first (``simNominal``
  then ``gridFilter``), afterwards ``falsify`` the current network, and when that finds
  nothing, ``validation`` i.i.d. uniform starts of X0 (beyond the paper: their violations are
  counter-examples too; ``trainers.certificate``);
* Algorithm 3 is :func:`fix_and_merge`: ``gridFilter`` the counter-example traces minus
  ``Cover(D)``, ``selectNeigh``, ``simNominal`` from those states, ``gridFilter(D ∪ Fixed)``.

At k_max the last network is falsified and validated too (:func:`check_last_network`). The
final network gets a certificate: the Clopper-Pearson bound on its violation probability from
fresh held-out uniform starts, in ``report.json`` and the last line.

``--algorithm dagger`` runs classic DAgger on the same machinery for comparison
(:func:`dagger`). Each iteration is checkpointed atomically in the run directory and a run
resumes with ``--resume DIR``.

Exit codes: 0 "No counter-example found.", 3 "Counter-examples do not add new data.",
4 k_max reached with "New data available for training.", 2 bad arguments, 130 interrupted
(resume with ``--resume``).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.base_class import BasePolicy
from stable_baselines3.common.logger import Logger, configure

from cegil_gym.envs import X0_HIGH, X0_LOW
from cegil_gym.envs.dynamics import TS
from cegil_gym.envs.flying_robot import STATE_BOUND
from cegil_gym.experts import ExpertFailure, FlyingRobotMPC
from cegil_gym.rollout import Trajectory, rollout
from cegil_gym.specs import PSTLSpec, flying_robot_requirement
from cegil_gym.stl.mining import similarity_from_fronts
from trainers.certificate import Certificate, Judgement, certify, validate
from trainers.falsify import METHODS, FalsificationResult, falsify
from trainers.grid import Box, Dataset, StateGrid, atomic_write, coverage, get_init_samples
from trainers.policies import fit_policy, load_policy, make_policy, save_policy
from trainers.report import (
    CERTIFICATE_RHO,
    ExpertReference,
    expert_reference,
    learner_front,
    report,
)

NEW_DATA = "New data available for training."
NO_COUNTER_EXAMPLE = "No counter-example found."
NO_NEW_DATA = "Counter-examples do not add new data."
EXIT_CODES = {NO_COUNTER_EXAMPLE: 0, NO_NEW_DATA: 3, NEW_DATA: 4}
EXIT_INTERRUPTED = 130
VALIDATION_STREAM = 1
"""Third word of the validation starts' seed, (seed, k, VALIDATION_STREAM)."""


@dataclass
class Config:
    """Settings of a run; every field is also a command-line flag (``--k-max`` for k_max)."""

    env_id: str = field(default="FlyingRobot-v0", metadata={"help": "registered env id"})
    dynamics: str = field(default="differential", metadata={"help": "plant model variant"})
    algorithm: str = field(
        default="cegil", metadata={"help": "cegil (Algorithms 1-3) or dagger (baseline)"}
    )
    eps: float = field(default=0.3, metadata={"help": "half side of the epsilon-net cells over X0"})
    state_eps: float = field(
        default=0.1, metadata={"help": "half side of the state-space grid cells (gridFilter)"}
    )
    fine_eps: float = field(
        default=0.1, metadata={"help": "half side of the finer grid of the coverage measure"}
    )
    k_max: int = field(default=10, metadata={"help": "most iterations of Algorithm 1"})
    budget: int = field(default=2000, metadata={"help": "falsification budget, simulations"})
    method: str = field(
        default="global-nelder-mead", metadata={"help": f"falsifier: {', '.join(METHODS)}"}
    )
    validation: int = field(
        default=100_000,
        metadata={
            "help": "i.i.d. uniform starts of X0 that must be clean too before 'No "
            "counter-example found.'; violating ones are counter-examples (0: the paper's loop)"
        },
    )
    certificate: int = field(
        default=100_000,
        metadata={"help": "held-out uniform starts of the final certificate (0: none)"},
    )
    confidence: float = field(
        default=0.95, metadata={"help": "confidence 1 - delta of the certificate's bound"}
    )
    neigh_budget: int = field(
        default=128, metadata={"help": "selectNeigh: most new nominal traces per iteration"}
    )
    policy: str = field(
        default="imitation",
        metadata={"help": "learner: imitation, ppo, td3 or package.module:Class"},
    )
    epochs: int = field(default=300, metadata={"help": "most training epochs per iteration"})
    batch_size: int = field(default=256, metadata={"help": "training minibatch size"})
    lr: float = field(default=1e-3, metadata={"help": "Adam learning rate"})
    patience: int = field(default=60, metadata={"help": "early-stopping patience, epochs"})
    warm_start: bool = field(
        default=True, metadata={"help": "continue training the previous network each iteration"}
    )
    dagger_rollouts: int = field(
        default=32, metadata={"help": "dagger: learner rollouts labelled per iteration"}
    )
    dagger_beta: float = field(
        default=0.5, metadata={"help": "dagger: expert share of the mixture, decays as beta^k"}
    )
    n_jobs: int = field(default=2, metadata={"help": "worker processes for the expert"})
    torch_threads: int = field(
        default=1,
        metadata={"help": "torch threads for training (1: 3x faster than 2 on a busy 2-core box)"},
    )
    seed: int = field(default=0, metadata={"help": "seed of everything random"})
    output_dir: str = field(default="runs", metadata={"help": "where run directories go"})
    progress: bool = field(default=True, metadata={"help": "show progress bars"})

    def __post_init__(self) -> None:
        if self.env_id not in PROBLEMS:
            raise ValueError(f"unknown env_id {self.env_id!r}; known: {sorted(PROBLEMS)}")
        if self.algorithm not in ("cegil", "dagger"):
            raise ValueError(f"algorithm must be 'cegil' or 'dagger', got {self.algorithm!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        for name in ("eps", "state_eps", "fine_eps", "lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("validation", "certificate"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.confidence < 1:
            raise ValueError(f"confidence must lie in (0, 1), got {self.confidence}")
        for name in (
            "k_max",
            "budget",
            "neigh_budget",
            "epochs",
            "batch_size",
            "n_jobs",
            "torch_threads",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class Problem:
    """What the loop needs to know about a plant: X0, the state box, the spec and the expert."""

    x0: Box
    state_box: Box
    spec: PSTLSpec

    def expert(self, config: Config) -> FlyingRobotMPC:
        return FlyingRobotMPC(dynamics=config.dynamics)


PROBLEMS = {
    "FlyingRobot-v0": Problem(
        x0=Box(X0_LOW, X0_HIGH),
        state_box=Box(np.full(6, -STATE_BOUND), np.full(6, STATE_BOUND)),
        spec=flying_robot_requirement(),
    )
}


@dataclass
class IterationReport:
    """The figures of one iteration of Algorithm 1, one row of ``report.json``."""

    iteration: int
    status: str
    dataset_size: int
    train_rmse: float | None
    val_rmse: float | None
    simulations: int
    counter_examples: int
    min_robustness: float | None
    coverage_x0: float
    visited_cells: int
    expert_solves: int
    expert_failures: int
    wall_time: float
    sigma: float | None = None
    front: dict[str, Any] | None = None
    validation_samples: int = 0
    validation_violations: int | None = None

    def summary(self) -> str:
        rmse = "-" if self.train_rmse is None else f"{self.train_rmse:.4f}/{self.val_rmse:.4f}"
        rho = "-" if self.min_robustness is None else f"{self.min_robustness:+.3f}"
        sigma = "-" if self.sigma is None else f"{self.sigma:.3f}"
        validated = (
            "-"
            if self.validation_violations is None
            else f"{self.validation_violations} of {self.validation_samples:,} violate"
        )
        return (
            f"iter {self.iteration} | data {self.dataset_size} | rmse train/val {rmse} | "
            f"sims {self.simulations} | cex {self.counter_examples} | min rho {rho} | "
            f"validation {validated} | "
            f"coverage {100 * self.coverage_x0:.1f}% of X0, {self.visited_cells} cells | "
            f"sigma {sigma} | {self.status}"
        )


class Run:
    """The state of one training run and its directory: dataset, policy, report, checkpoint."""

    def __init__(self, config: Config, directory: Path):
        self.config = config
        self.dir = directory
        self.problem = PROBLEMS[config.env_id]
        # Training and the batched rollouts of the network share the process's torch threads.
        torch.set_num_threads(config.torch_threads)
        self.grid = StateGrid(self.problem.state_box, config.state_eps)
        env = gym.make(config.env_id, dynamics=config.dynamics)
        self.observation_space, self.action_space = env.observation_space, env.action_space
        self.expert = self.problem.expert(config)
        self.dataset = Dataset.empty(self.observation_space.shape[0], self.action_space.shape[0])
        self.policy: BasePolicy | None = None
        self.iteration = 0
        self.history: list[IterationReport] = []
        self.starts = np.zeros((0, 6))
        self.visited = np.zeros(0, dtype=np.int64)
        self.logger: Logger = configure(str(directory), ["csv", *_tensorboard()])
        self._expert_solves = 0
        self._expert_failures = 0
        self._falsified: FalsificationResult | None = None
        self._validated: Judgement | None = None
        self._reference: ExpertReference | None = None
        self.certificate: Certificate | None = None

    # -- the paper's helper functions -------------------------------------------------

    def sim_nominal(
        self, states: np.ndarray, previous_actions: np.ndarray | None = None
    ) -> list[Trajectory]:
        """``simNominal``: closed-loop traces of the expert from ``states``.

        A trace whose NMPC solve fails keeps its steps before the failure (each of those is
        a solved, valid expert action); the failures are counted in the report.
        """
        traces = rollout(
            self.expert,
            states,
            previous_actions=previous_actions,
            batched=False,
            n_jobs=self.config.n_jobs,
            progress=self.config.progress,
            env_kwargs={"dynamics": self.config.dynamics},
            catch=(ExpertFailure,),
        )
        self._expert_solves += sum(t.steps for t in traces)
        self._expert_failures += sum(t.failure is not None for t in traces)
        for start, trace in zip(states, traces, strict=True):
            if trace.failure is not None and trace.steps == 0:
                x0 = np.array2string(np.asarray(start), precision=4)
                print(f"the expert gave no action from x0 = {x0}: {trace.failure}", file=sys.stderr)
        self._visit(traces)
        return traces

    def grid_filter(self, data: Dataset) -> Dataset:
        """``gridFilter``: one sample per state-space cell, the first in order."""
        return data.subset(self.grid.grid_filter(data.states))

    def cover(self, data: Dataset) -> np.ndarray:
        """``Cover(D)``: the cells that hold data."""
        return self.grid.cover(data.states)

    def to_dataset(self, traces: Sequence[Trajectory]) -> Dataset:
        """The (observation, expert action) pairs of nominal traces, with fresh trace ids."""
        first = self.dataset.next_traj_id
        return Dataset(
            obs=np.concatenate([t.observations for t in traces]),
            actions=np.concatenate([t.actions for t in traces]),
            traj_id=np.concatenate([np.full(t.steps, first + i) for i, t in enumerate(traces)]),
            time=np.concatenate([np.arange(t.steps) * TS for t in traces]),
        )

    def falsify(self) -> list[Trajectory]:
        """``falsify(N)``: counter-example traces of the current network, worst first."""
        result = falsify(
            self.policy,
            self.problem.x0,
            self.problem.spec,
            budget=self.config.budget,
            method=self.config.method,
            seed=self.config.seed + self.iteration,
            env_kwargs={"dynamics": self.config.dynamics},
            progress=self.config.progress,
        )
        self._falsified = result
        self.starts = np.concatenate([self.starts, result.starts])
        return result.counter_examples

    def validate(self) -> list[Trajectory]:
        """Counter-examples among ``validation`` i.i.d. uniform starts of X0, worst first.

        Drawn from a stream of their own, (seed, k, VALIDATION_STREAM), so that they are
        neither the falsifier's nor the certificate's starts.
        """
        rng = np.random.default_rng((self.config.seed, self.iteration, VALIDATION_STREAM))
        self._validated = validate(
            self.policy,
            self.problem.x0,
            self.problem.spec,
            self.config.validation,
            rng,
            env_kwargs={"dynamics": self.config.dynamics},
        )
        return self._validated.counter_examples

    def counter_examples(self) -> list[Trajectory]:
        """``falsify(N)``, then, if it finds nothing, the validation's uniform starts."""
        cex = self.falsify()
        if not cex and self.config.validation:
            cex = self.validate()
        return cex

    def certify(self) -> Certificate:
        """The final policy's certificate on the held-out starts; its rho kept for the report."""
        certificate, judgement = certify(
            self.policy,
            self.problem.x0,
            self.problem.spec,
            self.config.certificate,
            confidence=self.config.confidence,
            env_kwargs={"dynamics": self.config.dynamics},
        )
        with atomic_write(self.dir / CERTIFICATE_RHO) as fh:
            np.savez(fh, robustness=judgement.robustness)
        self.certificate = certificate
        self.save()
        return certificate

    def train(self, data: Dataset) -> BasePolicy:
        """``Train(D)``: fit the network to D by RMSE (validation split, early stopping).

        With ``warm_start`` (the default) the previous network goes on training on the
        aggregated data, as DAgger implementations usually do; a fresh network each iteration
        relearnt the whole map and often broke somewhere new (min rho -30 after -2.7 one
        iteration before), a warm one keeps what it got right.
        """
        torch.manual_seed(self.config.seed + self.iteration)
        warm = self.config.warm_start and self.policy is not None
        policy = (
            copy.deepcopy(self.policy)
            if warm
            else make_policy(self.config.policy, self.observation_space, self.action_space)
        )
        self._fit = fit_policy(
            policy, data, epochs=self.config.epochs, batch_size=self.config.batch_size,
            lr=self.config.lr, patience=self.config.patience, seed=self.config.seed,
            progress=self.config.progress, prepare=not warm,
        )  # fmt: skip
        return policy

    def _visit(self, traces: Sequence[Trajectory]) -> None:
        states = np.concatenate([t.states for t in traces])
        self.visited = np.union1d(self.visited, self.grid.cover(states))

    # -- checkpointing ----------------------------------------------------------------

    def save(self) -> None:
        """Write dataset, policy, report and checkpoint, each atomically; checkpoint last."""
        self.dataset.save(self.dir / "dataset.npz")
        if self.policy is not None:
            save_policy(self.policy, self.dir / "policy.pt")
        _write_json(
            self.dir / "report.json",
            {
                "config": dataclasses.asdict(self.config),
                "iterations": [dataclasses.asdict(r) for r in self.history],
                "certificate": self.certificate.to_dict() if self.certificate else None,
            },
        )
        with atomic_write(self.dir / "state.npz") as fh:
            np.savez(fh, starts=self.starts, visited=self.visited)
        _write_json(
            self.dir / "checkpoint.json",
            {
                "iteration": self.iteration,
                "status": self.history[-1].status if self.history else None,
            },
        )

    @classmethod
    def resume(cls, directory: Path, overrides: dict[str, Any]) -> Run:
        """Reload a run from its last checkpoint; ``overrides`` (e.g. k_max) replace settings."""
        report = json.loads((directory / "report.json").read_text())
        run = cls(Config(**{**report["config"], **overrides}), directory)
        checkpoint = json.loads((directory / "checkpoint.json").read_text())
        run.iteration = checkpoint["iteration"]
        run.history = [IterationReport(**r) for r in report["iterations"]]
        for row in run.history:  # SB3's CSV logger starts a new file: write the rows back
            run._log(row)
        run.dataset = Dataset.load(directory / "dataset.npz")
        if (directory / "policy.pt").exists():
            run.policy = load_policy(directory / "policy.pt")
        with np.load(directory / "state.npz") as state:
            run.starts, run.visited = state["starts"], state["visited"]
        if report.get("certificate"):
            run.certificate = Certificate(**report["certificate"])
        return run

    def judge(self) -> tuple[float, dict[str, Any]]:
        """sigma(expert, N_k) and N_k's Pareto front, from the expert's judging starts.

        The expert's traces and front are computed once per run (cached in the run dir).
        """
        if self._reference is None:
            self._reference = expert_reference(
                self.dir, self.problem, self.config, n_jobs=self.config.n_jobs
            )
        front = learner_front(
            self.policy, self._reference.starts, self.problem.spec, self.config.dynamics
        )
        return similarity_from_fronts(self._reference.front, front), front.to_dict()

    def _log(self, report: IterationReport) -> None:
        """One row of SB3's logger (progress.csv, tensorboard) for an iteration."""
        for key, value in dataclasses.asdict(report).items():
            if isinstance(value, int | float):
                self.logger.record(f"cegil/{key}", value)
        self.logger.dump(step=report.iteration)

    def record(self, status: str, started: float, trained: bool) -> IterationReport:
        """Append this iteration's figures to the report, the logger and stdout."""
        sigma, front = self.judge() if trained else (None, None)
        falsified, validated = self._falsified, self._validated
        report = IterationReport(
            iteration=self.iteration,
            status=status,
            dataset_size=len(self.dataset),
            train_rmse=self._fit.train_rmse if trained else None,
            val_rmse=self._fit.val_rmse if trained else None,
            simulations=falsified.simulations if falsified else 0,
            counter_examples=len(falsified.counter_examples) if falsified else 0,
            min_robustness=falsified.min_robustness if falsified else None,
            coverage_x0=coverage(self.problem.x0, self.config.fine_eps, self.starts),
            visited_cells=len(self.visited),
            expert_solves=self._expert_solves,
            expert_failures=self._expert_failures,
            wall_time=time.perf_counter() - started,
            sigma=sigma,
            front=front,
            validation_samples=len(validated.starts) if validated else 0,
            validation_violations=validated.violations if validated else None,
        )
        self.history.append(report)
        self.certificate = None  # it was for the previous network
        self._log(report)
        print(report.summary(), flush=True)
        self._expert_solves, self._expert_failures = 0, 0
        self._falsified, self._validated = None, None
        return report


# -- Algorithms 1-3 -----------------------------------------------------------------------


def get_new_data(run: Run) -> tuple[Dataset, str]:
    """Algorithm 2, ``getNewData(D, N)``."""
    if len(run.dataset) == 0:  # sample traces from the initial set
        init_samples = get_init_samples(run.problem.x0, run.config.eps)
        run.starts = np.concatenate([run.starts, init_samples])
        init_traces = run.sim_nominal(init_samples)
        return run.grid_filter(run.to_dataset(init_traces)), NEW_DATA
    cex_traces = run.counter_examples()  # search for counter-examples (then validate)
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
    samples = _departure_order(run.grid, cex_traces, covered)
    neigh = run.grid.grid_filter(samples[:, :6], covered)  # gridFilter(CexTraces) \ Cover(D)
    if len(neigh) == 0:
        return data, NO_NEW_DATA
    neigh = neigh[run.grid.select_neigh(samples[neigh, :6], covered, run.config.neigh_budget)]
    fixed_traces = run.sim_nominal(samples[neigh, :6], samples[neigh, 6:])
    merged = Dataset.concat(data, run.to_dataset(fixed_traces))  # D first: it keeps its cells
    new_data = run.grid_filter(merged)
    # The paper reports new data here even if every fixed sample fell in a covered cell; then
    # D_new = D and the loop stops, so say what happened.
    return (new_data, NEW_DATA) if len(new_data) > len(data) else (data, NO_NEW_DATA)


def _departure_order(
    grid: StateGrid, traces: Sequence[Trajectory], covered: np.ndarray
) -> np.ndarray:
    """The traces' observations, ordered by their rank among the trace's uncovered states.

    Rank 0 is where a trace first leaves Cover(D), rank 1 the next uncovered state, and so on;
    ties go to the worse trace. A trace that drifts off after following the data for seconds
    thus gets its budget at the drift, not at its (covered or far) start or end.
    """
    obs = np.concatenate([t.observations for t in traces])
    trace = np.concatenate([np.full(t.steps, i) for i, t in enumerate(traces)])
    uncovered = ~np.isin(grid.keys(obs[:, :6]), covered)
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
        run.record(status, started, trained=changed)
        run.save()
    if status == NEW_DATA and run.config.validation:
        status = check_last_network(run)
    return status  # the loop ends when D_k = D_{k-1}, i.e. the status is no longer NEW_DATA


def check_last_network(run: Run) -> str:
    """At k_max, falsify and validate N_{k_max}, which the loop trained but never checked.

    If both find nothing, iteration k_max + 1 is recorded as the loop would have recorded it,
    "No counter-example found."; otherwise nothing is recorded (no expert time is spent on
    data that no network would be trained on) and the status stays "New data available",
    so that ``--resume DIR --k-max K`` goes on from iteration k_max + 1 as usual.
    """
    run.iteration += 1
    started = time.perf_counter()
    cex = run.counter_examples()
    if not cex:
        run.record(NO_COUNTER_EXAMPLE, started, trained=False)
        run.save()
        return NO_COUNTER_EXAMPLE
    found = run._validated.violations if run._validated else len(cex)
    source = "validation starts" if run._validated else "falsification"
    print(f"k_max reached; the last network still fails: {found} counter-examples ({source})")
    run.iteration -= 1
    run._falsified, run._validated = None, None
    return NEW_DATA


class _Mixture:
    """DAgger's pi_k: the expert's action with probability beta, else the learner's."""

    def __init__(self, expert: FlyingRobotMPC, learner: BasePolicy, beta: float, seed: int):
        self.expert, self.learner, self.beta = expert, learner, beta
        self.rng = np.random.default_rng(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        if self.rng.uniform() < self.beta:
            return self.expert.predict(obs, episode_start=episode_start)
        return self.learner.predict(obs, deterministic=True)


def label_with_expert(run: Run, traces: Sequence[Trajectory]) -> Dataset:
    """DAgger's labelling: the expert's action at every observation the traces visited."""
    from joblib import Parallel, delayed

    obs = [t.observations for t in traces]
    labels = Parallel(n_jobs=run.config.n_jobs)(
        delayed(_expert_actions)(run.expert, o) for o in obs
    )
    run._expert_solves += sum(len(o) for o in obs)
    relabelled = [
        Trajectory(t.times, t.states, t.observations, a, t.terminated)
        for t, a in zip(traces, labels, strict=True)
    ]
    return run.to_dataset(relabelled)


def _expert_actions(expert: FlyingRobotMPC, observations: np.ndarray) -> np.ndarray:
    return np.array([expert.predict(o)[0] for o in observations], dtype=np.float64)


def dagger(run: Run) -> str:
    """Classic DAgger (Ross et al., 2011) on the same machinery, the baseline for CEGIL.

    Iteration 1 is CEGIL's: expert traces from the epsilon-net of X0 (behaviour cloning).
    Iteration k > 1 rolls out pi_k = beta^(k-1) expert + (1 - beta^(k-1)) learner from
    ``dagger_rollouts`` uniform starts in X0, labels every visited observation with the
    expert, aggregates everything (no grid filter) and retrains. Each iteration then runs the
    same falsification as CEGIL, only to report a status and stop on success.
    """
    status = run.history[-1].status if run.history else NEW_DATA
    rng = np.random.default_rng(run.config.seed)
    while status == NEW_DATA and run.iteration < run.config.k_max:
        run.iteration += 1
        started = time.perf_counter()
        if len(run.dataset) == 0:
            starts = get_init_samples(run.problem.x0, run.config.eps)
            run.starts = np.concatenate([run.starts, starts])
            run.dataset = run.to_dataset(run.sim_nominal(starts))
        else:
            beta = run.config.dagger_beta ** (run.iteration - 1)
            starts = rng.uniform(
                run.problem.x0.low, run.problem.x0.high, (run.config.dagger_rollouts, 6)
            )
            run.starts = np.concatenate([run.starts, starts])
            mixture = _Mixture(run.expert, run.policy, beta, run.config.seed + run.iteration)
            traces = rollout(
                mixture, starts, batched=False, env_kwargs={"dynamics": run.config.dynamics}
            )
            run._visit(traces)
            run.dataset = Dataset.concat(run.dataset, label_with_expert(run, traces))
        run.policy = run.train(run.dataset)
        status = NEW_DATA if run.counter_examples() else NO_COUNTER_EXAMPLE
        run.record(status, started, trained=True)
        run.save()
    return status


# -- command line ---------------------------------------------------------------------------


def _tensorboard() -> list[str]:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return []
    return ["tensorboard"]


def _write_json(path: Path, payload: Any) -> None:
    with atomic_write(path) as fh:
        fh.write(json.dumps(payload, indent=2).encode())


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m trainers.cegil_dagger",
        description="Counter-example guided imitation learning of the NMPC expert (Dang et al.).",
        epilog="Exit codes: 0 no counter-example found; 3 counter-examples add no new data; "
        "4 k_max reached with new data; 2 bad arguments; 130 interrupted (use --resume).",
    )
    parser.add_argument("--config", type=Path, help="TOML file of settings (flags override it)")
    parser.add_argument("--resume", type=Path, metavar="DIR", help="continue the run in DIR")
    for f in dataclasses.fields(Config):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            parser.add_argument(
                flag,
                action=argparse.BooleanOptionalAction,
                default=argparse.SUPPRESS,
                help=f.metadata["help"],
            )
        else:
            kind = {"int": int, "float": float}.get(str(f.type), str)
            parser.add_argument(
                flag,
                type=kind,
                default=argparse.SUPPRESS,
                help=f"{f.metadata['help']} (default: {f.default})",
            )
    return parser


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    """Settings from ``--config`` then from flags; unknown TOML keys are an error."""
    settings: dict[str, Any] = {}
    if args.config is not None:
        settings = tomllib.loads(args.config.read_text())
        known = {f.name for f in dataclasses.fields(Config)}
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ValueError(f"{args.config}: unknown settings {unknown}; known: {sorted(known)}")
    flags = {k: v for k, v in vars(args).items() if k not in ("config", "resume")}
    return {**settings, **flags}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the trainer; returns the exit code (see the module docstring)."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        settings = _settings(args)
        if args.resume is not None:
            run = Run.resume(args.resume, settings)
        else:
            config = Config(**settings)
            name = f"{config.env_id}__{config.algorithm}__{config.seed}__{int(time.time())}"
            directory = Path(config.output_dir) / name
            directory.mkdir(parents=True, exist_ok=False)
            run = Run(config, directory)
    except (ValueError, OSError, tomllib.TOMLDecodeError) as e:
        parser.error(str(e))
    print(f"run directory: {run.dir}", flush=True)
    started = time.perf_counter()
    try:
        status = (cegil if run.config.algorithm == "cegil" else dagger)(run)
        certificate = run.certificate
        if certificate is None and run.config.certificate and run.policy is not None:
            certificate = run.certify()
    except KeyboardInterrupt:
        print(
            f"\ninterrupted; the last finished iteration is saved: --resume {run.dir}",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    elapsed = time.perf_counter() - started
    report(run.dir, n_jobs=run.config.n_jobs)
    print(
        f"{status} ({run.iteration} iterations, {elapsed:.0f} s; policy: "
        f"{run.dir / 'policy.pt'}; report: {run.dir / 'report.md'})",
        flush=True,
    )
    if certificate is not None:
        print(f"certificate: {certificate.summary()}", flush=True)
    return EXIT_CODES[status]


if __name__ == "__main__":
    sys.exit(main())
