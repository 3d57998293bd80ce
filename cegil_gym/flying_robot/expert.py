"""The expert: a nonlinear MPC of the flying robot in CasADi, solved by fatrop or IPOPT
(docs/design.md, "Experts")."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from cegil_gym.errors import ConfigurationError
from cegil_gym.experts.nmpc import (
    NLP_SOLVERS,
    NMPC,
    Layout,
    NLPSolver,
    NLPSolvers,
    OnFailure,
    Rung,
    block_layout,
    build_solvers,
    default_ladder,
    default_nlp_solver,
    hold_trajectory,
    stage_layout,
)
from cegil_gym.flying_robot import dynamics as dyn
from cegil_gym.flying_robot.env import PLANT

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
LIFT = np.r_[np.ones(dyn.STATE_DIM), np.full(dyn.ACTION_DIM, dyn.U_MAX)]
"""``obs * LIFT`` is the lifted start z_0 = (x, u_{-1}) of an observation (x, a_prev)."""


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
    decision variables, which keeps the NLP well conditioned over a long unstable horizon) and
    solved by fatrop or IPOPT (``solver``); the first thrust u_0 is applied. Successive solves
    of one closed loop start from the shifted previous solution, which cuts the solver from
    ~25 iterations to ~3-5 (:class:`~cegil_gym.experts.nmpc.NMPC`, which also keeps one plan
    per row of a batch). For fatrop, whose stage-wise structure needs a cost that couples no
    two stages, the state is lifted to z_k = (x_k, u_{k-1}), so that the thrust-rate term is a
    stage cost; the NLP's optimum is the same, but the two solvers may settle in different
    local minima from the same cold guess (docs/design.md, "Experts").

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
    :param dynamics: model variant, the same as the env's (see
        :mod:`cegil_gym.flying_robot.dynamics`).
    :param tol: IPOPT's convergence tolerance.
    :param max_iter: IPOPT's iteration limit per attempt.
    :param ladder: the retries of a failed solve, in order (``()``: none); None (the default):
        the solver's (:func:`~cegil_gym.experts.nmpc.default_ladder`, whose ladders say why).
    :param on_failure: ``"raise"`` raises :class:`ExpertFailure` when every attempt fails;
        ``"flag"`` returns the last attempt's first thrust and sets ``last_failed`` for that
        row (a non-finite iterate raises in both modes, there is no action to return).
    :param jit: compile the NLP's functions to C with gcc; the shared library is cached under
        ``cache_dir``, keyed by a hash of the generated code, so only the first run compiles.
        None (the default): compile where gcc is on PATH, else interpreted; compiled solves
        are faster.
    :param cache_dir: where the JIT libraries live; default ``$XDG_CACHE_HOME/cegil_gym/nmpc``.
    :param expand: build the NLP in SX (True) or as an MX graph calling the SX RK4 period
        (False); None (the default): MX when compiled, SX when interpreted, the faster form of
        each (compiled, both run alike and MX's smaller C code compiles faster).
    :param solver: the NLP solver of the cold and warm solves, ``"fatrop"`` or ``"ipopt"``
        (the ladder's retries run IPOPT either way); None (the default): fatrop where CasADi
        has it, the faster. The figures behind these defaults: docs/design.md, "Why the
        defaults are what they are".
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
        ladder: Sequence[Rung] | None = None,
        on_failure: OnFailure = "raise",
        jit: bool | None = None,
        cache_dir: str | Path | None = None,
        expand: bool | None = None,
        solver: NLPSolver | None = None,
    ) -> None:
        solver = default_nlp_solver() if solver is None else solver
        self._configure(
            {
                "horizon": horizon,
                "state_weights": tuple(float(w) for w in state_weights),
                "rate_weight": float(rate_weight),
                "dynamics": dynamics,
                "tol": float(tol),
                "max_iter": int(max_iter),
                "ladder": tuple(default_ladder(solver) if ladder is None else ladder),
                "on_failure": on_failure,
                "jit": jit,
                "cache_dir": None if cache_dir is None else str(cache_dir),
                "expand": expand,
                "solver": solver,
            }
        )
        self._solvers = self._build()

    def _check_config(self, config: dict[str, Any]) -> None:
        dyn.check_dynamics(config["dynamics"])
        if len(config["state_weights"]) != dyn.STATE_DIM:
            raise ConfigurationError(
                f"state_weights needs {dyn.STATE_DIM} numbers, got {config['state_weights']}"
            )
        if config["solver"] not in NLP_SOLVERS:
            raise ConfigurationError(
                f"solver must be one of {NLP_SOLVERS}, got {config['solver']!r}"
            )
        if not ca.has_nlpsol(config["solver"]):
            raise ConfigurationError(f"this CasADi build has no NLP solver {config['solver']!r}")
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
        solver: NLPSolver,
    ) -> NLPSolvers:
        """The NMPC's NLP and its solvers: states free, thrusts within +-U_MAX."""
        expand = not jit if expand is None else expand
        nlp, layout = _build_nlp(horizon, state_weights, rate_weight, dynamics, expand, solver)
        coast = hold_trajectory(dyn.casadi_period(dynamics, dyn.TS, NLP_SUBSTEPS), horizon)

        def guess(obs: np.ndarray) -> np.ndarray:
            """Coasting: no thrust, and the states that it leads to (the lifted start z_0 is
            the observation's, with fatrop)."""
            w = np.zeros(len(layout.x_shift))
            w[layout.states] = np.asarray(coast(obs[: dyn.STATE_DIM], np.zeros(dyn.ACTION_DIM))).T
            if solver == "fatrop":
                w[:OBS_DIM] = obs * LIFT
            return w

        bound = np.full(len(layout.x_shift), np.inf)
        bound[layout.inputs] = dyn.U_MAX
        n_g = nlp["g"].numel()
        return build_solvers(
            "flying_robot_nmpc",
            nlp,
            guess=guess,
            lbx=-bound,
            ubx=bound,
            lbg=np.zeros(n_g),
            ubg=np.zeros(n_g),
            layout=layout,
            plant=PLANT,
            tol=tol,
            max_iter=max_iter,
            jit=jit,
            cache_dir=cache_dir,
            solver=solver,
        )


