"""Monitors that judge each episode against an STL requirement, at substep resolution.

:class:`STLMonitor` wraps one env, :class:`VectorSTLMonitor` a vector env (the NumPy twin of
``gym.make_vec(..., vectorization_mode="vector_entry_point")``); both judge a trace with the
same requirement code (:class:`_Requirement`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from cegil_gym.errors import ConfigurationError
from cegil_gym.problems import Problem, make_problem
from cegil_gym.specs import PSTLSpec
from cegil_gym.stl import robustness, violated

REWARDS = ("env", "robustness")


class _Requirement:
    """What both monitors judge a trace with: the requirement, its valuation, its signals and
    the trace period. Kept as attributes (``problem``, ``requirement``, ``params``,
    ``signal_fn``, ``dt``) so that the two monitors cannot judge differently."""

    problem: Problem
    requirement: PSTLSpec
    params: dict[str, float]
    signal_fn: Callable[[np.ndarray], dict[str, np.ndarray]]
    dt: float

    def _set_requirement(
        self,
        env_spec: EnvSpec | None,
        problem: Problem | None,
        spec: PSTLSpec | None,
        params: Mapping[str, float] | None,
        signals: Callable[[np.ndarray], dict[str, np.ndarray]] | None,
    ) -> None:
        """Resolve the monitor's arguments; the problem defaults to the env id's."""
        if problem is None:
            if env_spec is None:
                raise ConfigurationError(
                    f"{type(self).__name__} needs a problem= for an env made without gym.make"
                )
            problem = make_problem(env_spec.id)
        self.problem = problem
        self.requirement = spec or problem.spec
        self.params = {**self.requirement.default, **(params or {})}
        self.signal_fn = signals or self.requirement.signals
        self.dt = problem.dt

    def judge(self, trace: np.ndarray) -> float:
        """rho at t = 0 of a state trace (T, n) sampled every ``dt`` from t = 0."""
        signals = self.signal_fn(trace)
        return float(robustness(self.requirement.formula, signals, self.dt, self.params))

    def _trace(self, substates: list[np.ndarray]) -> np.ndarray:
        """The recorded blocks of states as one trace (T, n); (0, n) before any reset."""
        return np.concatenate(substates) if substates else np.zeros((0, self.problem.state_dim))


class STLMonitor(_Requirement, gym.Wrapper):
    """Records the monitored signals of an episode and puts its robustness in the last ``info``.

    The trace is built from the env's ``info["substates"]`` (the initial state at reset, the
    RK4 substates at each step), so the requirement is judged every ``problem.dt`` (0.05 s for
    the flying robot), not only at the control period. When the episode ends (terminated or
    truncated), that step's ``info`` gains ``info["stl"] = {"robustness": rho, "violated":
    rho < 0}`` with rho the discrete-time robustness at t = 0 (:mod:`cegil_gym.stl`).

    Under a vector env use :class:`VectorSTLMonitor`, or wrap each copy (the sync form):
    ``gym.make_vec("FlyingRobot-v0", 8, vectorization_mode="sync", wrappers=[STLMonitor])``;
    ``info["stl"]`` then holds per-env arrays with the usual ``_stl`` mask.

    :param env: an env whose ``info`` carries ``substates`` (every registered problem's does).
    :param problem: the requirement and trace period (default: the problem registered under
        the env's id, e.g. ``FlyingRobot-v0``); kept as ``problem``.
    :param spec: another requirement for the same plant, kept as ``requirement`` (``spec`` is
        the env spec, as on every wrapper); default the problem's.
    :param params: its valuation (default: the spec's p_bar).
    :param signals: states (T, n) -> named signals (default: the spec's).
    :param reward: ``"env"`` keeps the env's reward; ``"robustness"`` gives 0 at every step
        and rho at the last one, a sparse terminal reward for fine-tuning against the spec.
    """

    def __init__(
        self,
        env: gym.Env,
        problem: Problem | None = None,
        spec: PSTLSpec | None = None,
        params: Mapping[str, float] | None = None,
        signals: Callable[[np.ndarray], dict[str, np.ndarray]] | None = None,
        reward: str = "env",
    ):
        super().__init__(env)
        if reward not in REWARDS:
            raise ConfigurationError(f"reward must be one of {REWARDS}, got {reward!r}")
        self._set_requirement(env.spec, problem, spec, params, signals)
        self.reward_mode = reward
        self._substates: list[np.ndarray] = []

    @property
    def trace(self) -> np.ndarray:
        """The states recorded since the last reset, (T, n), every ``dt`` from t = 0."""
        return self._trace(self._substates)

    @property
    def signals(self) -> dict[str, np.ndarray]:
        """The monitored signals of :attr:`trace`, name -> (T,)."""
        return self.signal_fn(self.trace)

    def robustness(self) -> float:
        """rho at t = 0 of the trace recorded so far."""
        return self.judge(self.trace)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._substates = [np.asarray(info["substates"], dtype=np.float64)]
        return obs, info

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._substates.append(np.asarray(info["substates"], dtype=np.float64))
        if self.reward_mode == "robustness":
            reward = 0.0
        if terminated or truncated:
            rho = self.robustness()
            info = {**info, "stl": {"robustness": rho, "violated": violated(rho)}}
            if self.reward_mode == "robustness":
                reward = rho
        return obs, reward, terminated, truncated, info


class VectorSTLMonitor(_Requirement, VectorWrapper):
    """:class:`STLMonitor` for a vector env: each copy's trace, and its verdict when it ends.

    ``VectorSTLMonitor(gym.make_vec("FlyingRobot-v0", 1024,
    vectorization_mode="vector_entry_point"))``. Each copy's trace is built from the rows of
    ``info["substates"]``; at a step where copies end an episode (terminated or truncated),
    ``info`` gains what the sync form (``wrappers=[STLMonitor]``) gives, in Gymnasium's
    vector-info convention: ``info["stl"] = {"robustness": (N,), "violated": (N,)}`` with
    ``_robustness`` and ``_violated`` masks, and the ``info["_stl"]`` mask of the copies that
    ended (the other rows are 0 and False).

    Autoreset: under ``NEXT_STEP`` (the default) a copy's next step is its reset, whose
    observation starts the new trace (its ``substates`` row is masked out); under
    ``DISABLED`` a copy that ended records nothing until ``reset`` (``options={"reset_mask":
    ...}`` restarts only the masked copies). ``SAME_STEP`` is refused: there the ending step's
    substates would be those of the next episode's reset.

    :param env: a vector env whose ``info`` carries ``substates`` (N, k, n) and whose
        observation starts with the state (every registered problem's does).
    :param problem: as :class:`STLMonitor`'s (default: the problem of the env's id).
    :param spec: as :class:`STLMonitor`'s.
    :param params: as :class:`STLMonitor`'s.
    :param signals: as :class:`STLMonitor`'s.
    """

    def __init__(
        self,
        env: VectorEnv,
        problem: Problem | None = None,
        spec: PSTLSpec | None = None,
        params: Mapping[str, float] | None = None,
        signals: Callable[[np.ndarray], dict[str, np.ndarray]] | None = None,
    ):
        super().__init__(env)
        self.autoreset_mode = AutoresetMode(
            env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        )
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            raise ConfigurationError(
                "VectorSTLMonitor needs autoreset NEXT_STEP or DISABLED, got SAME_STEP"
            )
        self._set_requirement(env.spec, problem, spec, params, signals)
        self._substates: list[list[np.ndarray]] = [[] for _ in range(self.num_envs)]
        self._ended = np.zeros(self.num_envs, dtype=bool)

    def trace(self, index: int) -> np.ndarray:
        """Copy ``index``'s states since its episode began, (T, n), every ``dt`` from t = 0."""
        return self._trace(self._substates[index])

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        mask = (options or {}).get("reset_mask")
        reset = np.ones(self.num_envs, bool) if mask is None else np.asarray(mask, dtype=bool)
        substates = np.asarray(info["substates"], dtype=np.float64)
        for i in np.flatnonzero(reset):
            self._substates[i] = [substates[i]]
        self._ended &= ~reset
        return obs, info

    def step(self, actions: Any):
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        live = ~self._ended
        next_step = self.autoreset_mode == AutoresetMode.NEXT_STEP
        if next_step and self._ended.any():  # this step reset them: obs holds their start
            states = self.problem.split(np.asarray(obs, dtype=np.float64))[0]
            for i in np.flatnonzero(self._ended):
                self._substates[i] = [states[i][None]]
        substates = np.asarray(info["substates"], dtype=np.float64)
        for i in np.flatnonzero(live):
            self._substates[i].append(substates[i])
        ended = (np.asarray(terminated) | np.asarray(truncated)) & live
        self._ended = ended if next_step else self._ended | ended
        if ended.any():
            info = {**info, **self._verdicts(ended)}
        return obs, rewards, terminated, truncated, info

    def _verdicts(self, ended: np.ndarray) -> dict[str, Any]:
        """The vector info of the copies that ``ended``, as the sync form of STLMonitor."""
        rho = np.zeros(self.num_envs)
        for i in np.flatnonzero(ended):
            rho[i] = self.judge(self.trace(i))
        verdict = {
            "robustness": rho,
            "_robustness": ended.copy(),
            "violated": violated(rho),
            "_violated": ended.copy(),
        }
        return {"stl": verdict, "_stl": ended.copy()}
