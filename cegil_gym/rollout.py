"""Closed-loop simulation of any policy with ``predict`` on a problem's plant.

Two paths produce the same :class:`Trajectory` objects:

* :func:`rollout` with ``RolloutOptions(batched=True)`` (the default): one ``predict`` call
  per control step on the whole batch (B, n + m), the plants stepped together by the vector
  env; for policies that take batches cheaply (the network);
* ``batched=False``: one episode at a time through the single env, so that a stateful solver
  keeps its warm start along the trajectory (the expert); an ``executor`` other than
  :data:`~cegil_gym.executors.IN_PROCESS` spreads the episodes over its worker processes
  (joblib's, a Dask cluster's: :mod:`cegil_gym.executors`).

What to simulate is one :class:`RolloutOptions`, where one :class:`~cegil_gym.executors.Executor`::

    traces = rollout(expert, problem, starts, RolloutOptions(batched=False, robustness=True),
                     executor=JoblibExecutor(2))
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from cegil_gym.executors import IN_PROCESS, Executor, InProcess
from cegil_gym.problems import Problem, check_points
from cegil_gym.stl import robustness, violated
from cegil_gym.stl.mining import trace_signals


class Policy(Protocol):
    """Anything with stable-baselines3's ``predict`` signature."""

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]: ...


@dataclass(frozen=True)
class Trajectory:
    """One closed-loop episode.

    :param times: the trace's sample times (T,), every ``problem.dt`` from 0 (T = 1 +
        substeps * steps).
    :param states: plant states at those times (T, n).
    :param observations: the observation before each action, (steps, n + m); the policy's
        input.
    :param actions: the actions taken, as applied (after clipping), (steps, m).
    :param terminated: True if the state left the state box (the episode ended early).
    :param robustness: rho of the requirement at t = 0 on the substep trace, if computed.
    :param failure: why the policy stopped the episode early (an exception caught by
        :func:`rollout`'s ``catch``), else None; the steps before it are kept.
    """

    times: np.ndarray
    states: np.ndarray
    observations: np.ndarray
    actions: np.ndarray
    terminated: bool = False
    robustness: float | None = None
    failure: str | None = None

    @property
    def steps(self) -> int:
        """Number of control steps."""
        return len(self.actions)

    @property
    def initial_state(self) -> np.ndarray:
        """x(0), shape (n,)."""
        return self.states[0]


@dataclass(frozen=True)
class Settle:
    """When an episode of the unbatched path may end early: once the plant holds still.

    The episode ends after the action at control step k when the states of the observations
    at steps k - ``steps``, ..., k all lie within ``width`` of each other in every coordinate.
    With ``width`` the side of a state-grid cell (:class:`trainers.grid.StateGrid`), a
    stabilised plant's remaining states fall in the cells it has just visited, whose samples
    gridFilter drops; the CEGIL trainer's ``simNominal`` ends its expert traces so.

    :param width: per-coordinate width, shape (n,).
    :param steps: control steps the state must hold still over, >= 1.
    """

    width: np.ndarray
    steps: int

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"Settle.steps must be >= 1, got {self.steps}")

    def __call__(self, states: Sequence[np.ndarray]) -> bool:
        """Whether the last ``steps + 1`` of ``states`` (each (n,)) have settled."""
        if len(states) <= self.steps:
            return False
        window = np.asarray(states[-self.steps - 1 :])
        return bool((np.ptp(window, axis=0) < self.width).all())


@dataclass(frozen=True)
class RolloutOptions:
    """How :func:`rollout` simulates its episodes.

    :param steps: control steps per episode (None: the env's ``max_episode_steps``).
    :param batched: one ``predict`` on the whole batch per step (vector env), else one
        episode at a time (single env, warm starts kept along each episode). An env
        registered without a ``vector_entry_point`` is always run one episode at a time.
    :param robustness: set each trajectory's ``robustness`` to rho(Phi(params)) at t = 0.
    :param params: the valuation (None: the spec's p_bar).
    :param progress: show a progress bar (unbatched path).
    :param catch: exceptions of ``predict`` that end an episode early instead of the whole
        rollout (unbatched path), e.g. the expert's ``ExpertFailure``; the trajectory keeps
        the steps before and says why in ``failure``.
    :param settle: end an episode of the unbatched path early once it has settled (see
        :class:`Settle`); such a trajectory is shorter than ``steps`` without ``terminated``.
    """

    steps: int | None = None
    batched: bool = True
    robustness: bool = False
    params: Mapping[str, float] | None = None
    progress: bool = False
    catch: tuple[type[Exception], ...] = ()
    settle: Settle | None = None


