"""The exceptions of cegil-gym, so that a caller can tell a user's mistake from a failure.

::

    CegilError
    ├── InputError               what a user gave is wrong: the command lines exit 2 with it
    │   ├── ConfigurationError   a setting (flag, TOML key, option of an env, expert,
    │   │   │                    wrapper, falsifier or policy) out of range or unknown
    │   │   ├── MissingExtraError  a setting needs an optional dependency not installed
    │   │   └── PolicyTypeError    --policy names a class that is no BasePolicy
    │   ├── ProblemError         a problem that cannot be made as asked: unknown id or
    │   │   │                    factory, kwargs it rejects, boxes or states that do not
    │   │   │                    fit, an env or expert that breaks the contract
    │   │   └── ProblemTypeError   a factory that does not take the kwargs or returns no Problem
    │   ├── SpecificationError   a malformed STL/PSTL formula or spec (the parser's
    │   │                        STLSyntaxError, the semantics' UnknownNameError)
    │   └── CheckpointError      a run directory, checkpoint or saved policy that is missing,
    │                            cannot be loaded or does not fit its problem
    └── ExpertFailure            the expert's solver failed on a state (the training copes)

``trainers.export.ExportCheckError`` is a CegilError too: an export that does not act as
its policy. Every InputError class also derives from the builtin it replaced (ValueError,
or TypeError, ImportError, KeyError where those were raised), so ``except ValueError`` and
``pytest.raises(ValueError)`` keep working. A bare ValueError or TypeError is left for a
broken internal contract, a bug: the command lines let it through with its traceback.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from cegil_gym.experts.nmpc import Attempt


class CegilError(Exception):
    """The base of every exception cegil-gym raises on purpose."""


class InputError(CegilError):
    """Something a user gave is wrong; the message says what and is meant for that user."""


class ConfigurationError(InputError, ValueError):
    """A setting out of range or unknown: a flag, a TOML key, an option of a component."""


class MissingExtraError(ConfigurationError, ImportError):
    """A setting needs an optional dependency that is not installed (an ImportError, as
    before); the message names the pip extra that installs it."""


class PolicyTypeError(ConfigurationError, TypeError):
    """A policy import path naming something that is no stable_baselines3 BasePolicy
    subclass (a TypeError, as before)."""


class ProblemError(InputError, ValueError):
    """A problem that cannot be made as asked, or that breaks the env contract."""


class ProblemTypeError(ProblemError, TypeError):
    """A problem factory that does not take the kwargs given, or that returns no Problem
    (a TypeError, as before)."""


class SpecificationError(InputError, ValueError):
    """A malformed STL/PSTL formula or parametric spec."""


class CheckpointError(InputError, ValueError):
    """A run directory, checkpoint or saved policy that cannot be used as asked."""


class ClusterError(CegilError, RuntimeError):
    """The Dask cluster the work ran on failed: its scheduler went away, a task killed its
    workers over and over, or it has had no worker for too long. Not the user's input; the
    run's finished iterations are saved and ``--resume`` goes on from them."""


class ExpertFailure(CegilError, RuntimeError):
    """The NLP solver did not solve the NMPC's NLP; carries the observation and every attempt.

    Not an InputError: the training records it (``Problem.expert_failures``) and goes on.
    """

    def __init__(self, observation: np.ndarray, attempts: Sequence[Attempt]) -> None:
        self.observation = np.array(observation, dtype=float)
        self.attempts = tuple(attempts)
        if not self.attempts:
            raise ValueError("ExpertFailure needs the attempts that failed, got none")
        super().__init__(
            f"NMPC solve failed at observation {observation}: "
            + ", ".join(str(a) for a in self.attempts)
        )

    @property
    def status(self) -> str:
        """The NLP solver's return status of the last attempt
        (:meth:`cegil_gym.experts.nmpc.Solver.status`)."""
        return self.attempts[-1].status

    def __reduce__(self) -> tuple[type, tuple[np.ndarray, tuple[Attempt, ...]]]:
        # Rebuild from the constructor's arguments, so the failure crosses process boundaries
        # (joblib workers) instead of breaking the pool.
        return type(self), (self.observation, self.attempts)
