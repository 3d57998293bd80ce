"""The settings of a training run: :class:`Config`, its top-level settings and its sections
(:data:`SECTIONS`), every setting a command-line flag and a TOML key by its flat name."""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np

import cegil_gym  # noqa: F401  (registers the problems)
from cegil_gym.errors import ConfigurationError, ProblemError
from cegil_gym.executors import local_workers
from cegil_gym.problems import Problem, list_problems, make_problem
from trainers.environment import usable_cores
from trainers.falsify import DEFAULT_METHOD, METHODS
from trainers.grid import NET, parse_init_samples

Schedule = Literal["constant", "cosine"]
SCHEDULES: tuple[str, ...] = get_args(Schedule)
"""Learning-rate schedules of :func:`trainers.policies.fit_policy`."""
DEFAULT_NET_ARCH: tuple[int, ...] = (256,) * 6
"""Hidden layers of the paper's network (Section V)."""
ALGORITHMS = ("cegil", "dagger", "bc")
"""The trainer's ``--algorithm`` choices (their step functions: ``trainers.cegil_dagger``)."""

Eps = float | list[float]
"""A half side for every dimension, or one per dimension (in the problem's state units)."""


Hidden = str | list[int]
"""The learner's hidden layer sizes, or the name of a preset of :data:`HIDDEN_PRESETS`."""
HIDDEN_PRESETS: dict[str, list[int]] = {"paper": list(DEFAULT_NET_ARCH)}
"""Named learner sizes: ``paper``, the paper's 6 x 256 ReLU network."""


def parse_hidden(text: str) -> Hidden:
    """The command-line form of :data:`Hidden`: ``"64,64"`` -> [64, 64], ``"paper"`` as is."""
    if text in HIDDEN_PRESETS:
        return text
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"needs layer sizes such as 64,64 or a preset ({', '.join(HIDDEN_PRESETS)}), "
            f"got {text!r}"
        ) from None


def parse_eps(text: str) -> Eps:
    """The command-line form of :data:`Eps`: ``"0.3"`` -> 0.3, ``"2.5,1"`` -> [2.5, 1.0]."""
    values = [float(v) for v in text.split(",")]
    return values[0] if len(values) == 1 else values


@dataclass
class Fit:
    """One ``Train(D)`` fit: how long, how fast and when to stop (``fit``: a new network;
    ``warm_fit``: one that goes on training the previous network)."""

    epochs: int = field(default=150, metadata={"help": "most epochs; a cosine schedule spans them"})
    lr: float = field(default=1e-3, metadata={"help": "Adam learning rate"})
    patience: int = field(default=60, metadata={"help": "early-stopping patience, epochs"})
    schedule: str = field(
        default="cosine",
        metadata={"help": f"the learning rate: {' or '.join(SCHEDULES)} (cosine: from lr down "
                  "to 0 over the epochs)"},
    )  # fmt: skip


@dataclass
class Falsify:
    """The falsifier of each network (Algorithm 2) and the last search before the end."""

    method: str = field(
        default=DEFAULT_METHOD, metadata={"help": f"falsifier: {', '.join(METHODS)}"}
    )
    budget: int = field(default=2000, metadata={"help": "falsification budget, simulations"})
    final_search: int = field(
        default=20_000,
        metadata={"help": "simulations of a last falsification after a clean validation, "
                  "before 'No counter-example found.' (0: none)"},
    )  # fmt: skip


@dataclass
class Validation:
    """Uniform starts a network the falsifier found clean must pass too."""

    starts: int = field(
        default=100_000,
        metadata={
            "help": "i.i.d. uniform starts of X0 that must be clean too before 'No "
            "counter-example found.'; violating ones are counter-examples (0: the paper's loop)"
        },
    )
    stop: bool = field(
        default=True,
        metadata={"help": "end a validation at the first round of four batches (2,048 starts "
                  "each) that holds a violation; a clean one judges every start"},
    )  # fmt: skip


@dataclass
class CertificateSettings:
    """The final network's Clopper-Pearson certificate."""

    samples: int = field(
        default=100_000,
        metadata={"help": "held-out uniform starts of the final certificate (0: none)"},
    )
    confidence: float = field(
        default=0.95, metadata={"help": "confidence 1 - delta of the certificate's bound"}
    )
    looks: int = field(
        default=3,
        metadata={"help": "most certificates of a run: one that finds violations sends their "
                  "traces through fixAndMerge and the loop goes on, the next on fresh starts; "
                  "each look's bound is at confidence 1 - delta / looks (Bonferroni)"},
    )  # fmt: skip