def _episode_single(
    policy: Policy,
    problem: Problem,
    env: gym.Env,
    state: np.ndarray,
    prev: np.ndarray,
    options: RolloutOptions,
) -> Trajectory:
    obs, info = env.reset(options={"initial_state": state, "previous_action": prev})
    observations, actions, substates = [], [], [info["substates"]]
    plant_states = []
    terminated, failure = False, None
    episode_start = np.array([True])
    settle = options.settle
    for _ in range(options.steps):
        try:
            action, _ = policy.predict(obs, episode_start=episode_start, deterministic=True)
        except options.catch as e:
            failure = f"{type(e).__name__}: {e}"
            break
        episode_start = np.array([False])
        observations.append(obs)
        plant_states.append(problem.split(obs)[0])
        obs, _, terminated, truncated, info = env.step(action)
        actions.append(problem.split(obs)[1])  # the action as applied, after clipping
        substates.append(info["substates"])
        if terminated or truncated or (settle is not None and settle(plant_states)):
            break
    return _trajectory(
        problem,
        np.array(observations).reshape(-1, len(obs)),
        np.array(actions).reshape(-1, len(prev)),
        np.concatenate(substates),
        terminated,
        failure,
    )


def _trajectory(
    problem: Problem,
    observations: np.ndarray,
    actions: np.ndarray,
    states: np.ndarray,
    terminated: bool,
    failure: str | None = None,
) -> Trajectory:
    times = np.arange(len(states)) * problem.dt
    return Trajectory(times, states, observations, actions, bool(terminated), failure=failure)


def _episodes_single(
    policy: Policy,
    problem: Problem,
    states: np.ndarray,
    prevs: np.ndarray,
    options: RolloutOptions,
) -> list[Trajectory]:
    """The unbatched path's episodes, one after another in one env (``options.steps`` set)."""
    env = gym.make(problem.env_id, max_episode_steps=options.steps, **problem.env_kwargs)
    rows = zip(states, prevs, strict=True)
    if options.progress:
        from tqdm.auto import tqdm

        rows = tqdm(rows, total=len(states), desc="nominal traces", unit="trace")
    return [_episode_single(policy, problem, env, s, p, options) for s, p in rows]


def has_vector_env(problem: Problem) -> bool:
    """Whether the problem's env is registered with a vectorised twin (``vector_entry_point``)."""
    return gym.spec(problem.env_id).vector_entry_point is not None


def _episodes_batched(
    policy: Policy, problem: Problem, states: np.ndarray, prevs: np.ndarray, steps: int
) -> list[Trajectory]:
    n, dim = len(states), problem.state_dim
    envs = gym.make_vec(
        problem.env_id,
        num_envs=n,
        vectorization_mode="vector_entry_point",
        max_episode_steps=steps,
        autoreset_mode=AutoresetMode.DISABLED,
        **problem.env_kwargs,
    )
    obs, info = envs.reset(options={"initial_state": states, "previous_action": prevs})
    observations = np.empty((steps, n, obs.shape[1]))
    actions = np.empty((steps, *prevs.shape))
    substates: np.ndarray | None = None
    # An env that terminates keeps being stepped (autoreset off); its data is cut there.
    ended_at = np.full(n, steps)
    for k in range(steps):
        action, _ = policy.predict(obs, deterministic=True)
        observations[k] = obs
        obs, _, terminated, _, info = envs.step(action)
        actions[k] = problem.split(obs)[1]  # the action as applied, after clipping
        if substates is None:
            substates = np.empty((steps, *info["substates"].shape))
        substates[k] = info["substates"]
        ended_at[(ended_at == steps) & terminated] = k + 1
        if (ended_at < steps).all():
            break
    envs.close()
    out = []
    for i in range(n):
        m = ended_at[i]
        trace = np.concatenate([states[i][None], substates[:m, i].reshape(-1, dim)])
        out.append(_trajectory(problem, observations[:m, i], actions[:m, i], trace, m < steps))
    return out


def rollout(
    policy: Policy,
    problem: Problem,
    initial_states: Sequence[np.ndarray] | np.ndarray,
    options: RolloutOptions = RolloutOptions(),  # frozen: one default for every call is safe
    *,
    previous_actions: np.ndarray | None = None,
    executor: Executor = IN_PROCESS,
) -> list[Trajectory]:
    """Simulate ``policy`` in closed loop on ``problem``'s plant from each initial state.

    :param policy: any object with SB3's ``predict``.
    :param problem: the plant (env id and kwargs, trace sample period, state dimension).
    :param initial_states: (N, n) states inside the env's state box.
    :param options: how to simulate (:class:`RolloutOptions`).
    :param previous_actions: (N, m) u_{-1} in the env's action units (default 0).
    :param executor: where the unbatched path's episodes run, in chunks (the batched path
        runs here: one vectorised call per step needs no workers).
    :raises ValueError: bad shapes, or ``settle`` with ``robustness`` or ``batched``: rho of a
        shortened trace is not the episode's.
    """
    vectorised = options.batched and has_vector_env(problem)
    if options.settle is not None and (options.robustness or vectorised):
        raise ValueError("settle ends episodes early: it needs batched=False, robustness=False")
    states = check_points(np.atleast_2d(initial_states), problem.state_dim, "initial_states")
    if options.steps is None:
        options = dataclasses.replace(options, steps=problem.episode_steps)
    prevs = (
        np.zeros((len(states), problem.action_dim))
        if previous_actions is None
        else np.atleast_2d(np.asarray(previous_actions, dtype=np.float64))
    )
    if prevs.shape != (len(states), problem.action_dim):
        raise ValueError(
            f"previous_actions must have shape ({len(states)}, {problem.action_dim}), "
            f"got {prevs.shape}"
        )
    if len(states) == 0:
        return []
    if vectorised:
        trajectories = _episodes_batched(policy, problem, states, prevs, options.steps)
    elif isinstance(executor, InProcess):  # one bar tick per trace, no chunks to pickle
        trajectories = _episodes_single(policy, problem, states, prevs, options)
    else:
        trajectories = _parallel(policy, problem, states, prevs, options, executor)
    if options.robustness:
        return with_robustness(trajectories, problem, options.params)
    return trajectories


