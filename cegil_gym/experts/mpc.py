"""The expert: a nonlinear MPC of the flying robot in CasADi/IPOPT (docs/design.md, "Experts")."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from cegil_gym.envs import dynamics as dyn
from cegil_gym.envs.flying_robot import PLANT
from cegil_gym.experts.nmpc import (
    LADDER,
    NMPC,
    NLPSolvers,
    OnFailure,
    Rung,
    build_solvers,
    hold_trajectory,
)

OBS_NAMES: tuple[str, ...] = (
    "x1",
    "x2",
    "theta",
    "x1dot",
    "x2dot",
    "thetadot",
    "a1_prev",
    "a2_prev",
)
OBS_DIM = len(OBS_NAMES)
NLP_SUBSTEPS = 4
"""RK4 substeps per control period inside the NLP (the simulator uses 8)."""


class FlyingRobotMPC(NMPC):
    """Nonlinear MPC of the flying robot, the expert that CEGIL imitates (paper Section V).

    At each step it solves the optimal control problem of the MathWorks controller the paper
    imitated (docs/design.md, "Experts"), from the observation (x, a_prev) with u_{-1} = 3 a_prev;
    with the default weights:

        min   sum_{i=1..N} x1_i^2 + x2_i^2 + (2 theta_i)^2
            + sum_{i=0..N-1} sum_j (0.1 (u_{i,j} - u_{i-1,j}))^2
        s.t.  x_{i+1} = RK4(x_i, u_i) over Ts = 0.4 s (4 substeps), x_0 = x,
              -3 <= u_i <= 3,   no terminal constraint,

    with horizon N = 30 (12 s). It is written in multiple shooting (the states x_1..x_N are
    decision variables, which keeps the NLP well conditioned over a long unstable horizon),
    expanded to SX and solved by IPOPT; the first thrust u_0 is applied. Successive solves of
    one closed loop start from the shifted previous solution, primal and dual, which cuts
    IPOPT from ~25 iterations to ~3 (:class:`~cegil_gym.experts.nmpc.NMPC`, which also keeps
    one plan per row of a batch).

    :meth:`predict` has stable-baselines3's signature and returns normalised actions
    (thrust / 3) as float32. A failed solve goes down ``ladder``, retries from another start
    or with other IPOPT options; after each call, ``last_failed`` (bool, one per row),
    ``last_attempts`` (each row's tuple of :class:`~cegil_gym.experts.nmpc.Attempt`) and
    ``last_status`` describe the solves; ``stats`` counts them. A solve that fails at every
    rung never passes silently: it raises :class:`ExpertFailure`, or with
    ``on_failure="flag"`` returns IPOPT's last iterate and sets ``last_failed`` for that row.

    :param horizon: prediction and control horizon N in steps of Ts.
    :param state_weights: weights w of the tracking cost sum (w_k x_k)^2 over the 6 states.
    :param rate_weight: weight r of the thrust-rate cost sum (r (u_i - u_{i-1}))^2.
    :param dynamics: model variant, the same as the env's (see :mod:`cegil_gym.envs.dynamics`).
    :param tol: IPOPT's convergence tolerance.
    :param max_iter: IPOPT's iteration limit per attempt.
    :param ladder: the retries of a failed solve, in order (``()``: none); see
        :data:`~cegil_gym.experts.nmpc.LADDER` for the default's measured reasons.
    :param on_failure: ``"raise"`` raises :class:`ExpertFailure` when every attempt fails;
        ``"flag"`` returns the last attempt's first thrust and sets ``last_failed`` for that
        row (a non-finite iterate raises in both modes, there is no action to return).
    :param jit: compile the NLP's functions to C with gcc; the shared library is cached under
        ``cache_dir``, keyed by a hash of the generated code, so only the first run compiles.
        None (the default): compile where gcc is on PATH, else interpreted. Compiled, a warm
        solve takes ~27% less time (``benchmarks/bench_expert.py``).
    :param cache_dir: where the JIT libraries live; default ``$XDG_CACHE_HOME/cegil_gym/nmpc``.
    :param expand: build the NLP in SX (True) or as an MX graph calling the SX RK4 period
        (False); None (the default): MX when compiled, SX when interpreted. Interpreted, SX is
        ~2.5x faster; compiled, both run alike, and MX's smaller C code compiles ~3x faster.
    """

    obs_names = OBS_NAMES

    def __init__(
        self,
        horizon: int = 30,
        state_weights: Sequence[float] = (1.0, 1.0, 2.0, 0.0, 0.0, 0.0),
        rate_weight: float = 0.1,
        dynamics: dyn.Dynamics = "differential",
        tol: float = 1e-6,
        max_iter: int = 200,
        ladder: Sequence[Rung] = LADDER,
        on_failure: OnFailure = "raise",
        jit: bool | None = None,
        cache_dir: str | Path | None = None,
        expand: bool | None = None,
    ) -> None:
        self._configure(
            {
                "horizon": horizon,
                "state_weights": tuple(float(w) for w in state_weights),
                "rate_weight": float(rate_weight),
                "dynamics": dynamics,
                "tol": float(tol),
                "max_iter": int(max_iter),
                "ladder": tuple(ladder),
                "on_failure": on_failure,
                "jit": jit,
                "cache_dir": None if cache_dir is None else str(cache_dir),
                "expand": expand,
            }
        )
        self._solvers = self._build()

    def _check_config(self, config: dict[str, Any]) -> None:
        dyn.check_dynamics(config["dynamics"])
        if len(config["state_weights"]) != dyn.STATE_DIM:
            raise ValueError(
                f"state_weights needs {dyn.STATE_DIM} numbers, got {config['state_weights']}"
            )
        self.dynamics: dyn.Dynamics = config["dynamics"]

    @classmethod
    def _build_solvers(
        cls,
        horizon: int,
        state_weights: tuple[float, ...],
        rate_weight: float,
        dynamics: dyn.Dynamics,
        tol: float,
        max_iter: int,
        jit: bool,
        cache_dir: str | None,
        expand: bool | None,
    ) -> NLPSolvers:
        """IPOPT on the NMPC's NLP: states free, thrusts within +-U_MAX."""
        expand = not jit if expand is None else expand
        nlp = _build_nlp(horizon, state_weights, rate_weight, dynamics, expand)
        period = dyn.casadi_period(dynamics, dyn.TS, NLP_SUBSTEPS)
        coast = hold_trajectory(period, horizon)
        n_u = dyn.ACTION_DIM * horizon

        def guess(obs: np.ndarray) -> np.ndarray:
            states = np.asarray(coast(obs[: dyn.STATE_DIM], np.zeros(dyn.ACTION_DIM)))
            return np.r_[states.T.ravel(), np.zeros(n_u)]

        bound = np.r_[np.full(dyn.STATE_DIM * horizon, np.inf), np.full(n_u, dyn.U_MAX)]
        return build_solvers(
            "flying_robot_nmpc",
            nlp,
            guess=guess,
            lbx=-bound,
            ubx=bound,
            lbg=np.zeros(dyn.STATE_DIM * horizon),
            ubg=np.zeros(dyn.STATE_DIM * horizon),
            blocks=(dyn.STATE_DIM, dyn.ACTION_DIM),
            g_blocks=(dyn.STATE_DIM,),
            horizon=horizon,
            plant=PLANT,
            tol=tol,
            max_iter=max_iter,
            jit=jit,
            cache_dir=cache_dir,
        )


def _build_nlp(
    horizon: int,
    state_weights: Sequence[float],
    rate_weight: float,
    dynamics: dyn.Dynamics,
    expand: bool,
) -> dict[str, Any]:
    """The OCP as CasADi's ``{x, p, f, g}``: x = (vec(X), vec(U)), p = observation."""
    sym = ca.SX.sym if expand else ca.MX.sym
    period = dyn.casadi_period(dynamics, dyn.TS, NLP_SUBSTEPS)
    weights = np.asarray(state_weights, dtype=float)
    states = sym("X", dyn.STATE_DIM, horizon)
    thrusts = sym("U", dyn.ACTION_DIM, horizon)
    obs = sym("obs", OBS_DIM)
    x_prev, u_prev = obs[: dyn.STATE_DIM], dyn.U_MAX * obs[dyn.STATE_DIM :]
    cost, gaps = 0, []
    for i in range(horizon):
        x_i, u_i = states[:, i], thrusts[:, i]
        gaps.append(period(x_prev, u_i)[:, -1] - x_i)
        cost += ca.sumsqr(weights * x_i) + ca.sumsqr(rate_weight * (u_i - u_prev))
        x_prev, u_prev = x_i, u_i
    return {
        "x": ca.vertcat(ca.vec(states), ca.vec(thrusts)),
        "p": obs,
        "f": cost,
        "g": ca.vertcat(*gaps),
    }