@dataclass
class Workers:
    """Where the run's work goes: processes, a Dask cluster, torch's threads."""

    n_jobs: int = field(
        default_factory=usable_cores,
        metadata={"help": "worker processes for the expert; by default the cores this process "
                  "may use (its CPU affinity and cgroup quota), here"},
    )  # fmt: skip
    scheduler: str | None = field(
        default=None,
        metadata={
            "help": "run the expert's simulations on the Dask cluster at this address "
            "(tcp://host:8786), or 'local[:N]': N worker processes started for the run "
            "(default 2); 'none': joblib's n_jobs, e.g. to resume a run without its cluster"
        },
    )
    torch_threads: int = field(
        default_factory=usable_cores,
        metadata={"help": "torch threads for training (the expert's workers idle meanwhile), "
                  "which the fitted weights do not depend on; by default the cores this "
                  "process may use, here"},
    )  # fmt: skip


SECTIONS: dict[str, tuple[type, dict[str, str]]] = {
    "fit": (Fit, {"epochs": "epochs", "lr": "lr", "patience": "patience",
                  "schedule": "lr_schedule"}),
    "warm_fit": (Fit, {"epochs": "warm_epochs", "lr": "warm_lr", "patience": "warm_patience",
                       "schedule": "warm_schedule"}),
    "falsify": (Falsify, {"method": "method", "budget": "budget", "final_search": "final_search"}),
    "validation": (Validation, {"starts": "validation", "stop": "validation_stop"}),
    "certificate": (CertificateSettings, {"samples": "certificate", "confidence": "confidence",
                                          "looks": "certificate_looks"}),
    "workers": (Workers, {"n_jobs": "n_jobs", "scheduler": "scheduler",
                          "torch_threads": "torch_threads"}),
}  # fmt: skip
"""Each section of :class:`Config`: its class, and each of its fields' flat name (the flag
``--warm-lr`` and the TOML key ``warm_lr`` are ``warm_fit.lr``)."""
FLAT_NAMES: dict[str, tuple[str, str]] = {
    flat: (section, name)
    for section, (_, names) in SECTIONS.items()
    for name, flat in names.items()
}
"""A section field's flat name -> (its section, its name there)."""