def _build_nlp(
    horizon: int,
    state_weights: Sequence[float],
    rate_weight: float,
    dynamics: dyn.Dynamics,
    expand: bool,
    solver: NLPSolver,
) -> tuple[dict[str, Any], Layout]:
    """The OCP as CasADi's ``{x, p, f, g}`` with p the observation, in the layout that
    ``solver`` needs: per-step blocks for IPOPT, stage-wise for fatrop."""
    sym = ca.SX.sym if expand else ca.MX.sym
    period = dyn.casadi_period(dynamics, dyn.TS, NLP_SUBSTEPS)
    weights = np.asarray(state_weights, dtype=float)
    build = _stage_nlp if solver == "fatrop" else _block_nlp
    return build(sym, lambda x, u: period(x, u)[:, -1], weights, rate_weight, horizon)


Step = Callable[[Any, Any], Any]
"""(x, u) -> the state one control period on (RK4)."""


def _block_nlp(
    sym: Callable[..., Any], step: Step, weights: np.ndarray, rate_weight: float, horizon: int
) -> tuple[dict[str, Any], Layout]:
    """x = (vec(X), vec(U)), g the N gaps ``RK4(x_i, u_i) - x_{i+1}``."""
    states = sym("X", dyn.STATE_DIM, horizon)
    thrusts = sym("U", dyn.ACTION_DIM, horizon)
    obs = sym("obs", OBS_DIM)
    x_prev, u_prev = obs[: dyn.STATE_DIM], dyn.U_MAX * obs[dyn.STATE_DIM :]
    cost, gaps = 0, []
    for i in range(horizon):
        x_i, u_i = states[:, i], thrusts[:, i]
        gaps.append(step(x_prev, u_i) - x_i)
        cost += ca.sumsqr(weights * x_i) + ca.sumsqr(rate_weight * (u_i - u_prev))
        x_prev, u_prev = x_i, u_i
    x = ca.vertcat(ca.vec(states), ca.vec(thrusts))
    nlp = {"x": x, "p": obs, "f": cost, "g": ca.vertcat(*gaps)}
    return nlp, block_layout((dyn.STATE_DIM, dyn.ACTION_DIM), (dyn.STATE_DIM,), horizon)


def _stage_nlp(
    sym: Callable[..., Any], step: Step, weights: np.ndarray, rate_weight: float, horizon: int
) -> tuple[dict[str, Any], Layout]:
    """x = (z_0, u_0, z_1, ..., u_{N-1}, z_N) with the lifted state z_k = (x_k, u_{k-1}), so
    that each stage's cost depends on (z_k, u_k) only (fatrop's structure);
    ``g = (z_0 - (x, U_MAX a_prev), z_{k+1} - (RK4(x_k, u_k), u_k) for k < N)``."""
    obs = sym("obs", OBS_DIM)
    z = sym("z_0", OBS_DIM)
    variables, gaps, cost = [z], [z - obs * LIFT], 0
    for i in range(horizon):
        u = sym(f"u_{i}", dyn.ACTION_DIM)
        x, u_prev = z[: dyn.STATE_DIM], z[dyn.STATE_DIM :]
        cost += ca.sumsqr(rate_weight * (u - u_prev))
        if i > 0:
            cost += ca.sumsqr(weights * x)
        z = sym(f"z_{i + 1}", OBS_DIM)
        gaps.append(z - ca.vertcat(step(x, u), u))
        variables += [u, z]
    cost += ca.sumsqr(weights * z[: dyn.STATE_DIM])
    nlp = {"x": ca.vertcat(*variables), "p": obs, "f": cost, "g": ca.vertcat(*gaps)}
    return nlp, stage_layout(OBS_DIM, dyn.ACTION_DIM, dyn.STATE_DIM, horizon)
