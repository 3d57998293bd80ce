"""The quadrotor expert: a nonlinear MPC of QuadRotor-v0 in CasADi/IPOPT."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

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
from cegil_gym.quadrotor import dynamics as quad
from cegil_gym.quadrotor.env import ACTION_NAMES, ALTITUDE, PLANT, STATE_NAMES, U_MAX

OBS_NAMES = (*STATE_NAMES, *ACTION_NAMES)
NLP_SUBSTEPS = 1
"""RK4 substeps per control period inside the NLP (the simulator uses 10): the climb's
time scale is seconds, so one 0.1 s step of RK4 predicts it as well as two (QuadRotorMPC)."""
STATE_WEIGHTS = (0.0, 0.0, 1.0, 0.0, 0.0, 0.3, 10.0, 10.0, 0.0, 3.0, 3.0, 0.0)
"""w of the tracking cost (w_k (x_k - x*_k))^2: the altitude, its body velocity x6, roll,
pitch and their rates; the horizontal position and velocity, yaw and the yaw rate (which no
input turns: Jx = Jy) are free."""


class QuadRotorMPC(NMPC):
    """Nonlinear MPC of the quadrotor, the expert for QuadRotor-v0.

    At each step it solves, from the observation (x, a_prev) with u_{-1} = U_MAX a_prev, the
    optimal control problem

        min   sum_{i=1..N} sum_k (w_k (x_{i,k} - x*_k))^2
            + sum_{i=0..N-1} (r |(u_i - u_{i-1}) / U_MAX|)^2 + (q |u_i / U_MAX|)^2
        s.t.  x_{i+1} = RK4(x_i, u_i) over Ts = 0.1 s (1 substep), x_0 = x,
              |u1_i| <= 20 N,   |u2_i|, |u3_i| <= 0.02 N m,

    with x* the hover at the altitude 1 m (x*_3 = 1, every other target 0) and the input
    terms in the normalised units of the env's action, U_MAX = (20, 0.02, 0.02). Multiple
    shooting, expanded to SX, solved by IPOPT; the first input u_0 is applied, as a normalised
    action. Warm starts, batches, the ladder of retries, failures and pickling are those of
    :class:`~cegil_gym.experts.nmpc.NMPC`.

    From X0 the attitude starts level and at rest, so the climb is the double integrator
    x3'' = u1 / m; the roll and pitch terms keep it level (the torques only correct a tilted
    start). The defaults, measured on closed loops from X0's 64 corners and 200 uniform starts
    (the simulator's 10 substeps, 2026-12-25, 2 shared cores):

    * r = 3: every loop within the 0.06 band from t = 1.17 s on, |x3(5) - 1| <= 2.3e-6
      (rho at p_bar >= 0.05999), overshoot 1 cm, |a1| <= 0.47 and |a1 change| <= 0.15 per
      step. r = 1 settles by 1.07 s but asks |a1| up to 0.87 and changes of 0.42 a step;
      r = 10 settles only by 2.5 s, with a 9 cm overshoot and |x3(5) - 1| up to 2.2e-3.
    * roll and pitch weighted 10, their rates 3: at 1 and 0.3 the optimum tilts the
      quadrotor (up to 3.7e-3 rad) to turn the horizontal velocity into climb, a torque that
      a learner would have to imitate, and the tilt leaves |x3(5) - 1| at 1.4e-4.
    * N = 15 (1.5 s, longer than the climb) and 1 RK4 substep: N = 20 or 2 substeps gave the
      same |x3(5) - 1| to 1e-7 and cost 40% and 70% more per warm solve.
    * Warm solve with the JIT: median 2.7 ms (CPU), 3.1 IPOPT iterations; interpreted 5.8 ms;
      cold solves median 12 ms. The JIT compiles in ~35 s, once per machine.

    A cold solve can fail where the quadrotor cannot be saved: pitched by 0.5 rad and turning
    on at 0.7 rad/s or more, the 0.37 rad/s^2 that the torque bound allows cannot stop it
    before the model's singularity at pitch pi/2 (4 of 300 cold solves at random states with
    |roll|, |pitch| <= 0.8 rad and body rates <= 1.5 rad/s went down the ladder, 3 failed).

    :param horizon: prediction and control horizon N in steps of Ts.
    :param altitude: the target altitude x*_3 in m.
    :param state_weights: weights w of the tracking cost, one per state (:data:`STATE_WEIGHTS`).
    :param rate_weight: weight r of the input-rate cost, on normalised inputs.
    :param input_weight: weight q of the input cost, on normalised inputs (u = 0 hovers).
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
        horizon: int = 15,
        altitude: float = ALTITUDE,
        state_weights: Sequence[float] = STATE_WEIGHTS,
        rate_weight: float = 3.0,
        input_weight: float = 0.1,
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
                "altitude": float(altitude),
                "state_weights": tuple(float(w) for w in state_weights),
                "rate_weight": float(rate_weight),
                "input_weight": float(input_weight),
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
        weights = config["state_weights"]
        if len(weights) != quad.STATE_DIM:
            raise ConfigurationError(f"state_weights needs {quad.STATE_DIM} numbers, got {weights}")
        for name in ("rate_weight", "input_weight"):
            if not config[name] >= 0:
                raise ConfigurationError(f"{name} must be >= 0, got {config[name]}")

    @classmethod
    def _build_solvers(
        cls,
        horizon: int,
        altitude: float,
        state_weights: tuple[float, ...],
        rate_weight: float,
        input_weight: float,
        tol: float,
        max_iter: int,
        jit: bool,
        cache_dir: str | None,
    ) -> NLPSolvers:
        """IPOPT on the NLP: states free, inputs within the env's bounds."""
        period = quad.casadi_period(quad.TS, NLP_SUBSTEPS)
        n, m = quad.STATE_DIM, quad.ACTION_DIM
        states = ca.SX.sym("X", n, horizon)
        inputs = ca.SX.sym("U", m, horizon)
        obs = ca.SX.sym("obs", len(OBS_NAMES))
        target = np.zeros(n)
        target[2] = altitude
        weights, scale = np.asarray(state_weights), 1 / U_MAX
        x_prev, u_prev = obs[:n], U_MAX * obs[n:]
        cost, gaps = 0, []
        for i in range(horizon):
            x_i, u_i = states[:, i], inputs[:, i]
            gaps.append(period(x_prev, u_i)[:, -1] - x_i)
            cost += ca.sumsqr(weights * (x_i - target))
            cost += ca.sumsqr(rate_weight * scale * (u_i - u_prev))
            cost += ca.sumsqr(input_weight * scale * u_i)
            x_prev, u_prev = x_i, u_i
        w = ca.vertcat(ca.vec(states), ca.vec(inputs))
        nlp = {"x": w, "p": obs, "f": cost, "g": ca.vertcat(*gaps)}
        hold = hold_trajectory(period, horizon)

        def guess(ob: np.ndarray) -> np.ndarray:
            """The previous input held, and the states that it leads to."""
            u = PLANT.control(ob[n:])
            held = np.asarray(hold(ob[:n], u))
            return np.r_[held.T.ravel(), np.tile(u, horizon)]

        return build_solvers(
            "quadrotor_nmpc",
            nlp,
            guess=guess,
            lbx=np.r_[np.full(n * horizon, -np.inf), np.tile(-U_MAX, horizon)],
            ubx=np.r_[np.full(n * horizon, np.inf), np.tile(U_MAX, horizon)],
            lbg=np.zeros(n * horizon),
            ubg=np.zeros(n * horizon),
            layout=block_layout((n, m), (n,), horizon),
            plant=PLANT,
            tol=tol,
            max_iter=max_iter,
            jit=jit,
            cache_dir=cache_dir,
        )
