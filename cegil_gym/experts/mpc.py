"""The expert: a nonlinear MPC of the flying robot in CasADi/IPOPT (DESIGN.md, "The expert")."""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np

from cegil_gym.envs import dynamics as dyn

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
SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
OnFailure = Literal["raise", "flag"]

# IPOPT's warm start needs the shifted multipliers kept close to the bounds, and a small initial
# barrier so that it does not first walk away from the good guess; a cold start does better with
# IPOPT's defaults (fewer iterations from a poor guess), hence two solvers on the same NLP.
_WARM_OPTIONS = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
    "mu_init": 1e-4,
}
# MUMPS' scaling and IPOPT's gradient scaling cost more than they save on this small,
# well-scaled NLP (measured: about 0.4 ms of a 2.5 ms warm solve).
_COMMON_OPTIONS = {"nlp_scaling_method": "none", "mumps_scaling": 0, "mumps_permuting_scaling": 0}
_NLP_FUNCTIONS = ("nlp_f", "nlp_g", "nlp_grad", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")
"""The oracle's derived functions that IPOPT evaluates (what ``generate_dependencies`` emits)."""
_JIT_CFLAGS = ("-O1", "-fPIC", "-shared")
"""-O1 compiles the ~3 MB of generated C in ~20 s and runs as fast as -O2 (which takes ~50 s)."""


class ExpertFailure(RuntimeError):
    """IPOPT did not solve the NMPC's NLP; carries the observation and IPOPT's return status."""

    def __init__(self, observation: np.ndarray, status: str) -> None:
        self.observation = np.array(observation, dtype=float)
        self.status = status
        super().__init__(f"NMPC solve failed with status {status!r} at observation {observation}")

    def __reduce__(self) -> tuple[type, tuple[np.ndarray, str]]:
        # Rebuild from the constructor's arguments, so the failure crosses process boundaries
        # (joblib workers) instead of breaking the pool.
        return type(self), (self.observation, self.status)


@dataclass
class SolveStats:
    """Counters over the expert's solves since construction (``reset`` keeps them).

    :param solves: NLP solves.
    :param warm_solves: solves started from the shifted previous solution.
    :param iterations: IPOPT iterations summed over the solves.
    :param failures: solves whose status was not success/acceptable.
    :param solve_times: wall time of each solver call in seconds, in order.
    :param solve_cpu_times: CPU time of each solver call in seconds; on a loaded machine it
        shows the solver's own cost, which the wall time mixes with waiting for a core.
    """

    solves: int = 0
    warm_solves: int = 0
    iterations: int = 0
    failures: int = 0
    solve_times: list[float] = field(default_factory=list)
    solve_cpu_times: list[float] = field(default_factory=list)

    def median_ms(self) -> float:
        """Median solve time in milliseconds (nan before the first solve)."""
        return self._percentile_ms(50)

    def p95_ms(self) -> float:
        """95th percentile of the solve time in milliseconds (nan before the first solve)."""
        return self._percentile_ms(95)

    def _percentile_ms(self, q: float) -> float:
        return float(np.percentile(self.solve_times, q) * 1e3) if self.solve_times else float("nan")


@dataclass(frozen=True)
class _Plan:
    """One row's last optimal solution, kept to warm-start the next step of the same loop.

    :param states: predicted states x_1 ... x_N, shape (N, 6).
    :param thrusts: planned thrusts u_0 ... u_{N-1}, shape (N, 2).
    :param lam_g: multipliers of the shooting constraints, shape (N, 6).
    :param lam_u: multipliers of the thrust bounds, shape (N, 2).
    """

    states: np.ndarray
    thrusts: np.ndarray
    lam_g: np.ndarray
    lam_u: np.ndarray

    def next_observation(self) -> np.ndarray:
        """The observation that this plan predicts for the next control step."""
        return np.concatenate([self.states[0], self.thrusts[0] / dyn.U_MAX])


def _shift(a: np.ndarray) -> np.ndarray:
    """Drop the first step of a per-step array and repeat the last one (receding horizon)."""
    return np.concatenate([a[1:], a[-1:]]).ravel()


class FlyingRobotMPC:
    """Nonlinear MPC of the flying robot, the expert that CEGIL imitates (paper Section V).

    At each step it solves the optimal control problem of the MathWorks controller the paper
    imitated (DESIGN.md, "The expert"), from the observation (x, a_prev) with u_{-1} = 3 a_prev;
    with the default weights:

        min   sum_{i=1..N} x1_i^2 + x2_i^2 + (2 theta_i)^2
            + sum_{i=0..N-1} sum_j (0.1 (u_{i,j} - u_{i-1,j}))^2
        s.t.  x_{i+1} = RK4(x_i, u_i) over Ts = 0.4 s (4 substeps), x_0 = x,
              -3 <= u_i <= 3,   no terminal constraint,

    with horizon N = 30 (12 s). It is written in multiple shooting (the states x_1..x_N are
    decision variables, which keeps the NLP well conditioned over a long unstable horizon),
    expanded to SX and solved by IPOPT; the first thrust u_0 is applied. Successive solves of
    one closed loop start from the shifted previous solution, primal and dual, which cuts
    IPOPT from ~25 iterations to ~3. A warm start is used only if the observation is the one
    the previous plan predicted, so the action stays a function of the observation; a row of a
    batch keeps its own plan.

    :meth:`predict` has stable-baselines3's signature and returns normalised actions
    (thrust / 3) as float32. After each call, ``last_failed`` (bool, one per row) and
    ``last_status`` (IPOPT's return status per row) describe the solves; ``stats`` counts them.
    A failed solve never passes silently: it raises :class:`ExpertFailure`, or with
    ``on_failure="flag"`` returns IPOPT's last iterate and sets ``last_failed`` for that row.

    :param horizon: prediction and control horizon N in steps of Ts.
    :param state_weights: weights w of the tracking cost sum (w_k x_k)^2 over the 6 states.
    :param rate_weight: weight r of the thrust-rate cost sum (r (u_i - u_{i-1}))^2.
    :param dynamics: model variant, the same as the env's (see :mod:`cegil_gym.envs.dynamics`).
    :param tol: IPOPT's convergence tolerance.
    :param max_iter: IPOPT's iteration limit per solve.
    :param on_failure: ``"raise"`` raises :class:`ExpertFailure` when IPOPT fails; ``"flag"``
        returns the last iterate's first thrust and sets ``last_failed`` for that row (a
        non-finite iterate raises in both modes, there is no action to return).
    :param jit: compile the NLP's functions to C with gcc; the shared library is cached under
        ``cache_dir``, keyed by a hash of the generated code, so only the first run compiles.
    :param cache_dir: where the JIT libraries live; default ``$XDG_CACHE_HOME/cegil_gym/nmpc``.
    :param expand: build the NLP in SX (True) or as an MX graph calling the SX RK4 period
        (False). Interpreted, SX is ~2.5x faster; with ``jit`` both run alike, and MX's smaller
        C code compiles in ~11 s instead of ~20-40 s and rebuilds faster in a worker.
    """

    def __init__(
        self,
        horizon: int = 30,
        state_weights: Sequence[float] = (1.0, 1.0, 2.0, 0.0, 0.0, 0.0),
        rate_weight: float = 0.1,
        dynamics: dyn.Dynamics = "differential",
        tol: float = 1e-6,
        max_iter: int = 200,
        on_failure: OnFailure = "raise",
        jit: bool = False,
        cache_dir: str | Path | None = None,
        expand: bool = True,
    ) -> None:
        self._configure(
            {
                "horizon": horizon,
                "state_weights": tuple(float(w) for w in state_weights),
                "rate_weight": float(rate_weight),
                "dynamics": dynamics,
                "tol": float(tol),
                "max_iter": int(max_iter),
                "on_failure": on_failure,
                "jit": jit,
                "cache_dir": None if cache_dir is None else str(cache_dir),
                "expand": expand,
            }
        )
        self._solvers = _build_solvers(**self._solver_config())

    def _configure(self, config: dict[str, Any]) -> None:
        """Check the configuration and set the per-instance state (no solvers)."""
        dyn.check_dynamics(config["dynamics"])
        if config["horizon"] < 1:
            raise ValueError(f"horizon must be >= 1, got {config['horizon']}")
        if len(config["state_weights"]) != dyn.STATE_DIM:
            raise ValueError(
                f"state_weights needs {dyn.STATE_DIM} numbers, got {config['state_weights']}"
            )
        if config["on_failure"] not in ("raise", "flag"):
            raise ValueError(f"on_failure must be 'raise' or 'flag', got {config['on_failure']!r}")
        self._config = config
        self.horizon: int = config["horizon"]
        self.dynamics: dyn.Dynamics = config["dynamics"]
        self.on_failure: OnFailure = config["on_failure"]
        self.stats = SolveStats()
        self.last_failed = np.zeros(0, dtype=bool)
        self.last_status: list[str] = []
        self._plans: dict[int, _Plan] = {}

    def _solver_config(self) -> dict[str, Any]:
        """The constructor arguments that shape the solvers (``on_failure`` does not)."""
        return {k: v for k, v in self._config.items() if k != "on_failure"}

    def reset(self) -> None:
        """Forget the warm starts (keeps ``stats``)."""
        self._plans.clear()

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | bool | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Normalised actions for one observation (8,) or a batch (B, 8), solved row by row.

        :param observation: (x1, x2, theta, x1dot, x2dot, thetadot, a1_prev, a2_prev).
        :param state: recurrent state, unused and passed through (SB3's signature).
        :param episode_start: per-row flags; True drops that row's warm start.
        :param deterministic: unused, the NMPC is deterministic (SB3's signature).
        :return: actions in [-1, 1], float32, shape (2,) or (B, 2); and ``state``.
        """
        obs = _check_observation(observation)
        batch = obs.reshape(-1, OBS_DIM)
        if episode_start is not None:
            starts = np.broadcast_to(np.asarray(episode_start, dtype=bool), (len(batch),))
            for row in np.flatnonzero(starts):
                self._plans.pop(int(row), None)
        actions = np.empty((len(batch), dyn.ACTION_DIM), dtype=np.float32)
        self.last_failed = np.zeros(len(batch), dtype=bool)
        self.last_status = []
        for row, ob in enumerate(batch):
            actions[row] = self._solve(row, ob) / dyn.U_MAX
        return (actions[0] if obs.ndim == 1 else actions), state

    def _solve(self, row: int, obs: np.ndarray) -> np.ndarray:
        """First optimal thrust for one observation; updates the row's plan and the stats."""
        plan = self._plans.pop(row, None)
        # A plan only helps the step it predicted; elsewhere it could steer IPOPT to another
        # local minimum and make the action depend on the call history.
        if plan is not None and np.allclose(obs, plan.next_observation(), rtol=1e-3, atol=1e-3):
            solver = self._solvers.warm
            guess = {
                "x0": np.r_[_shift(plan.states), _shift(plan.thrusts)],
                "lam_g0": _shift(plan.lam_g),
                "lam_x0": np.r_[np.zeros(plan.states.size), _shift(plan.lam_u)],
            }
            self.stats.warm_solves += 1
        else:
            solver = self._solvers.cold
            coast = np.asarray(self._solvers.coast(obs[: dyn.STATE_DIM]))
            guess = {"x0": np.r_[coast.T.ravel(), np.zeros(dyn.ACTION_DIM * self.horizon)]}
        start, start_cpu = time.perf_counter(), time.process_time()
        result = solver(p=obs, lbx=self._solvers.lbx, ubx=self._solvers.ubx, lbg=0, ubg=0, **guess)
        self.stats.solve_cpu_times.append(time.process_time() - start_cpu)
        self.stats.solve_times.append(time.perf_counter() - start)
        info = solver.stats()
        status = info["return_status"]
        self.stats.solves += 1
        self.stats.iterations += info["iter_count"]
        self.last_status.append(status)

        n_x = dyn.STATE_DIM * self.horizon
        w = np.asarray(result["x"]).ravel()
        thrusts = w[n_x:].reshape(self.horizon, dyn.ACTION_DIM)
        if status not in SUCCESS_STATUSES:
            self.stats.failures += 1
            self.last_failed[row] = True
            if self.on_failure == "raise" or not np.all(np.isfinite(thrusts[0])):
                raise ExpertFailure(obs, status)
            return np.clip(thrusts[0], -dyn.U_MAX, dyn.U_MAX)
        self._plans[row] = _Plan(
            states=w[:n_x].reshape(self.horizon, dyn.STATE_DIM),
            thrusts=thrusts,
            lam_g=np.asarray(result["lam_g"]).reshape(self.horizon, dyn.STATE_DIM),
            lam_u=np.asarray(result["lam_x"]).ravel()[n_x:].reshape(self.horizon, dyn.ACTION_DIM),
        )
        # IPOPT keeps iterates inside the bounds up to its bound relaxation (~1e-8).
        return np.clip(thrusts[0], -dyn.U_MAX, dyn.U_MAX)

    def __getstate__(self) -> dict[str, Any]:
        """Pickle the configuration only: CasADi solvers do not pickle, the child rebuilds."""
        return dict(self._config)

    def __setstate__(self, config: dict[str, Any]) -> None:
        # A joblib worker unpickles the expert once per task; building IPOPT's functions takes
        # 0.1-0.6 s, as long as a trace, so a process builds each configuration once.
        # Unpickled copies share solvers, which is safe because a process calls them in turn.
        self._configure(config)
        key = tuple(sorted(self._solver_config().items()))
        if key not in _UNPICKLED_SOLVERS:
            _UNPICKLED_SOLVERS[key] = _build_solvers(**self._solver_config())
        self._solvers = _UNPICKLED_SOLVERS[key]


@dataclass(frozen=True)
class _Solvers:
    """The CasADi functions of one configuration: IPOPT cold and warm, the coasting guess, and
    the bounds on the decision variables (states free, thrusts within +-U_MAX)."""

    cold: ca.Function
    warm: ca.Function
    coast: ca.Function
    lbx: ca.DM
    ubx: ca.DM


_UNPICKLED_SOLVERS: dict[tuple, _Solvers] = {}
"""Solvers of unpickled experts in this process, by configuration (see ``__setstate__``)."""


def _build_solvers(
    horizon: int,
    state_weights: tuple[float, ...],
    rate_weight: float,
    dynamics: dyn.Dynamics,
    tol: float,
    max_iter: int,
    jit: bool,
    cache_dir: str | None,
    expand: bool,
) -> _Solvers:
    """IPOPT on the NMPC's NLP, see :class:`FlyingRobotMPC` for the arguments."""
    nlp: dict[str, Any] | str = _build_nlp(horizon, state_weights, rate_weight, dynamics, expand)
    ipopt = {"tol": tol, "max_iter": max_iter, "print_level": 0, "sb": "yes", **_COMMON_OPTIONS}
    options = {"print_time": False, "error_on_fail": False}
    cold = ca.nlpsol("flying_robot_nmpc", "ipopt", nlp, {**options, "ipopt": ipopt})
    if jit:
        nlp = str(_compiled_library(cold, Path(cache_dir or _default_cache())))
        cold = ca.nlpsol("flying_robot_nmpc", "ipopt", nlp, {**options, "ipopt": ipopt})
    warm_ipopt = {**ipopt, **_WARM_OPTIONS}
    warm = ca.nlpsol("flying_robot_nmpc", "ipopt", nlp, {**options, "ipopt": warm_ipopt})
    n_x = dyn.STATE_DIM * horizon
    bound = np.r_[np.full(n_x, np.inf), np.full(dyn.ACTION_DIM * horizon, dyn.U_MAX)]
    return _Solvers(cold, warm, _coast_function(horizon, dynamics), ca.DM(-bound), ca.DM(bound))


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


def _coast_function(horizon: int, dynamics: dyn.Dynamics) -> ca.Function:
    """States x_1..x_N under zero thrust: a dynamically consistent cold-start guess."""
    period = dyn.casadi_period(dynamics, dyn.TS, NLP_SUBSTEPS)
    x = ca.SX.sym("x", dyn.STATE_DIM)
    step = ca.Function("step", [x], [period(x, ca.DM.zeros(dyn.ACTION_DIM))[:, -1]])
    return step.mapaccum(horizon)


def _check_observation(observation: np.ndarray) -> np.ndarray:
    """The observation as float64 of shape (8,) or (B, 8); ValueError naming a bad entry."""
    obs = np.asarray(observation, dtype=float)
    if obs.ndim not in (1, 2) or obs.shape[-1] != OBS_DIM:
        raise ValueError(
            f"observation must have shape ({OBS_DIM},) or (B, {OBS_DIM}), got {obs.shape}"
        )
    rows = obs.reshape(-1, OBS_DIM)
    bad = np.argwhere(~np.isfinite(rows))
    if len(bad):
        row, col = bad[0]
        where = f" in row {row}" if obs.ndim == 2 else ""
        raise ValueError(f"observation {OBS_NAMES[col]} is not finite ({rows[row, col]}){where}")
    return obs


def _default_cache() -> Path:
    """``$XDG_CACHE_HOME/cegil_gym/nmpc``, or ``~/.cache/cegil_gym/nmpc``."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "cegil_gym" / "nmpc"


def _nlp_source(solver: ca.Function) -> str:
    """C source of the NLP functions that IPOPT calls, as ``nlpsol`` loads them from a library."""
    gen = ca.CodeGenerator("nmpc.c", {"with_header": False})
    gen.add(solver.oracle())
    for name in _NLP_FUNCTIONS:
        if solver.has_function(name):
            gen.add(solver.get_function(name))
    return gen.dump()


def _compiled_library(solver: ca.Function, cache_dir: Path) -> Path:
    """A shared library of the solver's NLP functions, compiled once per distinct C source.

    The key hashes the generated code, CasADi's version and the compiler flags, so a change
    of any option that alters the NLP gets its own library. Compiling to a temporary name and
    renaming keeps concurrent workers from loading a half-written file.
    """
    code = _nlp_source(solver).encode()
    key = hashlib.sha256(code + ca.__version__.encode() + " ".join(_JIT_CFLAGS).encode())
    library = cache_dir / f"nmpc_{key.hexdigest()[:16]}.so"
    if library.exists():
        return library
    cache_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
        source, built = Path(tmp) / "nmpc.c", Path(tmp) / "nmpc.so"
        source.write_bytes(code)
        subprocess.run(
            ["gcc", *_JIT_CFLAGS, str(source), "-o", str(built), "-lm"],
            check=True,
            capture_output=True,
        )
        built.replace(library)
    return library