@dataclass
class Config:
    """Settings of a run: top-level ones and sections (``config.warm_fit.lr``). Every setting
    is also a command-line flag and a TOML key by its flat name (``--k-max``, ``--warm-lr``);
    TOML also takes the sections as tables (``[warm_fit] lr = 3e-4``)."""

    problem: str = field(
        default="FlyingRobot-v0",
        metadata={"help": "a registered problem id, or package.module:factory"},
    )
    problem_kwargs: dict[str, Any] = field(
        default_factory=dict,
        metadata={"help": "keyword arguments of the problem's factory, JSON, e.g. "
                  '\'{"dynamics": "paper-literal"}\''},
    )  # fmt: skip
    algorithm: str = field(
        default="cegil",
        metadata={"help": "cegil (Algorithms 1-3), dagger or bc (behaviour cloning): baselines"},
    )
    eps: Eps = field(
        default=0.3,
        metadata={"help": "half side of the epsilon-net cells over X0, one or one per state"},
    )
    init_samples: str = field(
        default=NET,
        metadata={"help": "getInitSamples' design: net (the epsilon-net of eps, a product over "
                  "X0's free coordinates) or sobol:N (N scrambled Sobol starts, seeded by the "
                  "run's seed)"},
    )  # fmt: skip
    state_eps: Eps = field(
        default=0.1, metadata={"help": "half side of the state-space grid cells (gridFilter)"}
    )
    fine_eps: Eps = field(
        default=0.1, metadata={"help": "half side of the finer grid of the coverage measure"}
    )
    margin: Eps = field(
        default=0.0,
        metadata={"help": "share of each free side of X0 by which the epsilon-net, the "
                  "falsifier, the validation and the final search reach past X0 on every side "
                  "(clipped to the state box), one or one per free coordinate of X0; the "
                  "certificate still judges X0 (0: X0 itself)"},
    )  # fmt: skip
    settle: int = field(
        default=0,
        metadata={"help": "simNominal ends an expert trace once its last N + 1 states lie within "
                  "one state-grid cell of each other (0: whole episodes, as in the paper; "
                  "FlyingRobot-v0: 2)"},
    )  # fmt: skip
    k_max: int = field(default=15, metadata={"help": "most iterations of Algorithm 1"})
    judging: int = field(
        default=32,
        metadata={
            "help": "held-out uniform starts of X0 on which sigma compares each network's "
            "Pareto front with the expert's (one expert trace each, once per run)"
        },
    )
    neigh_budget: int = field(
        default=128,
        metadata={"help": "selectNeigh: most new nominal traces per iteration "
                  "(FlyingRobot-v0: 256)"},
    )  # fmt: skip
    policy: str = field(
        default="imitation",
        metadata={"help": "learner: imitation, ppo, td3 or package.module:Class"},
    )
    hidden: Hidden | None = field(
        default=None,
        metadata={"help": "the learner's hidden layer sizes, e.g. 64,64, or a preset: paper "
                  "(6 x 256); default: the problem's (AdaptiveCruise-v0: 32,32), else the "
                  "policy's own (imitation: paper)"},
    )  # fmt: skip
    ignore_states: str = field(
        default="",
        metadata={"help": "states the learner does not read, comma-separated names (e.g. "
                  "QuadRotor-v0's x1,x2,x9, which its expert's action does not depend on); "
                  "imitation policy only"},
    )  # fmt: skip
    batch_size: int = field(default=256, metadata={"help": "training minibatch size"})
    warm_start: bool = field(
        default=True, metadata={"help": "continue training the previous network each iteration"}
    )
    dagger_rollouts: int = field(
        default=32, metadata={"help": "dagger: learner rollouts labelled per iteration"}
    )
    dagger_beta: float = field(
        default=0.5, metadata={"help": "dagger: expert share of the mixture, decays as beta^k"}
    )
    seed: int = field(default=0, metadata={"help": "seed of everything random"})
    output_dir: str = field(default="runs", metadata={"help": "where run directories go"})
    progress: bool | None = field(
        default=None,
        metadata={"help": "show progress bars (default: only when stdout is a terminal)"},
    )
    fit: Fit = field(default_factory=Fit)
    warm_fit: Fit = field(
        default_factory=lambda: Fit(epochs=150, lr=3e-4, patience=10, schedule="constant")
    )
    falsify: Falsify = field(default_factory=Falsify)
    validation: Validation = field(default_factory=Validation)
    certificate: CertificateSettings = field(default_factory=CertificateSettings)
    workers: Workers = field(default_factory=Workers)

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any]) -> Config:
        """A config from settings by flat name (``warm_lr``), by section (``{"warm_fit":
        {"lr": ...}}``, as ``report.json`` holds them), or both; the rest at their defaults.

        :raises ConfigurationError: a name that is no setting, or a value :class:`Config`
            rejects.
        """
        flat = flat_settings(settings)
        unknown = sorted(set(flat) - set(setting_names()))
        if unknown:
            raise ConfigurationError(f"unknown settings {unknown}; known: {setting_names()}")
        top = {k: v for k, v in flat.items() if k not in FLAT_NAMES}
        sections = {}
        for f in dataclasses.fields(cls):
            if f.name in SECTIONS:
                names = SECTIONS[f.name][1]
                given = {
                    name: flat[flat_name] for name, flat_name in names.items() if flat_name in flat
                }
                default = f.default_factory()  # type: ignore[misc]
                sections[f.name] = dataclasses.replace(default, **given)
        return cls(**top, **sections)

    def flat(self) -> dict[str, Any]:
        """Every setting by its flat name (the flags' and :meth:`from_settings`' names)."""
        flat = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in SECTIONS
        }
        for section, (_, names) in SECTIONS.items():
            for name, flat_name in names.items():
                flat[flat_name] = getattr(getattr(self, section), name)
        return flat

    def __post_init__(self) -> None:
        if self.problem not in list_problems() and ":" not in self.problem:
            raise ProblemError(
                f"unknown problem {self.problem!r}; registered: {', '.join(list_problems())}, "
                "or give package.module:factory"
            )
        if self.workers.scheduler == "none":  # TOML has no null; a resume may drop the cluster
            self.workers.scheduler = None
        if self.workers.scheduler is not None:
            local_workers(self.workers.scheduler)  # a bad local:N fails here, with the rest
        if self.algorithm not in ALGORITHMS:
            raise ConfigurationError(
                f"algorithm must be one of {ALGORITHMS}, got {self.algorithm!r}"
            )
        net_arch = self.net_arch
        if net_arch is not None and (not net_arch or min(net_arch) < 1):
            raise ConfigurationError(
                f"hidden needs one or more layer sizes >= 1 or a preset "
                f"({', '.join(HIDDEN_PRESETS)}), got {self.hidden!r}"
            )
        _check_flat(self.flat())

    @property
    def net_arch(self) -> list[int] | None:
        """``hidden`` as layer sizes (a preset's), None for the policy's own default.

        :raises ConfigurationError: a preset name that is none of :data:`HIDDEN_PRESETS`.
        """
        if self.hidden is None or isinstance(self.hidden, list):
            return self.hidden
        if self.hidden not in HIDDEN_PRESETS:
            raise ConfigurationError(
                f"hidden preset must be one of {sorted(HIDDEN_PRESETS)}, got {self.hidden!r}"
            )
        return HIDDEN_PRESETS[self.hidden]

    def policy_kwargs(self, state_names: Sequence[str] = ()) -> dict[str, Any]:
        """What :func:`trainers.policies.make_policy` takes besides the spaces.

        :param state_names: the problem's states, whose indices ``ignore_states`` names.
        :raises ConfigurationError: ``ignore_states`` that names no state, or with a policy
            other than ``imitation`` (which alone can leave inputs out).
        """
        kwargs: dict[str, Any] = {} if self.net_arch is None else {"net_arch": self.net_arch}
        ignored = [name for name in self.ignore_states.split(",") if name]
        if ignored:
            unknown = sorted(set(ignored) - set(state_names))
            if unknown:
                raise ConfigurationError(
                    f"ignore_states names {unknown}, which are no states of the problem "
                    f"({', '.join(state_names)})"
                )
            if self.policy != "imitation":
                raise ConfigurationError(
                    f"ignore_states needs the imitation policy, got policy {self.policy!r}"
                )
            kwargs["ignored"] = [list(state_names).index(name) for name in ignored]
        return kwargs