def _parallel(
    policy: Policy,
    problem: Problem,
    states: np.ndarray,
    prevs: np.ndarray,
    options: RolloutOptions,
    executor: Executor,
) -> list[Trajectory]:
    """The unbatched path on an executor's worker processes, chunk by chunk, in order.

    Each trace depends only on its start and previous action, so the chunks give the serial
    path's traces whatever the chunking, the worker, or a re-run after a worker died.
    """
    tasks = min(math.ceil(len(states) / executor.task_size), 4 * executor.workers)
    chunks = np.array_split(np.arange(len(states)), tasks)
    quiet = dataclasses.replace(options, progress=False)  # the bar counts chunks, here
    results = executor.map(
        _episodes_single, [(policy, problem, states[c], prevs[c], quiet) for c in chunks]
    )
    if options.progress:
        from tqdm.auto import tqdm

        results = tqdm(results, total=len(chunks), desc="nominal traces", unit="chunk")
    return [t for chunk in results for t in chunk]


def label(
    policy: Policy, observations: np.ndarray, action_dim: int, catch: tuple[type[Exception], ...]
) -> tuple[np.ndarray, np.ndarray]:
    """The policy's action at each observation (0 where ``predict`` raised one of ``catch``),
    and which got one: DAgger's expert labels, one task of an executor.

    The first observation starts an episode (a stateful expert drops its warm start), so a
    task's labels are the same in this process, in a worker that unpickled the expert, or
    run again after a worker died.

    Here and not in ``trainers.dagger``, whose import loads torch and stable-baselines3: a
    worker that unpickles this function loads only the expert's modules (loky restarted
    workers that grew by 300 MB, with a warning in the log).
    """
    actions = np.zeros((len(observations), action_dim))
    solved = np.ones(len(observations), dtype=bool)
    for i, o in enumerate(observations):
        try:
            actions[i] = policy.predict(o, episode_start=np.array([i == 0]))[0]
        except catch:
            solved[i] = False
    return actions, solved


def judged_states(trajectory: Trajectory, problem: Problem) -> np.ndarray:
    """The trajectory's states, and after an episode that left the state box
    (``terminated``), NaN up to the episode's end: the trace on which no formula can hold
    because the plant left its box early.

    On a trace cut at 1 s, ``always[5, 5] (...)`` has no sample in its window and holds
    vacuously (+inf); with the NaN tail every formula that looks past the exit is NaN there,
    a violation (:func:`cegil_gym.stl.violated`), and one that looks only before it keeps its
    value.

    :return: (T, n); T the episode's ``1 + episode_steps * substeps`` if it terminated.
    """
    if not trajectory.terminated:
        return trajectory.states
    length = 1 + problem.episode_steps * problem.substeps
    tail = np.full((max(0, length - len(trajectory.states)), problem.state_dim), np.nan)
    return np.concatenate([trajectory.states, tail])


def with_robustness(
    trajectories: Sequence[Trajectory],
    problem: Problem,
    params: Mapping[str, float] | None = None,
) -> list[Trajectory]:
    """Copies of ``trajectories`` with ``robustness`` set, all traces in one batched call.

    An episode that left the state box keeps its cut trace's rho where that already
    violates (how far it did, for the searches to rank), and takes that of
    :func:`judged_states` where the cut trace would satisfy: the plant's exit is never a
    pass. (The flying robot leaves its box at a coordinate past 20, so ||x|| > 20 >= s_ov:
    its cut traces violate at every valuation already, and its runs stay the same.)
    """
    rho = trace_robustness([t.states for t in trajectories], problem, params)
    vacuous = [i for i, t in enumerate(trajectories) if t.terminated and not violated(rho[i])]
    if vacuous:
        padded = [judged_states(trajectories[i], problem) for i in vacuous]
        rho[vacuous] = trace_robustness(padded, problem, params)
    return [
        dataclasses.replace(t, robustness=float(r)) for t, r in zip(trajectories, rho, strict=True)
    ]


def trace_robustness(
    state_traces: Sequence[np.ndarray], problem: Problem, params: Mapping[str, Any] | None = None
) -> np.ndarray:
    """rho at t = 0 of each state trace (T_i, n), sampled every ``problem.dt``; traces may
    differ in length.

    With ``params`` holding arrays of K valuations the result is (K, N), else (N,).
    """
    spec = problem.spec
    signals = trace_signals(spec, state_traces)
    valuation = {**spec.default, **(params or {})}
    return np.asarray(robustness(spec.formula, signals, problem.dt, valuation))
