"""The ACC expert: a nonlinear MPC of AdaptiveCruise-v0 in CasADi/IPOPT."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from cegil_gym.adaptive_cruise import dynamics as acc
from cegil_gym.adaptive_cruise.env import OBS_NAMES, PLANT
from cegil_gym.errors import ConfigurationError
from cegil_gym.experts.nmpc import (
    LADDER,
    NMPC,
    NLPSolvers,
    OnFailure,
    Rung,
    block_layout,
    build_solvers,
    hold_trajectory,
)

NLP_SUBSTEPS = 2
"""RK4 substeps per control period inside the NLP (the simulator uses 10)."""


class AdaptiveCruiseMPC(NMPC):
    """Nonlinear MPC of the adaptive cruise control, the expert for AdaptiveCruise-v0.

    At each step it solves, from the observation (x, a_prev) with a_{-1} the acceleration of
    a_prev, the optimal control problem

        min   sum_{i=1..N} (v_ego_i - v_set)^2 + sum_{i=0..N-1} (r (a_i - a_{i-1}))^2
            + sum_{i=1..N} w (s_i + s_i^2)
        s.t.  x_{i+1} = RK4(x_i, a_i) over Ts = 0.1 s (2 substeps), x_0 = x,
              -3 <= a_i <= 2,   s_i >= 0,
              x_lead_i - x_ego_i - t_gap v_ego_i >= d_default + margin - s_i,

    with the benchmark's model, a_lead = -2 included (the lead car's braking is known). The
    safe distance is a soft constraint: the slack s_i makes every NLP feasible, and its heavy
    weight (an exact penalty for w above the constraint's multipliers) keeps it at 0 whenever
    the hard constraint can hold. The margin stands in for what the 3 s horizon does not see:
    the lead car brakes for the whole 5 s, and from the worst corner of X0 the ego car must
    brake fully from the start (how much each margin keeps: docs/design.md, "Why the defaults
    are what they are"). Multiple shooting, expanded to SX, solved by IPOPT; the first
    acceleration a_0 is applied, as a normalised action. Warm starts, batches, the ladder of
    retries, failures and pickling are those of :class:`~cegil_gym.experts.nmpc.NMPC`.

    :param horizon: prediction and control horizon N in steps of Ts.
    :param v_set: the set speed in m/s.
    :param t_gap: the time gap of the safe distance in s.
    :param d_default: the standstill distance of the safe distance in m.
    :param margin: distance in m kept on top of the safe distance.
    :param rate_weight: weight r of the jerk cost (r (a_i - a_{i-1}))^2.
    :param slack_weight: weight w of the slack's penalty w (s_i + s_i^2).
    :param tol: IPOPT's convergence tolerance.
    :param max_iter: IPOPT's iteration limit per attempt.
    :param ladder: the retries of a failed solve, in order (``()``: none), as
        :class:`~cegil_gym.experts.nmpc.NMPC`; a rung's ``"cold"`` guess holds a_prev.
    :param on_failure: ``"raise"`` or ``"flag"``, as :class:`~cegil_gym.experts.nmpc.NMPC`.
    :param jit: compile the NLP's functions to C with gcc, cached under ``cache_dir``; None
        (the default): compile where gcc is on PATH, else interpreted.
    :param cache_dir: where the JIT libraries live; default ``$XDG_CACHE_HOME/cegil_gym/nmpc``.
    """

    obs_names = OBS_NAMES

    def __init__(
        self,
        horizon: int = 30,
        v_set: float = acc.V_SET,
        t_gap: float = acc.T_GAP,
        d_default: float = acc.D_DEFAULT,
        margin: float = 3.0,
        rate_weight: float = 1.0,
        slack_weight: float = 1e3,
        tol: float = 1e-6,
        max_iter: int = 200,
        ladder: Sequence[Rung] = LADDER,
        on_failure: OnFailure = "raise",
        jit: bool | None = None,
        cache_dir: str | Path | None = None,
    ) -> None:
        self._configure(
            {
                "horizon": horizon,
                "v_set": float(v_set),
                "t_gap": float(t_gap),
                "d_default": float(d_default),
                "margin": float(margin),
                "rate_weight": float(rate_weight),
                "slack_weight": float(slack_weight),
                "tol": float(tol),
                "max_iter": int(max_iter),
                "ladder": tuple(ladder),
                "on_failure": on_failure,
                "jit": jit,
                "cache_dir": None if cache_dir is None else str(cache_dir),
            }
        )
        self._solvers = self._build()

    def _check_config(self, config: dict[str, Any]) -> None:
        for name in ("t_gap", "d_default", "margin", "slack_weight"):
            if not config[name] >= 0:
                raise ConfigurationError(f"{name} must be >= 0, got {config[name]}")

    @classmethod
    def _build_solvers(
        cls,
        horizon: int,
        v_set: float,
        t_gap: float,
        d_default: float,
        margin: float,
        rate_weight: float,
        slack_weight: float,
        tol: float,
        max_iter: int,
        jit: bool,
        cache_dir: str | None,
    ) -> NLPSolvers:
        """IPOPT on the NLP: states free, accelerations in [-3, 2], slacks >= 0."""
        period = acc.casadi_period(acc.TS, NLP_SUBSTEPS)
        n, n_x = acc.STATE_DIM, acc.STATE_DIM * horizon
        states = ca.SX.sym("X", n, horizon)
        accels = ca.SX.sym("A", 1, horizon)
        slacks = ca.SX.sym("S", 1, horizon)
        obs = ca.SX.sym("obs", len(OBS_NAMES))
        low, high = float(PLANT.control_low[0]), float(PLANT.control_high[0])
        # The env's affine map from the normalised a_prev, written out for CasADi symbols.
        x_prev, a_prev = obs[:n], (low + high) / 2 + (high - low) / 2 * obs[n]
        cost, gaps, safety = 0, [], []
        for i in range(horizon):
            x_i, a_i, s_i = states[:, i], accels[i], slacks[i]
            gaps.append(period(x_prev, a_i)[:, -1] - x_i)
            d_rel, v_ego = x_i[0] - x_i[3], x_i[4]
            safety.append(d_rel - t_gap * v_ego - d_default - margin + s_i)
            cost += (v_ego - v_set) ** 2 + (rate_weight * (a_i - a_prev)) ** 2
            cost += slack_weight * (s_i + s_i**2)
            x_prev, a_prev = x_i, a_i
        nlp = {
            "x": ca.vertcat(ca.vec(states), ca.vec(accels), ca.vec(slacks)),
            "p": obs,
            "f": cost,
            "g": ca.vertcat(*gaps, *safety),
        }
        hold = hold_trajectory(period, horizon)

        def guess(ob: np.ndarray) -> np.ndarray:
            a = float(PLANT.control(ob[n:])[0])
            held = np.asarray(hold(ob[:n], a))
            return np.r_[held.T.ravel(), np.full(horizon, a), np.zeros(horizon)]

        return build_solvers(
            "adaptive_cruise_nmpc",
            nlp,
            guess=guess,
            lbx=np.r_[np.full(n_x, -np.inf), np.full(horizon, low), np.zeros(horizon)],
            ubx=np.r_[np.full(n_x, np.inf), np.full(horizon, high), np.full(horizon, np.inf)],
            lbg=np.zeros(n_x + horizon),
            ubg=np.r_[np.zeros(n_x), np.full(horizon, np.inf)],
            layout=block_layout((n, 1, 1), (n, 1), horizon),
            plant=PLANT,
            tol=tol,
            max_iter=max_iter,
            jit=jit,
            cache_dir=cache_dir,
        )