def _check_flat(flat: Mapping[str, Any]) -> None:
    """The range of each setting, named by its flat name (as the user wrote it)."""
    for name in ("lr_schedule", "warm_schedule"):
        if flat[name] not in SCHEDULES:
            raise ConfigurationError(f"{name} must be one of {SCHEDULES}, got {flat[name]!r}")
    if flat["method"] not in METHODS:
        raise ConfigurationError(f"method must be one of {METHODS}, got {flat['method']!r}")
    for name in ("eps", "state_eps", "fine_eps", "lr", "warm_lr"):
        if not np.all(np.asarray(flat[name]) > 0):
            raise ConfigurationError(f"{name} must be > 0, got {flat[name]}")
    parse_init_samples(flat["init_samples"])
    if not np.all(np.asarray(flat["margin"]) >= 0):
        raise ConfigurationError(f"margin must be >= 0, got {flat['margin']}")
    for name in ("seed", "validation", "final_search", "certificate", "settle"):
        if flat[name] < 0:
            raise ConfigurationError(f"{name} must be >= 0, got {flat[name]}")
    if not 0 < flat["confidence"] < 1:
        raise ConfigurationError(f"confidence must lie in (0, 1), got {flat['confidence']}")
    positive = ("k_max", "budget", "certificate_looks", "judging", "neigh_budget", "epochs",
                "patience", "warm_patience", "warm_epochs", "batch_size", "n_jobs",
                "torch_threads")  # fmt: skip
    for name in positive:
        if flat[name] < 1:
            raise ConfigurationError(f"{name} must be >= 1, got {flat[name]}")


def setting_names() -> list[str]:
    """Every setting's flat name, top-level ones first."""
    top = [f.name for f in dataclasses.fields(Config) if f.name not in SECTIONS]
    return top + list(FLAT_NAMES)


def setting_field(name: str) -> dataclasses.Field:
    """The dataclass field of the setting ``name`` (its type, default and help)."""
    if name in FLAT_NAMES:
        section, inner = FLAT_NAMES[name]
        return {f.name: f for f in dataclasses.fields(SECTIONS[section][0])}[inner]
    return {f.name: f for f in dataclasses.fields(Config)}[name]


