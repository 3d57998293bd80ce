"""The exception hierarchy of :mod:`cegil_gym.errors` and the builtins it stays compatible with."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from cegil_gym.errors import (
    CegilError,
    CheckpointError,
    ConfigurationError,
    ExpertFailure,
    InputError,
    MissingExtraError,
    PolicyTypeError,
    ProblemError,
    ProblemTypeError,
    SpecificationError,
)
from cegil_gym.executors import local_workers
from cegil_gym.experts.nmpc import Attempt
from cegil_gym.problems import make_problem
from cegil_gym.stl import STLSyntaxError, UnknownNameError, parse
from trainers.export import ExportCheckError


@pytest.mark.parametrize(
    ("error", "builtins"),
    [
        (ConfigurationError, (ValueError,)),
        (MissingExtraError, (ValueError, ImportError)),
        (PolicyTypeError, (ValueError, TypeError)),
        (ProblemError, (ValueError,)),
        (ProblemTypeError, (ValueError, TypeError)),
        (SpecificationError, (ValueError,)),
        (STLSyntaxError, (ValueError,)),
        (UnknownNameError, (ValueError, KeyError)),
        (CheckpointError, (ValueError,)),
    ],
)
def test_user_input_errors_are_input_errors_and_the_builtins_they_replace(error, builtins):
    assert issubclass(error, InputError) and issubclass(error, CegilError)
    for builtin in builtins:
        assert issubclass(error, builtin)


def test_the_specification_errors_of_the_stl_engine():
    assert issubclass(STLSyntaxError, SpecificationError)
    assert issubclass(UnknownNameError, SpecificationError)


@pytest.mark.parametrize("error", [ExpertFailure, ExportCheckError])
def test_failures_are_cegil_errors_not_input_errors(error):
    assert issubclass(error, CegilError) and issubclass(error, RuntimeError)
    assert not issubclass(error, InputError)


def test_expert_failure_keeps_its_old_import_and_crosses_processes():
    from cegil_gym.experts import ExpertFailure as from_experts
    from cegil_gym.experts.nmpc import ExpertFailure as from_nmpc

    assert from_experts is from_nmpc is ExpertFailure
    failure = ExpertFailure(np.zeros(2), [Attempt("cold", "Infeasible_Problem_Detected", 7)])
    copy = pickle.loads(pickle.dumps(failure))
    assert str(copy) == str(failure) and copy.status == "Infeasible_Problem_Detected"


def _reset_outside_the_box() -> None:
    import gymnasium as gym

    env = gym.make("FlyingRobot-v0")
    env.reset(options={"initial_state": np.full(6, 1e6)})


@pytest.mark.parametrize(
    ("cause", "error", "message"),
    [
        (lambda: parse("x >"), STLSyntaxError, "expected"),
        (lambda: make_problem("Nope-v0"), ProblemError, "unknown problem 'Nope-v0'"),
        (lambda: make_problem("FlyingRobot-v0", dynamic="x"), ProblemTypeError, "'dynamic'"),
        (lambda: make_problem("FlyingRobot-v0", dynamics="x"), ProblemError, "unknown dynamics"),
        (_reset_outside_the_box, ProblemError, r"initial_state\[0\] \(x1\) = 1000000.0 is outside"),
        (lambda: local_workers("local:0"), ConfigurationError, "needs N >= 1"),
    ],
)
def test_what_a_user_gets_wrong_raises_its_class(cause, error, message):
    with pytest.raises(error, match=message):
        cause()


def test_a_type_error_inside_a_problem_factory_stays_a_bug(monkeypatch):
    """Only kwargs that the factory's signature refuses are the user's (ProblemTypeError)."""
    from cegil_gym import problems

    def factory(dynamics: str = "differential") -> problems.Problem:
        raise TypeError("boom")

    monkeypatch.setitem(problems._REGISTRY, "Broken-v0", factory)
    with pytest.raises(ProblemTypeError, match="unexpected keyword argument 'speed'"):
        make_problem("Broken-v0", speed=1)
    with pytest.raises(TypeError, match="boom") as raised:
        make_problem("Broken-v0", dynamics="x")
    assert not isinstance(raised.value, CegilError)
