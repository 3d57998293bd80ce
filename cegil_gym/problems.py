"""Problems: a plant, its requirement and its expert, handed to the generic CEGIL loop.

A :class:`Problem` says everything the loop needs and nothing in ``trainers/`` knows a plant:
rollouts, grids, the falsifier, the certificate and the report all take one. Problems live in
a registry that mirrors Gymnasium's::

    import cegil_gym
    from cegil_gym.problems import make_problem, list_problems, register_problem

    list_problems()                          # ('AdaptiveCruise-v0', 'FlyingRobot-v0', ...)
    problem = make_problem("FlyingRobot-v0", dynamics="paper-literal")   # kwargs go to the factory
    register_problem("MyPlant-v0", "my_package.plant:make_problem")

``python -m trainers.cegil_dagger --problem ID`` takes a registered id, or
``--problem package.module:factory`` for a factory that nobody registered.

The env contract (checked by :func:`check_problem` before any expert time is spent):

* ``env.reset(options={"initial_state": x, "previous_action": u})`` starts from the plant
  state x (shape (n,)) with u_{-1} = u; a vector env takes (N, n) and (N, m);
* the observation is the plant state followed by the previous action, (x, u_{k-1}), so that
  an observation of a counter-example trace is a state to restart the expert from;
* ``info["substates"]`` holds the plant states sampled every ``dt`` seconds: (1, n) after
  reset and (substeps, n) after each step (a vector env adds the batch axis first). The STL
  requirement is judged on that trace.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from cegil_gym.errors import ProblemError, ProblemTypeError
from cegil_gym.specs import PSTLSpec


@dataclass(frozen=True, eq=False)
class Box:
    """An axis-aligned box ``{x : low <= x <= high}``; dimensions with ``low == high`` are fixed.

    :param low: lower corner, shape (d,).
    :param high: upper corner, shape (d,), ``high >= low``.
    """

    low: np.ndarray
    high: np.ndarray

    def __post_init__(self) -> None:
        low = np.array(self.low, dtype=np.float64)
        high = np.array(self.high, dtype=np.float64)
        if low.ndim != 1 or low.shape != high.shape or low.size == 0:
            raise ProblemError(
                f"Box needs low and high of the same shape (d,), got {low.shape} and {high.shape}"
            )
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ProblemError(f"Box bounds must be finite, got low={low}, high={high}")
        bad = np.flatnonzero(low > high)
        if bad.size:
            raise ProblemError(f"Box needs low <= high; violated in dimensions {bad.tolist()}")
        low.flags.writeable = False
        high.flags.writeable = False
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @property
    def dim(self) -> int:
        """Number of dimensions d."""
        return self.low.size

    @property
    def fixed(self) -> np.ndarray:
        """Boolean mask (d,) of the fixed dimensions (``low == high``)."""
        return self.low == self.high

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Which points lie in the (closed) box.

        :param points: shape (..., d).
        :return: boolean mask of shape (...).
        """
        points = check_points(points, self.dim, "points")
        return np.all((points >= self.low) & (points <= self.high), axis=-1)

    def inflate(self, margin: float | Sequence[float] | np.ndarray, within: Box) -> Box:
        """This box grown on both sides of each free dimension by ``margin`` times its side,
        then clipped to ``within``; fixed dimensions stay fixed (a margin of 0 gives the box
        back, to the bit).

        :param margin: one share of the side for every free dimension, or one per free
            dimension, in their order; each >= 0.
        :raises ProblemError: a margin of another length, or one that is negative or not finite.
        """
        free = ~self.fixed
        share = np.asarray(margin, dtype=np.float64)
        if share.ndim > 1 or share.size not in (1, int(free.sum())):
            raise ProblemError(
                f"a margin needs one share or one per free dimension ({int(free.sum())}), "
                f"got {share.size}"
            )
        if not (np.isfinite(share).all() and (share >= 0).all()):
            raise ProblemError(f"a margin needs shares >= 0, got {share.tolist()}")
        grow = np.zeros(self.dim)
        grow[free] = share * (self.high - self.low)[free]
        return Box(
            np.maximum(self.low - grow, within.low), np.minimum(self.high + grow, within.high)
        )


