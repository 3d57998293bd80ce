"""``STLMonitor``: judge each episode against an STL requirement, at substep resolution."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from cegil_gym.problems import Problem, make_problem
from cegil_gym.specs import PSTLSpec
from cegil_gym.stl import robustness

REWARDS = ("env", "robustness")


class STLMonitor(gym.Wrapper):
    """Records the monitored signals of an episode and puts its robustness in the last ``info``.

    The trace is built from the env's ``info["substates"]`` (the initial state at reset, the
    RK4 substates at each step), so the requirement is judged every ``problem.dt`` (0.05 s for
    the flying robot), not only at the control period. When the episode ends (terminated or
    truncated), that step's ``info`` gains ``info["stl"] = {"robustness": rho, "violated":
    rho < 0}`` with rho the discrete-time robustness at t = 0 (:mod:`cegil_gym.stl`).

    Under Gymnasium's vector envs wrap each copy:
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
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        if problem is None:
            if env.spec is None:
                raise ValueError("STLMonitor needs a problem= for an env made without gym.make")
            problem = make_problem(env.spec.id)
        self.problem = problem
        self.requirement = spec or self.problem.spec
        self.params = {**self.requirement.default, **(params or {})}
        self.signal_fn = signals or self.requirement.signals
        self.reward_mode = reward
        self.dt = self.problem.dt
        self._substates: list[np.ndarray] = []

    @property
    def trace(self) -> np.ndarray:
        """The states recorded since the last reset, (T, n), every ``dt`` from t = 0."""
        if not self._substates:
            return np.zeros((0, self.problem.state_dim))
        return np.concatenate(self._substates)

    @property
    def signals(self) -> dict[str, np.ndarray]:
        """The monitored signals of :attr:`trace`, name -> (T,)."""
        return self.signal_fn(self.trace)

    def robustness(self) -> float:
        """rho at t = 0 of the trace recorded so far."""
        return float(robustness(self.requirement.formula, self.signals, self.dt, self.params))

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
            info = {**info, "stl": {"robustness": rho, "violated": rho < 0}}
            if self.reward_mode == "robustness":
                reward = rho
        return obs, reward, terminated, truncated, info
