"""The problem API: the registry, the built-in problems and the checks before expert time."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import cegil_gym  # noqa: F401  (registers the problems)
from cegil_gym.problems import (
    Box,
    Problem,
    check_problem,
    list_problems,
    make_problem,
    register_problem,
)
from cegil_gym.specs import PSTLParameter, PSTLSpec
from cegil_gym.stl import parse
from trainers.cegil_dagger import main
from trainers.config import configure


@pytest.mark.parametrize("problem_id", ["FlyingRobot-v0", "AdaptiveCruise-v0"])
def test_the_registered_problems_keep_the_env_contract(problem_id: str) -> None:
    problem = make_problem(problem_id)
    assert problem_id in list_problems() and problem.id == problem_id
    check_problem(problem)
    obs_space, _ = problem.spaces
    assert obs_space.shape == (problem.state_dim + problem.action_dim,)
    assert problem.x0.dim == problem.state_dim == len(problem.state_names)
    assert problem.episode_steps == gym.spec(problem.env_id).max_episode_steps


def test_factory_kwargs_reach_the_env_and_the_expert() -> None:
    literal = make_problem("FlyingRobot-v0", dynamics="paper-literal")
    assert literal.env_kwargs == {"dynamics": "paper-literal"}
    assert literal.make_expert().dynamics == "paper-literal"
    with pytest.raises(ValueError, match="unknown dynamics 'foo'"):
        make_problem("FlyingRobot-v0", dynamics="foo")


def test_unknown_ids_and_paths_name_what_is_missing() -> None:
    with pytest.raises(ValueError, match="unknown problem 'Nope-v0'; registered: "):
        make_problem("Nope-v0")
    with pytest.raises(ValueError, match="cannot import 'no_such_module'"):
        make_problem("no_such_module:factory")
    with pytest.raises(ValueError, match=r"cegil_gym\.flying_robot\.problem has no 'nothing'"):
        make_problem("cegil_gym.flying_robot.problem:nothing")
    with pytest.raises(ValueError, match="already registered"):
        register_problem("FlyingRobot-v0", "cegil_gym.flying_robot.problem:flying_robot")


def test_a_factory_by_import_path_and_by_registration() -> None:
    by_path = make_problem("cegil_gym.adaptive_cruise.problem:adaptive_cruise")
    assert by_path.id == "AdaptiveCruise-v0"
    register_problem("TestCruise-v0", lambda: dataclasses.replace(by_path, id="TestCruise-v0"))
    assert make_problem("TestCruise-v0").id == "TestCruise-v0"
    with pytest.raises(TypeError, match="not a Problem"):
        register_problem("NotAProblem-v0", lambda: 42)
        make_problem("NotAProblem-v0")


def test_problems_reject_inconsistent_sets() -> None:
    robot = make_problem("FlyingRobot-v0")
    outside = Box(np.r_[30.0, robot.x0.low[1:]], np.r_[30.0, robot.x0.high[1:]])
    with pytest.raises(ValueError, match=r"X0 leaves the state box in \['x1'\]"):
        dataclasses.replace(robot, x0=outside)
    with pytest.raises(ValueError, match="one dimension per state"):
        dataclasses.replace(robot, state_names=robot.state_names[:5])
    with pytest.raises(ValueError, match="phase_plane"):
        dataclasses.replace(robot, phase_plane=("x1", "speed"))
    with pytest.raises(ValueError, match=r"control_period 0.25 is not a whole number of trace "
                       r"periods dt = 0.1 \(2.5 of them\)"):  # fmt: skip
        dataclasses.replace(robot, dt=0.1, control_period=0.25)
    assert dataclasses.replace(robot, dt=0.1, control_period=0.3).control_period == 0.3


class _ScalarExpert:
    """Returns one number where the env wants two."""

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.zeros(1), None


def _spec_on(signal: str) -> PSTLSpec:
    return PSTLSpec(
        parse(f"always({signal} <= c)"),
        (PSTLParameter("c", 1.0, 0.0, 2.0, 1),),
        lambda states: {"y": np.linalg.norm(states, axis=-1)},
    )


def test_check_problem_names_what_is_missing() -> None:
    robot = make_problem("FlyingRobot-v0")
    with pytest.raises(ValueError, match=r"expert's action has shape \(1,\), the env's \(2,\)"):
        check_problem(dataclasses.replace(robot, expert=lambda **_: _ScalarExpert()))
    with pytest.raises(ValueError, match=r"the spec's signals give no \['speed'\]"):
        check_problem(dataclasses.replace(robot, spec=_spec_on("speed")))
    with pytest.raises(ValueError, match=r"gymnasium cannot make the env: .*'dynamics'"):
        check_problem(dataclasses.replace(robot, env_id="CartPole-v1"))
    cart_pole = dataclasses.replace(robot, env_id="CartPole-v1", env_kwargs={})
    with pytest.raises(
        ValueError, match=r"needs a Box action space of shape \(m,\), has Discrete\(2\)"
    ):
        check_problem(cart_pole)
    with pytest.raises(ValueError, match=r"'substates' of shape \(4, 6\)"):
        check_problem(dataclasses.replace(robot, dt=0.1))


def test_the_trainer_rejects_a_bad_problem_before_any_expert_time(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["--problem", "cegil_gym.flying_robot.problem:nothing", "--output-dir", str(tmp_path)])
    assert stop.value.code == 2 and "has no 'nothing'" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_problem_settings_are_defaults_that_flags_override() -> None:
    robot = make_problem("FlyingRobot-v0")
    register_problem("CoarseRobot-v0", lambda: dataclasses.replace(robot, settings={"eps": 0.8}))
    config, problem = configure({"problem": "CoarseRobot-v0"})
    assert config.eps == 0.8 and problem.settings == {"eps": 0.8}
    config, _ = configure({"problem": "CoarseRobot-v0", "eps": [0.5, 0.5, 1.0, 0.4, 0.4, 0.2]})
    assert config.eps == [0.5, 0.5, 1.0, 0.4, 0.4, 0.2]
    assert isinstance(problem, Problem)


def test_the_acc_learner_is_its_own_size_and_the_paper_s_a_flag_away() -> None:
    """AdaptiveCruise-v0 trains a 2 x 32 network unless told otherwise; the flying robot keeps
    the paper's (the policy's own); ``--hidden paper`` gives the paper's on either."""
    assert configure({"problem": "AdaptiveCruise-v0"})[0].net_arch == [32, 32]
    assert configure({"problem": "FlyingRobot-v0"})[0].net_arch is None
    paper = configure({"problem": "AdaptiveCruise-v0", "hidden": "paper"})[0]
    assert paper.net_arch == [256] * 6