def check_points(points: np.ndarray, dim: int, name: str) -> np.ndarray:
    """Return ``points`` as a float array whose last axis has length ``dim``."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim == 0 or points.shape[-1] != dim:
        raise ValueError(f"{name} must have shape (..., {dim}), got {points.shape}")
    return points


@dataclass(frozen=True)
class Reachability:
    """What a sound reachability analysis of a problem's closed loop needs (``trainers.verify``).

    Both functions must be traceable by JAX (``jax.numpy`` arrays in, written with
    operations that work on them), so that interval and Jacobian inclusions can be taken
    of them; nothing here imports JAX.

    :param substep: ``(state (n,), action (m,)) -> state (n,)`` after ``dt``, the action
        (normalised, inside the action box) held: the env's ``step`` applies it
        ``control_period / dt`` times per period (zero-order hold) and samples the trace
        after each, so its iterates are, to rounding, the env's ``info["substates"]``.
    :param signals: a plant state (n,) -> the spec's signals at it, each a scalar; None:
        the spec's own ``signals`` (which must then take JAX arrays).
    :param x0_sets: further initial sets by name (e.g. a benchmark's published one), as
        ``--x0 NAME`` selects them; ``"training"`` is always the problem's X0.
    :param steps: control periods the tubes cover; None: the episode's.
    """

    substep: Callable[[Any, Any], Any]
    signals: Callable[[Any], Mapping[str, Any]] | None = None
    x0_sets: Mapping[str, Box] = field(default_factory=dict)
    steps: int | None = None


@dataclass(frozen=True)
class Problem:
    """A plant, its PSTL requirement and its expert: everything the CEGIL loop needs.

    :param id: the registry id (a run directory is named after it).
    :param env_id: the Gymnasium id of the plant, which follows the module's env contract.
    :param x0: the initial set X0 (fixed dimensions have ``low == high``).
    :param state_box: the box of the state-space grids (gridFilter, Cover, selectNeigh).
    :param spec: the requirement Phi(p) and p_bar; its signals are computed from states.
    :param expert: ``expert(**env_kwargs)`` builds the expert, any object with SB3's
        ``predict``; an expert that may fail raises one of ``expert_failures``.
    :param dt: sample period (s) of ``info["substates"]``, the trace that Phi is judged on.
    :param control_period: seconds between two actions.
    :param state_names: a name per plant state, for messages and plots.
    :param env_kwargs: keyword arguments of ``gymnasium.make`` (and of ``expert``).
    :param expert_failures: the exceptions of a failed expert solve: the loop leaves such a
        label out and counts it, instead of stopping.
    :param phase_plane: two state names whose paths the report draws, or None.
    :param settings: the trainer's defaults for this plant (fields of
        :class:`trainers.config.Config`, e.g. its epsilon-nets' half sides in its state
        units, one per state); flags and ``--config`` override them.
    :param reachability: the plant's substep and the spec's signals as JAX-traceable
        functions, for ``trainers.verify``; None: the problem cannot be verified.
    """

    id: str
    env_id: str
    x0: Box
    state_box: Box
    spec: PSTLSpec
    expert: Callable[..., Any]
    dt: float
    control_period: float
    state_names: tuple[str, ...]
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    expert_failures: tuple[type[Exception], ...] = ()
    phase_plane: tuple[str, str] | None = None
    settings: Mapping[str, Any] = field(default_factory=dict)
    reachability: Reachability | None = None

    def __post_init__(self) -> None:
        n = len(self.state_names)
        if self.x0.dim != n or self.state_box.dim != n:
            raise ProblemError(
                f"problem {self.id!r}: X0 ({self.x0.dim}-D) and the state box "
                f"({self.state_box.dim}-D) must have one dimension per state {self.state_names}"
            )
        outside = np.flatnonzero(
            (self.x0.low < self.state_box.low) | (self.x0.high > self.state_box.high)
        )
        if outside.size:
            names = [self.state_names[i] for i in outside]
            raise ProblemError(f"problem {self.id!r}: X0 leaves the state box in {names}")
        if not (self.dt > 0 and self.control_period >= self.dt):
            raise ProblemError(
                f"problem {self.id!r}: need 0 < dt <= control_period, got {self.dt} and "
                f"{self.control_period}"
            )
        substeps = self.control_period / self.dt
        if abs(substeps - round(substeps)) > 1e-9 * substeps:
            raise ProblemError(
                f"problem {self.id!r}: control_period {self.control_period} is not a whole "
                f"number of trace periods dt = {self.dt} ({substeps:.6g} of them): the trace "
                "would be sampled on the wrong time axis"
            )
        for name, box in (self.reachability.x0_sets if self.reachability else {}).items():
            if box.dim != n or not (
                (box.low >= self.state_box.low).all() and (box.high <= self.state_box.high).all()
            ):
                raise ProblemError(
                    f"problem {self.id!r}: the initial set {name!r} needs {n} dimensions "
                    "inside the state box"
                )
        if self.phase_plane is not None and not set(self.phase_plane) <= set(self.state_names):
            raise ProblemError(
                f"problem {self.id!r}: phase_plane {self.phase_plane} names no states of "
                f"{self.state_names}"
            )

    @property
    def state_dim(self) -> int:
        """n, the number of plant states."""
        return len(self.state_names)

    @property
    def substeps(self) -> int:
        """Trace samples per control period, ``control_period / dt`` (a whole number)."""
        return round(self.control_period / self.dt)

    @functools.cached_property
    def spaces(self) -> tuple[gym.Space, gym.Space]:
        """The env's (observation space, action space), from one ``gymnasium.make``."""
        env = gym.make(self.env_id, **self.env_kwargs)
        spaces = env.observation_space, env.action_space
        env.close()
        return spaces

    @property
    def action_dim(self) -> int:
        """m, the number of action components (a Box action space of shape (m,))."""
        return int(np.prod(self.spaces[1].shape))

    @property
    def episode_steps(self) -> int:
        """Control steps per episode: the env's registered ``max_episode_steps``."""
        steps = gym.spec(self.env_id).max_episode_steps
        if steps is None:
            raise ProblemError(f"problem {self.id!r}: {self.env_id} has no max_episode_steps")
        return steps

    def with_margin(self, margin: float | Sequence[float]) -> Problem:
        """This problem with X0 inflated by ``margin`` (:meth:`Box.inflate` within the state
        box): the set the CEGIL loop trains and searches on (``--margin``). The requirement's
        X0 is ``self.x0``; a margin of 0 returns this problem itself.

        :raises ProblemError: a margin :meth:`Box.inflate` rejects, naming the free states.
        """
        try:
            x0 = self.x0.inflate(margin, self.state_box)
        except ProblemError as e:
            free = [
                n for n, fixed in zip(self.state_names, self.x0.fixed, strict=True) if not fixed
            ]
            raise ProblemError(f"problem {self.id!r}: {e}; its free states are {free}") from None
        return dataclasses.replace(self, x0=x0) if np.any(np.asarray(margin)) else self

    def make_expert(self) -> Any:
        """A new expert for this plant."""
        return self.expert(**self.env_kwargs)

    def split(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Observations (..., n + m) -> plant states (..., n) and previous actions (..., m)."""
        observations = np.asarray(observations)
        return observations[..., : self.state_dim], observations[..., self.state_dim :]


def margin_label(margin: float | Sequence[float]) -> str:
    """How the iteration line and report.md name X0 inflated by ``margin``.

    >>> margin_label(0.0), margin_label(0.05), margin_label([0.05, 0.1, 0.05, 0.05])
    ('X0', 'X0 + 5%', 'X0 + [5, 10, 5, 5]%')
    """
    shares = np.atleast_1d(np.asarray(margin, dtype=np.float64)) * 100
    if not shares.any():
        return "X0"
    if shares.size == 1:
        return f"X0 + {shares[0]:g}%"
    return f"X0 + [{', '.join(f'{v:g}' for v in shares)}]%"


# -- the registry ----------------------------------------------------------------------------

Factory = Callable[..., Problem]
_REGISTRY: dict[str, Factory | str] = {}


def register_problem(id: str, entry_point: Factory | str) -> None:
    """Register a problem factory under ``id``: a callable, or ``"package.module:function"``
    (imported when the problem is first made, as Gymnasium's entry points are)."""
    if id in _REGISTRY:
        raise ProblemError(f"problem {id!r} is already registered")
    _REGISTRY[id] = entry_point


def list_problems() -> tuple[str, ...]:
    """The registered ids, sorted."""
    return tuple(sorted(_REGISTRY))


def make_problem(id: str, **kwargs: Any) -> Problem:
    """The problem registered as ``id`` or named by ``"package.module:factory"``.

    :param kwargs: passed to the factory (e.g. the flying robot's ``dynamics``).
    :raises ProblemError: an unknown id, with the registered ones, or a factory that cannot
        be imported.
    :raises ProblemTypeError: kwargs the factory does not take, or a factory that returns no
        Problem.
    """
    if id in _REGISTRY:
        entry_point = _REGISTRY[id]
    elif ":" in id:
        entry_point = id
    else:
        raise ProblemError(
            f"unknown problem {id!r}; registered: {', '.join(list_problems())}, or give "
            "package.module:factory"
        )
    factory = _resolve(entry_point) if isinstance(entry_point, str) else entry_point
    try:  # kwargs that do not fit the signature are the user's; a TypeError inside is a bug
        inspect.signature(factory).bind(**kwargs)
    except TypeError as e:
        raise ProblemTypeError(f"problem {id!r}: {e}") from e
    problem = factory(**kwargs)
    if not isinstance(problem, Problem):
        raise ProblemTypeError(
            f"{id}: the factory returned {type(problem).__name__}, not a Problem"
        )
    return problem


def _resolve(path: str) -> Factory:
    module_name, _, attribute = path.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise ProblemError(f"problem {path!r}: cannot import {module_name!r} ({e})") from e
    try:
        return getattr(module, attribute)
    except AttributeError:
        raise ProblemError(f"problem {path!r}: {module_name} has no {attribute!r}") from None


# -- the checks before any expert time -------------------------------------------------------


def check_problem(problem: Problem) -> None:
    """Check the env contract, the spec's signals and the expert's action shape.

    Costs one env reset and step and one expert action, from the lower corner of X0.

    :raises ProblemError: naming the problem and what is missing.
    """
    where = f"problem {problem.id!r} ({problem.env_id})"
    try:
        env = gym.make(problem.env_id, **problem.env_kwargs)
    except (gym.error.Error, TypeError) as e:
        raise ProblemError(f"{where}: gymnasium cannot make the env: {e}") from e
    if not isinstance(env.action_space, gym.spaces.Box) or len(env.action_space.shape) != 1:
        raise ProblemError(
            f"{where}: needs a Box action space of shape (m,), has {env.action_space}"
        )
    n, (m,) = problem.state_dim, env.action_space.shape
    start = problem.x0.low
    try:
        obs, info = env.reset(options={"initial_state": start, "previous_action": np.zeros(m)})
    except (TypeError, ValueError, KeyError) as e:
        raise ProblemError(
            f"{where}: reset(options={{'initial_state', 'previous_action'}}) failed: {e}"
        ) from e
    if np.shape(obs) != (n + m,) or not np.allclose(obs[:n], start):
        raise ProblemError(
            f"{where}: the observation after reset must be the start and the previous action, "
            f"shape ({n + m},); got {np.shape(obs)}: {obs}"
        )
    if np.shape(info.get("substates")) != (1, n):
        raise ProblemError(f"{where}: reset's info needs 'substates' of shape (1, {n})")
    obs, *_, info = env.step(np.zeros(m, dtype=env.action_space.dtype))
    substeps = problem.substeps
    if np.shape(info.get("substates")) != (substeps, n):
        raise ProblemError(
            f"{where}: step's info needs 'substates' of shape ({substeps}, {n}) "
            f"(control_period / dt = {problem.control_period} / {problem.dt})"
        )
    signals = problem.spec.signals(np.tile(start, (2, 1)))
    missing = problem.spec.formula.names - set(problem.spec.names) - set(signals)
    if missing:
        raise ProblemError(f"{where}: the spec's signals give no {sorted(missing)}")
    action, _ = problem.make_expert().predict(obs, deterministic=True)
    if np.shape(action) != (m,):
        raise ProblemError(
            f"{where}: the expert's action has shape {np.shape(action)}, the env's {(m,)}"
        )
