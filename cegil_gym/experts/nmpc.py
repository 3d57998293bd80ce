"""What the NMPC experts share: SB3's predict row by row, warm starts, failures, pickling.

An expert is an :class:`NMPC` subclass that builds its NLP (:meth:`NMPC._build_solvers`) in
CasADi's ``{x, p, f, g}`` form with p the observation, and says where the NLP keeps its steps
(a :class:`Layout`): that is all the warm start needs to shift a solution by one step, and
the action to read u_0. Two layouts are built in: per-step blocks, states x_1..x_N first and
inputs u_0..u_{N-1} second (:func:`block_layout`, any NLP solver), and stage-wise, as fatrop's
structure detection needs it (:func:`stage_layout`). :func:`build_solvers` makes the cold and
warm solvers, IPOPT's or fatrop's, and compiles them on request.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np

from cegil_gym.envs.plant import Plant
from cegil_gym.errors import ConfigurationError, ExpertFailure
from cegil_gym.interrupts import interrupts_kept

SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "SOLVER_RET_SUCCESS")
"""IPOPT's two successes, and fatrop's (CasADi's unified status: fatrop has no names of its own)."""
NLPSolver = Literal["ipopt", "fatrop"]
NLP_SOLVERS: tuple[NLPSolver, ...] = ("ipopt", "fatrop")
OnFailure = Literal["raise", "flag"]
Guess = Literal["last", "cold", "zero"]
GUESSES: tuple[Guess, ...] = ("last", "cold", "zero")

# IPOPT's warm start needs the shifted multipliers kept close to the bounds, and a small initial
# barrier so that it does not first walk away from the good guess; a cold start does better with
# IPOPT's defaults (fewer iterations from a poor guess), hence two solvers on the same NLP.
_WARM_OPTIONS = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
    "mu_init": 1e-4,
}
# fatrop ignores the multipliers it is given; a small initial barrier and a start kept close to
# the bounds are what its warm start is (docs/design.md, "Experts").
_FATROP_WARM_OPTIONS = {"mu_init": 1e-4, "bound_push": 1e-6, "bound_frac": 1e-6}
# MUMPS' scaling and IPOPT's gradient scaling cost more than they save on this small,
# well-scaled NLP (docs/design.md, "Why the defaults are what they are").
_COMMON_OPTIONS = {"nlp_scaling_method": "none", "mumps_scaling": 0, "mumps_permuting_scaling": 0}
_NLP_FUNCTIONS = ("nlp_f", "nlp_g", "nlp_grad", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")
"""The oracle's derived functions that IPOPT evaluates (what ``generate_dependencies`` emits)."""
_JIT_CFLAGS = ("-O1", "-fPIC", "-shared")
"""-O1: the generated C compiles in less than half -O2's time and runs as fast."""


@dataclass(frozen=True)
class Rung:
    """One retry of a solve that failed: where IPOPT starts again and which options change.

    :param name: how attempts, failures and ``SolveStats.rescues`` name this retry.
    :param guess: the primal start: ``"last"`` the previous attempt's last iterate, ``"cold"``
        the cold start's guess (the expert's: the flying robot's coasting trajectory, the
        ACC's held acceleration), ``"zero"`` every decision variable 0. No multipliers are
        passed, so IPOPT starts its barrier afresh.
    :param ipopt: IPOPT options that replace the cold solver's, as (name, value) pairs
        (hashable: they key the rung's solver, built at the first retry that needs it).
    """

    name: str
    guess: Guess
    ipopt: tuple[tuple[str, Any], ...] = ()


LADDER: tuple[Rung, ...] = (Rung("accept after 4", "cold", (("accept_after_max_steps", 4),)),)
"""IPOPT's default retries. The flying robot's cold solves that fail stall in IPOPT's filter
line search; accepting a trial step after 4 backtracks, from the same coasting guess, rescued
every one that the benchmark met, with the action of a tight solve. The ACC expert gets the
same ladder, which costs nothing until a solve fails (docs/design.md, "Why the defaults are
what they are")."""
FATROP_LADDER: tuple[Rung, ...] = (Rung("ipopt from the last iterate", "last"), *LADDER)
"""The default retries when the cold and warm solves run fatrop: IPOPT from where fatrop
stopped (with the expert's tol and max_iter), then :data:`LADDER`. The first rung rescued the
one fatrop failure that :data:`LADDER` did not (docs/design.md, "Experts")."""


def default_ladder(solver: NLPSolver) -> tuple[Rung, ...]:
    """The retries an expert gets unless told otherwise: :data:`FATROP_LADDER` or
    :data:`LADDER`."""
    return FATROP_LADDER if solver == "fatrop" else LADDER


@dataclass(frozen=True)
class Attempt:
    """One NLP solver call of a solve: ``"warm"``, ``"cold"`` or a rung's name, and its outcome."""

    name: str
    status: str
    iterations: int

    def __str__(self) -> str:
        return f"{self.name} {self.status!r} after {self.iterations} iterations"


@dataclass
class SolveStats:
    """Counters over the expert's solves since construction (``reset`` keeps them).

    :param solves: observations solved, one per row of ``predict`` (retries do not count).
    :param warm_solves: solves started from the shifted previous solution.
    :param iterations: IPOPT iterations summed over the solves, retries included.
    :param failures: solves whose last attempt's status was not success/acceptable.
    :param retried: solves whose first attempt failed, so that the ladder ran.
    :param rescues: how many retried solves each rung solved, by the rung's name.
    :param solve_times: wall time of each solve in seconds, all its attempts, in order.
    :param solve_cpu_times: CPU time of each solve in seconds; on a loaded machine it shows
        the solver's own cost, which the wall time mixes with waiting for a core.
    """

    solves: int = 0
    warm_solves: int = 0
    iterations: int = 0
    failures: int = 0
    retried: int = 0
    rescues: dict[str, int] = field(default_factory=dict)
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

    :param w: the primal solution, per-step blocks as the NLP lays them out.
    :param lam_g: the constraints' multipliers.
    :param lam_x: the variable bounds' multipliers.
    :param next_observation: the observation that this plan predicts for the next step.
    """

    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    next_observation: np.ndarray


@dataclass(frozen=True)
class Layout:
    """Where an NLP keeps its steps: what the warm start shifts, the guess and bounds fill, and
    where the action lies.

    :param x_shift: indices such that ``w[x_shift]`` is the decision vector w one step on
        (receding horizon: every step takes the next one's values, the last keeps its own);
        it shifts the bounds' multipliers too.
    :param g_shift: the same for the constraints, to shift their multipliers.
    :param states: indices of the states x_1..x_N in w, shape (N, n).
    :param inputs: indices of the inputs u_0..u_{N-1} in w, shape (N, m).
    """

    x_shift: np.ndarray
    g_shift: np.ndarray
    states: np.ndarray
    inputs: np.ndarray


def _block_shift(blocks: Sequence[int], horizon: int) -> np.ndarray:
    """Shift indices of concatenated per-step blocks, block j of ``blocks[j] * horizon``
    entries, step-major: each block drops its first step and repeats its last."""
    parts, start = [], 0
    for size in blocks:
        steps = np.arange(start, start + size * horizon).reshape(horizon, size)
        parts.append(np.concatenate([steps[1:], steps[-1:]]).ravel())
        start += size * horizon
    return np.concatenate(parts)


def block_layout(blocks: Sequence[int], g_blocks: Sequence[int], horizon: int) -> Layout:
    """``w = (vec(X), vec(U), ...)``, X of shape (n, N): per-step blocks, states x_1..x_N
    first, inputs u_0..u_{N-1} second (then, say, slacks); ``g`` is per-step blocks too.

    :param blocks: per-step sizes of the decision vector's blocks: (n states, m inputs, ...).
    :param g_blocks: per-step sizes of the constraint blocks.
    """
    n, m = blocks[:2]
    return Layout(
        x_shift=_block_shift(blocks, horizon),
        g_shift=_block_shift(g_blocks, horizon),
        states=np.arange(n * horizon).reshape(horizon, n),
        inputs=n * horizon + np.arange(m * horizon).reshape(horizon, m),
    )


def stage_layout(n_z: int, n_u: int, n_state: int, horizon: int) -> Layout:
    """``w = (z_0, u_0, z_1, u_1, ..., u_{N-1}, z_N)``, fatrop's stage-wise order, with the
    state z_k of n_z entries whose first n_state are the plant's x_k; ``g = (z_0 - start,
    gap_0, ..., gap_{N-1})``, N + 1 blocks of n_z."""
    steps = n_z + np.arange(horizon * (n_u + n_z)).reshape(horizon, n_u + n_z)  # (u_k, z_k+1)
    return Layout(
        x_shift=np.concatenate([steps[0, n_u:], steps[1:].ravel(), steps[-1]]),
        g_shift=_block_shift((n_z,), horizon + 1),
        states=steps[:, n_u : n_u + n_state],
        inputs=steps[:, :n_u],
    )


class Solver:
    """An ``nlpsol`` (IPOPT's or fatrop's) called on NumPy arrays through ``FunctionBuffer``.

    Calling the Function itself converts its eight inputs to DM and its six outputs back, a
    sixth of a warm solve (docs/design.md, "Why the defaults are what they are"); here the
    arrays are the solver's own memory, so the numbers that IPOPT sees and returns are the same
    bit for bit. An input that a call leaves out gets the Function's default, as in a plain
    call. Not reentrant: one process calls its solvers in turn (see :meth:`NMPC.__setstate__`).

    :param function: the ``nlpsol``.
    """

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self._inputs = {
            name: np.zeros(function.nnz_in(i)) for i, name in enumerate(function.name_in())
        }
        self._defaults = {name: function.default_in(i) for i, name in enumerate(function.name_in())}
        self._outputs = {
            name: np.zeros(function.nnz_out(i)) for i, name in enumerate(function.name_out())
        }
        self._buffer, self._evaluate = function.buffer()
        for i, array in enumerate(self._inputs.values()):
            self._buffer.set_arg(i, memoryview(array))
        for i, array in enumerate(self._outputs.values()):
            self._buffer.set_res(i, memoryview(array))

    def __call__(self, **inputs: Any) -> dict[str, np.ndarray]:
        """Solve from ``inputs`` (``x0``, ``p``, bounds, multipliers); a copy of every output."""
        unknown = set(inputs) - set(self._inputs)
        if unknown:
            raise ValueError(f"{self.function.name()} has no input {sorted(unknown)}")
        for name, array in self._inputs.items():
            array[:] = inputs.get(name, self._defaults[name])
        self._evaluate()
        return {name: array.copy() for name, array in self._outputs.items()}

    def stats(self) -> dict[str, Any]:
        """The solver's statistics of the last solve (``return_status``, ``iter_count``, ...)."""
        return self._buffer.stats()

    def status(self) -> str:
        """The last solve's return status: IPOPT's name, or fatrop's success or failure code as
        CasADi's unified status (``"SOLVER_RET_SUCCESS"``, ``"SOLVER_RET_UNKNOWN (fatrop 1)"``)."""
        info = self.stats()
        if isinstance(info["return_status"], str):
            return info["return_status"]
        if info["success"]:
            return info["unified_return_status"]
        return f"{info['unified_return_status']} (fatrop {info['return_status']})"


@dataclass(frozen=True)
class NLPSolvers:
    """The CasADi functions of one configuration and the layout of its NLP.

    :param cold: the NLP solver with its defaults, for a start from ``guess``.
    :param warm: the NLP solver tuned for a start from the shifted previous solution.
    :param guess: observation -> a cold-start decision vector.
    :param lbx: lower bounds of the decision vector (the inputs' box in its input block).
    :param ubx: upper bounds of the decision vector.
    :param lbg: lower bounds of the constraints.
    :param ubg: upper bounds of the constraints.
    :param layout: where the NLP keeps its steps.
    :param plant: the plant, whose affine map between inputs and normalised actions the
        expert inverts.
    :param name: the solvers' CasADi name.
    :param source: the NLP that the ladder's IPOPT reads, as CasADi's dict or a compiled
        library's path (the dict under fatrop, whose library holds fatrop's derivatives).
    :param ipopt: IPOPT's options at the expert's tolerance and iteration limit, which the
        ladder's rungs change (a rung runs IPOPT whichever solver the cold and warm solves use).
    :param solver: the cold and warm solvers' NLP solver.
    :param variants: IPOPT solvers with a rung's options, by those options.
    """

    cold: Solver
    warm: Solver
    guess: Callable[[np.ndarray], np.ndarray]
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    layout: Layout
    plant: Plant
    name: str
    source: dict[str, Any] | str
    ipopt: dict[str, Any]
    solver: NLPSolver
    variants: dict[tuple[tuple[str, Any], ...], Solver] = field(default_factory=dict)

    def with_options(self, options: tuple[tuple[str, Any], ...]) -> Solver:
        """IPOPT with ``options`` changed (IPOPT's cold solver if there are none). Built at
        the first call: building one takes a tenth of a second or more, and most experts never
        retry."""
        if not options and self.solver == "ipopt":
            return self.cold
        if options not in self.variants:
            ipopt = {**self.ipopt, **dict(options)}
            self.variants[options] = Solver(_ipopt(self.name, self.source, ipopt))
        return self.variants[options]

    def first_states_and_input(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x_1 and u_0 of a decision vector."""
        return w[self.layout.states[0]], w[self.layout.inputs[0]]


def build_solvers(
    name: str,
    nlp: dict[str, Any],
    *,
    guess: Callable[[np.ndarray], np.ndarray],
    lbx: np.ndarray,
    ubx: np.ndarray,
    lbg: np.ndarray,
    ubg: np.ndarray,
    layout: Layout,
    plant: Plant,
    tol: float,
    max_iter: int,
    jit: bool,
    cache_dir: str | None,
    solver: NLPSolver = "ipopt",
) -> NLPSolvers:
    """Cold and warm ``solver`` on ``nlp``; with ``jit``, on its functions compiled by gcc.

    fatrop needs ``nlp`` in :func:`stage_layout`'s order, and is told which constraints are
    equalities (``lbg == ubg``).
    """
    source: dict[str, Any] | str = nlp
    ipopt = {"tol": tol, "max_iter": max_iter, "print_level": 0, "sb": "yes", **_COMMON_OPTIONS}
    if solver == "fatrop":
        equality = [bool(e) for e in np.asarray(lbg) == np.asarray(ubg)]
        options = {"tol": tol, "max_iter": max_iter, "print_level": 0}
        warm_options = {**options, **_FATROP_WARM_OPTIONS}
        make: Callable[..., ca.Function] = functools.partial(_fatrop, equality=equality)
    else:
        options, warm_options, make = ipopt, {**ipopt, **_WARM_OPTIONS}, _ipopt
    cold = make(name, source, options)
    if jit:
        source = str(_compiled_library(cold, Path(cache_dir or _default_cache())))
        cold = make(name, source, options)
    return NLPSolvers(
        Solver(cold),
        Solver(make(name, source, warm_options)),
        guess,
        *(np.asarray(b, dtype=float) for b in (lbx, ubx, lbg, ubg)),
        layout=layout,
        plant=plant,
        name=name,
        source=source if solver == "ipopt" else nlp,
        ipopt=ipopt,
        solver=solver,
    )


def _ipopt(name: str, source: dict[str, Any] | str, ipopt: dict[str, Any]) -> ca.Function:
    """IPOPT with these options on the NLP (a CasADi dict, or a compiled library's path)."""
    options = {"print_time": False, "error_on_fail": False, "ipopt": ipopt}
    return ca.nlpsol(name, "ipopt", source, options)


def _fatrop(
    name: str, source: dict[str, Any] | str, fatrop: dict[str, Any], equality: list[bool]
) -> ca.Function:
    """fatrop on a stage-wise NLP, whose structure CasADi detects (``equality`` flags each
    constraint)."""
    options = {
        "print_time": False,
        "error_on_fail": False,
        "structure_detection": "auto",
        "equality": equality,
        "fatrop": fatrop,
    }
    return ca.nlpsol(name, "fatrop", source, options)


def default_nlp_solver() -> NLPSolver:
    """fatrop where this CasADi build has it (it exploits the OCP's stage structure, which
    halves the expert's time in closed loop: docs/design.md, "Experts"), else IPOPT."""
    return "fatrop" if ca.has_nlpsol("fatrop") else "ipopt"


def hold_trajectory(period: ca.Function, horizon: int) -> ca.Function:
    """``(x, u) -> X (n, N)``: the states x_1..x_N under u held throughout, a dynamically
    consistent cold-start guess. ``period`` maps (x, u) to a period's substates."""
    x0, u = ca.SX.sym("x", period.size1_in(0)), ca.SX.sym("u", period.size1_in(1))
    x, states = x0, []
    for _ in range(horizon):
        x = period(x, u)[:, -1]
        states.append(x)
    return ca.Function("hold", [x0, u], [ca.horzcat(*states)])


class NMPC:
    """Base of the NMPC experts: a stateful SB3-style policy that solves one NLP per row.

    Successive solves of one closed loop start from the shifted previous solution, primal and
    dual. A warm start is used only if the observation is the one the previous plan
    predicted, so the action stays a function of the observation; a row of a batch keeps its
    own plan.

    When IPOPT fails, the solve goes down the ``ladder`` (a sequence of :class:`Rung`, default
    :data:`LADDER`): each rung solves the same NLP again from another start or with other
    options, until one succeeds. A solve that succeeds at its first attempt never reaches the
    ladder, so its action does not depend on it. After each :meth:`predict`, ``last_failed``
    (bool, one per row), ``last_attempts`` (each row's tuple of :class:`Attempt`) and
    ``last_status`` (IPOPT's return status of each row's last attempt) describe the solves;
    ``stats`` counts them. A solve that fails at every rung never passes silently: it raises
    :class:`ExpertFailure`, or with ``on_failure="flag"`` returns the last attempt's iterate
    and sets ``last_failed`` for that row (a non-finite iterate raises in both modes, there is
    no action to return).

    A subclass sets ``obs_names`` and implements :meth:`_build_solvers`; its constructor
    passes every argument to :meth:`_configure` as one dict (that dict is what pickles), which
    must hold ``horizon``, ``ladder`` and ``on_failure``; :meth:`_check_config` may check the
    rest.
    """

    obs_names: tuple[str, ...]

    def _configure(self, config: dict[str, Any]) -> None:
        """Check the configuration and set the per-instance state (no solvers)."""
        if config["horizon"] < 1:
            raise ConfigurationError(f"horizon must be >= 1, got {config['horizon']}")
        if config["on_failure"] not in ("raise", "flag"):
            raise ConfigurationError(
                f"on_failure must be 'raise' or 'flag', got {config['on_failure']!r}"
            )
        for rung in config["ladder"]:
            if rung.guess not in GUESSES:
                raise ConfigurationError(
                    f"rung {rung.name!r}: guess must be one of {GUESSES}, got {rung.guess!r}"
                )
        self._check_config(config)
        self._config = config
        self.horizon: int = config["horizon"]
        self.on_failure: OnFailure = config["on_failure"]
        self.stats = SolveStats()
        self.last_failed = np.zeros(0, dtype=bool)
        self.last_attempts: list[tuple[Attempt, ...]] = []
        self._plans: dict[int, _Plan] = {}

    @property
    def solver(self) -> NLPSolver:
        """The NLP solver of the cold and warm solves (the ladder's rungs run IPOPT)."""
        return self._solvers.solver

    @property
    def last_status(self) -> list[str]:
        """The NLP solver's return status of each row's last attempt in the last :meth:`predict`."""
        return [attempts[-1].status for attempts in self.last_attempts]

    def _check_config(self, config: dict[str, Any]) -> None:
        """Raise ``ValueError`` on a subclass's bad arguments (called by :meth:`_configure`)."""

    def _build(self) -> NLPSolvers:
        """The constructor's solvers, deciding ``jit=None`` (auto) once, here.

        Auto compiles where a C compiler is on PATH (:func:`jit_available`) and falls back to
        the interpreted solver, with a warning, when the compiler fails. The decision goes into
        the configuration, so the copies unpickled in workers load the library that this
        build cached instead of deciding (or compiling) again.
        """
        if self._config["jit"] is None:
            self._config["jit"] = jit_available()
            if self._config["jit"]:
                try:
                    return self._build_solvers(**self._solver_config())
                except (OSError, subprocess.CalledProcessError) as e:
                    detail = getattr(e, "stderr", "") or str(e)
                    warnings.warn(
                        f"{type(self).__name__}: compiling the NLP failed, so the expert runs "
                        f"interpreted (slower): {detail.strip():.300}",
                        stacklevel=3,
                    )
                    self._config["jit"] = False
        return self._build_solvers(**self._solver_config())

    def _solver_config(self) -> dict[str, Any]:
        """The constructor arguments that shape the solvers (``on_failure`` and ``ladder`` do
        not: a rung's solver is built at its first use)."""
        return {k: v for k, v in self._config.items() if k not in ("on_failure", "ladder")}

    @classmethod
    def _build_solvers(cls, **solver_config: Any) -> NLPSolvers:
        """The solvers of one configuration (:meth:`_solver_config`)."""
        raise NotImplementedError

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
        """Normalised actions for one observation (d,) or a batch (B, d), solved row by row.

        :param observation: the env's observation, (x, a_prev).
        :param state: recurrent state, unused and passed through (SB3's signature).
        :param episode_start: per-row flags; True drops that row's warm start.
        :param deterministic: unused, the NMPC is deterministic (SB3's signature).
        :return: actions in [-1, 1], float32, shape (m,) or (B, m); and ``state``.
        """
        obs = check_observation(observation, self.obs_names)
        batch = obs.reshape(-1, len(self.obs_names))
        if episode_start is not None:
            starts = np.broadcast_to(np.asarray(episode_start, dtype=bool), (len(batch),))
            for row in np.flatnonzero(starts):
                self._plans.pop(int(row), None)
        actions = np.empty((len(batch), self._solvers.layout.inputs.shape[1]), dtype=np.float32)
        self.last_failed = np.zeros(len(batch), dtype=bool)
        self.last_attempts = []
        for row, ob in enumerate(batch):
            actions[row] = self._solve(row, ob)
        return (actions[0] if obs.ndim == 1 else actions), state

    def _solve(self, row: int, obs: np.ndarray) -> np.ndarray:
        """First optimal normalised action for one observation; updates the plan and stats."""
        solvers = self._solvers
        plan = self._plans.pop(row, None)
        # A plan only helps the step it predicted; elsewhere it could steer IPOPT to another
        # local minimum and make the action depend on the call history.
        if plan is not None and np.allclose(obs, plan.next_observation, rtol=1e-3, atol=1e-3):
            name, solver = "warm", solvers.warm
            layout = solvers.layout
            guess = {
                "x0": plan.w[layout.x_shift],
                "lam_g0": plan.lam_g[layout.g_shift],
                "lam_x0": plan.lam_x[layout.x_shift],
            }
            self.stats.warm_solves += 1
        else:
            name, solver, guess = "cold", solvers.cold, {"x0": solvers.guess(obs)}
        start, start_cpu = time.perf_counter(), time.process_time()
        attempts: list[Attempt] = []
        result = self._attempt(name, solver, obs, guess, attempts)
        for rung in self._config["ladder"]:
            if attempts[-1].status in SUCCESS_STATUSES:
                break
            x0 = result["x"] if rung.guess == "last" else self._guess(rung.guess, obs)
            solver = solvers.with_options(rung.ipopt)
            result = self._attempt(rung.name, solver, obs, {"x0": x0}, attempts)
        self.stats.solve_cpu_times.append(time.process_time() - start_cpu)
        self.stats.solve_times.append(time.perf_counter() - start)
        self.stats.solves += 1
        self.last_attempts.append(tuple(attempts))
        succeeded = attempts[-1].status in SUCCESS_STATUSES
        if len(attempts) > 1:
            self.stats.retried += 1
            if succeeded:
                rescues = self.stats.rescues
                rescues[attempts[-1].name] = rescues.get(attempts[-1].name, 0) + 1

        w = result["x"]
        next_state, control = solvers.first_states_and_input(w)
        action = solvers.plant.action(control)
        if not succeeded:
            self.stats.failures += 1
            self.last_failed[row] = True
            if self.on_failure == "raise" or not np.all(np.isfinite(action)):
                raise ExpertFailure(obs, attempts)
            return np.clip(action, -1.0, 1.0)
        self._plans[row] = _Plan(
            w=w,
            lam_g=result["lam_g"],
            lam_x=result["lam_x"],
            next_observation=np.concatenate([next_state, action]),
        )
        # IPOPT keeps iterates inside the bounds up to its bound relaxation (~1e-8).
        return np.clip(action, -1.0, 1.0)

    def _guess(self, guess: Guess, obs: np.ndarray) -> np.ndarray:
        """The primal start ``"cold"`` (the cold start's guess) or ``"zero"`` for ``obs``."""
        if guess == "zero":
            return np.zeros(len(self._solvers.lbx))
        return self._solvers.guess(obs)

    def _attempt(
        self,
        name: str,
        solver: Solver,
        obs: np.ndarray,
        guess: dict[str, Any],
        attempts: list[Attempt],
    ) -> dict[str, np.ndarray]:
        """One solver call from ``guess``; appends its :class:`Attempt` and counts iterations."""
        s = self._solvers
        with interrupts_kept():
            result = solver(p=obs, lbx=s.lbx, ubx=s.ubx, lbg=s.lbg, ubg=s.ubg, **guess)
        iterations = solver.stats()["iter_count"]
        attempts.append(Attempt(name, solver.status(), iterations))
        self.stats.iterations += iterations
        return result

    def __getstate__(self) -> dict[str, Any]:
        """Pickle the configuration only: CasADi solvers do not pickle, the child rebuilds."""
        return dict(self._config)

    def __setstate__(self, config: dict[str, Any]) -> None:
        # A joblib worker unpickles the expert once per task; building IPOPT's functions takes
        # 0.1-0.6 s, as long as a trace, so a process builds each configuration once.
        # Unpickled copies share solvers, which is safe because a process calls them in turn.
        self._configure(config)
        key = (type(self).__qualname__, *sorted(self._solver_config().items()))
        if key not in _UNPICKLED_SOLVERS:
            _UNPICKLED_SOLVERS[key] = self._build_solvers(**self._solver_config())
        self._solvers = _UNPICKLED_SOLVERS[key]


_UNPICKLED_SOLVERS: dict[tuple, NLPSolvers] = {}
"""Solvers of unpickled experts in this process, by class and configuration."""


def check_observation(observation: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """The observation as float64 of shape (d,) or (B, d); ValueError naming a bad entry."""
    obs = np.asarray(observation, dtype=float)
    d = len(names)
    if obs.ndim not in (1, 2) or obs.shape[-1] != d:
        raise ValueError(f"observation must have shape ({d},) or (B, {d}), got {obs.shape}")
    rows = obs.reshape(-1, d)
    bad = np.argwhere(~np.isfinite(rows))
    if len(bad):
        row, col = bad[0]
        where = f" in row {row}" if obs.ndim == 2 else ""
        raise ValueError(f"observation {names[col]} is not finite ({rows[row, col]}){where}")
    return obs


def jit_available() -> bool:
    """Whether the JIT's C compiler (gcc) is on PATH: the experts' ``jit=None`` compiles then."""
    return shutil.which("gcc") is not None


def _default_cache() -> Path:
    """``$XDG_CACHE_HOME/cegil_gym/nmpc``, or ``~/.cache/cegil_gym/nmpc``."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "cegil_gym" / "nmpc"


def _nlp_source(solver: ca.Function) -> str:
    """C source of the NLP functions that the solver calls, as ``nlpsol`` loads them from a
    library."""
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
            text=True,
        )
        built.replace(library)
    return library