def flat_settings(settings: Mapping[str, Any]) -> dict[str, Any]:
    """``settings`` with each section's table spread into flat names (``{"warm_fit": {"lr":
    x}}`` -> ``{"warm_lr": x}``), flat names kept; a section's table wins over a flat name.
    No checks: old runs' ``report.json`` configs (all flat) read through it too."""
    flat = {k: v for k, v in settings.items() if not (k in SECTIONS and isinstance(v, Mapping))}
    for section, (_, names) in SECTIONS.items():
        table = settings.get(section)
        if isinstance(table, Mapping):
            for name, value in table.items():
                flat[names.get(name, f"{section}.{name}")] = value
    return flat


_TYPES: dict[str, tuple[type, ...]] = {
    "str": (str,),
    "str | None": (str,),
    "int": (int,),
    "float": (int, float),
    "Eps": (int, float, list),
    "Hidden | None": (str, list),
    "bool": (bool,),
    "bool | None": (bool,),
    "dict[str, Any]": (dict,),
}
_LIST_ITEMS: dict[str, tuple[type, ...]] = {"Eps": (int, float), "Hidden | None": (int,)}
"""What the items of a TOML list must be, for the field types that take a list."""


def load_toml(path: Path) -> dict[str, Any]:
    """Settings from a TOML file by flat name, each key and value checked against
    :class:`Config`.

    Keys may be spelled as the flags are (``k-max`` for ``k_max``), and a section's settings
    may be a table of it (``[warm_fit]`` with ``lr = 3e-4`` is ``warm_lr = 3e-4``).

    :raises ConfigurationError: naming the file, the key, the value and what was expected.
    """
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigurationError(f"{path}: not valid TOML: {e}") from e
    known = setting_names()
    settings = {}
    for key, value in flat_settings(_underscored(raw)).items():
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f"; known: {sorted(known)}"
            raise ConfigurationError(f"{path}: unknown setting {key!r}{hint}")
        kind = str(setting_field(key).type)
        expected = _TYPES[kind]
        # bool is an int to Python, not to a user: epochs = true is a mistake.
        wrong = not isinstance(value, expected) or (
            isinstance(value, bool) and bool not in expected
        )
        if isinstance(value, list):
            items = _LIST_ITEMS[kind]
            wrong = wrong or not all(
                isinstance(v, items) and not isinstance(v, bool) for v in value
            )
        if wrong:
            kinds = " or ".join(t.__name__ for t in expected)
            raise ConfigurationError(
                f"{path}: {key} = {value!r} must be {kinds}, got {type(value).__name__}"
            )
        settings[key] = value
    return settings


def _underscored(table: Mapping[str, Any]) -> dict[str, Any]:
    """TOML keys as Python names (``k-max`` -> ``k_max``), in section tables too."""
    return {
        k.replace("-", "_"): _underscored(v) if isinstance(v, Mapping) else v
        for k, v in table.items()
    }


def json_object(text: str) -> dict[str, Any]:
    """``--problem-kwargs``'s argument: a JSON object, or an error that says where it breaks."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(
            f"not valid JSON: {e.msg} at column {e.colno} of {text!r}"
        ) from e
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"needs a JSON object {{...}}, got {text!r}")
    return value


def configure(settings: Mapping[str, Any]) -> tuple[Config, Problem]:
    """The run's settings and problem: the problem's own defaults (``Problem.settings``, e.g.
    its epsilon-nets in its state units), overridden by ``settings`` (flags, TOML).

    :raises ConfigurationError: ``problem_kwargs`` that is no mapping (``--problem-kwargs`` takes
        any JSON), or a setting :class:`Config` rejects.
    :raises ProblemError: a problem that cannot be made as asked.
    """
    problem_id = settings.get("problem", Config.problem)
    kwargs = settings.get("problem_kwargs", {})
    if not isinstance(kwargs, Mapping):
        raise ConfigurationError(f"problem_kwargs must be a JSON object, got {kwargs!r}")
    problem = make_problem(problem_id, **kwargs)
    config = Config.from_settings({**problem.settings, **flat_settings(settings)})
    try:
        problem.with_margin(config.margin)
    except ProblemError as e:
        raise ConfigurationError(f"margin = {config.margin}: {e}") from None
    return config, problem
