"""The training margin (``--margin``: the loop samples X0 inflated on every side) and the
certificate's looks (a certificate that finds violations sends them through fixAndMerge)."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from cegil_gym.errors import ProblemError
from cegil_gym.problems import Box, Problem, make_problem
from cegil_gym.specs import PSTLParameter, PSTLSpec, state_norm_signals
from cegil_gym.stl import parse
from tests.conftest import TINY_RUN
from tests.test_certificate import _second_iteration, _trained_run
from trainers.cegil_dagger import EXIT_CODES, config_from_flags, main
from trainers.certificate import certify
from trainers.evaluate import load_controller
from trainers.evaluate import main as evaluate_main
from trainers.iteration import CERTIFICATE, VALIDATION
from trainers.run import CERTIFICATE_VIOLATED, NEW_DATA, NO_COUNTER_EXAMPLE, Run
from trainers.verify.__main__ import parse_x0


def test_a_box_grows_on_its_free_sides_within_the_state_box() -> None:
    x0 = Box([1.0, -1.0, 0.0], [1.0, 1.0, 4.0])  # the first dimension is fixed
    within = Box([-9.0, -9.0, -0.2], [9.0, 9.0, 9.0])
    grown = x0.inflate(0.1, within)
    assert grown.low.tolist() == [1.0, -1.2, -0.2] and grown.high.tolist() == [1.0, 1.2, 4.4]
    apart = x0.inflate([0.5, 0.25], within)  # one share per free dimension, clipped below
    assert apart.low.tolist() == [1.0, -2.0, -0.2] and apart.high.tolist() == [1.0, 2.0, 5.0]
    same = x0.inflate(0.0, within)
    assert same.low.tobytes() == x0.low.tobytes() and same.high.tobytes() == x0.high.tobytes()
    for bad, message in (([0.1, 0.1, 0.1], "one per free dimension"), (-0.1, ">= 0"),
                         (float("nan"), ">= 0")):  # fmt: skip
        with pytest.raises(ProblemError, match=message):
            x0.inflate(bad, within)


def test_a_problem_with_a_margin_keeps_the_requirement_s_x0() -> None:
    robot = make_problem("FlyingRobot-v0")
    assert robot.with_margin(0) is robot and robot.with_margin([0, 0, 0, 0]) is robot
    training = robot.with_margin(0.05)
    assert training.x0.high == pytest.approx([3.8, 3.8, 2.75, 1.76, 1.76, 0.88])
    assert training.spec is robot.spec and training.x0 is not robot.x0
    with pytest.raises(ProblemError, match=r"theta', 'x1dot', 'x2dot', 'thetadot"):
        robot.with_margin([0.1, 0.1])


@pytest.mark.parametrize(
    ("flag", "message"),
    [("-0.1", "margin must be >= 0"), ("0.1,0.2", "margin = \\[0.1, 0.2\\]: .*free states")],
)
def test_a_bad_margin_exits_2_naming_the_flag(tmp_path, capsys, flag, message) -> None:
    with pytest.raises(SystemExit) as stop:
        main([*TINY_RUN, "--margin", flag, "--output-dir", str(tmp_path)])
    assert stop.value.code == 2
    assert not list(tmp_path.iterdir())  # before any work
    assert re.search(message, capsys.readouterr().err)


def test_margin_0_is_the_loop_before_the_margin(tmp_path: Path) -> None:
    """The tiny run with ``--margin 0`` makes the run the loop made before margins existed:
    its figures as recorded at 468b7f1 (the last commit without them), on this host kind."""
    assert main([*TINY_RUN, "--margin", "0", "--output-dir", str(tmp_path)]) == 4
    (run,) = tmp_path.iterdir()
    report = json.loads((run / "report.json").read_text())
    rows = report["iterations"]
    assert [r["dataset_size"] for r in rows] == [211, 268]
    assert [r["expert_solves"] for r in rows] == [246, 80]
    assert [r["counter_examples"] for r in rows] == [0, 24]
    assert rows[1]["min_robustness"] == pytest.approx(-30.646444626734386, abs=1e-6)
    assert [r["sampled"] for r in rows] == ["X0", "X0"]
    assert (report["certificate"]["violations"], report["certificate"]["samples"]) == (593, 1000)
    assert report["training_x0"] == {**report["x0"], "name": "X0"}


def test_the_margin_finds_and_replays_violations_just_outside_x0(tmp_path: Path) -> None:
    """A planted requirement that only starts outside X0 violate (rho = 6.45 - ||x(0)||: X0's
    farthest corner is at 6.39): the loop on X0 ends "No counter-example found.", the loop
    with a margin finds them in its validation and replays the expert from their traces,
    which adds data outside X0."""
    plain = _trained_run(tmp_path / "plain", 6.45, certificate=0)
    assert _second_iteration(plain)[1] == NO_COUNTER_EXAMPLE
    inflated = _trained_run(tmp_path / "margin", 6.45, certificate=0, margin=0.2)
    x0 = inflated.problem.x0
    assert np.linalg.norm(np.maximum(abs(x0.low), abs(x0.high))) < 6.45
    data, status, work = _second_iteration(inflated)
    assert status == NEW_DATA and work.source == VALIDATION
    starts = work.validated.starts
    assert inflated.paper.training.x0.contains(starts).all() and not x0.contains(starts).all()
    violating = np.linalg.norm(work.validated.starts, axis=1) > 6.45
    assert work.validated.violations == violating.sum() > 0
    added = inflated.paper.states(data.obs[len(inflated.state.dataset) :])
    assert len(added) and not x0.contains(added).all()  # the expert's data outside X0


def planted_problem(threshold: float) -> Problem:
    """The flying robot judged by rho = threshold - ||x(0)||: a share of X0 that no learner
    can fix violates, whatever it does (``--problem tests.test_margin:planted_problem``).
    The second conjunct, which never binds (||x|| <= 40 at t = 0), gives the report a second
    parameter to draw its fronts over."""
    spec = PSTLSpec(
        formula=parse("(y <= s_ov) and eventually[0, tau](y <= 40)"),
        parameters=(PSTLParameter("s_ov", threshold, 0.0, 40.0, 1),
                    PSTLParameter("tau", 1.0, 0.0, 10.0, 1)),
        signals=state_norm_signals,
    )  # fmt: skip
    return dataclasses.replace(make_problem("FlyingRobot-v0"), spec=spec, settings={})


def test_a_run_whose_certificate_finds_violations_does_not_end_no_counter_example(
    tmp_path: Path, capsys
) -> None:
    """3e-4 of X0 violates: the loop's checks miss it, each certificate of 20,000 starts
    finds it; its starts are the next iteration's counter-examples, the next look draws
    fresh starts, and the run ends with the certificate's status, exit 6."""
    flags = [*TINY_RUN, "--problem", "tests.test_margin:planted_problem", "--problem-kwargs",
             '{"threshold": 6.3}', "--k-max", "6", "--certificate", "20000",
             "--certificate-looks", "2", "--budget", "1", "--method", "random",
             "--output-dir", str(tmp_path)]  # fmt: skip
    code = main(flags)
    out = capsys.readouterr().out
    (run,) = tmp_path.iterdir()
    report = json.loads((run / "report.json").read_text())
    looks, rows = report["certificate_looks"], report["iterations"]
    assert looks[0]["violations"] > 0 and looks[0]["seed"] == 12345
    after = next(r for r in rows if r["iteration"] == looks[0]["iteration"] + 1)
    assert after["source"] == CERTIFICATE and after["status"] == NEW_DATA
    assert after["certificate_counter_examples"] == looks[0]["violations"]  # a replay
    assert f"certificate's starts {looks[0]['violations']} cex | " in out
    assert "certificate look 1:" in out and "fixAndMerge" in out
    assert code != EXIT_CODES[NO_COUNTER_EXAMPLE] and NO_COUNTER_EXAMPLE + " (" not in out
    assert all(look["confidence"] == pytest.approx(0.975) for look in looks)
    assert code == EXIT_CODES[CERTIFICATE_VIOLATED] and len(looks) == 2
    assert looks[1]["seed"] == 12346 and looks[1]["violations"] > 0
    assert report["certificate"] == looks[1]
    assert "look 2 of at most 2" in out and "Bonferroni: 95% for the run" in out
    assert out.splitlines()[-2].startswith(CERTIFICATE_VIOLATED)


def test_a_run_on_a_margin_records_both_sets_and_evaluate_judges_either(
    tmp_path: Path, capsys
) -> None:
    """The tiny run with ``--margin 0.05``: report.json records both sets, each iteration
    names the one it sampled, and ``trainers.evaluate --x0 margin`` judges that one."""
    assert main([*TINY_RUN, "--margin", "0.05", "--output-dir", str(tmp_path)]) in (0, 3, 4, 6)
    (directory,) = tmp_path.iterdir()
    report = json.loads((directory / "report.json").read_text())
    robot = make_problem("FlyingRobot-v0")
    inflated = robot.with_margin(0.05).x0
    assert report["config"]["margin"] == 0.05
    assert report["x0"] == {"low": robot.x0.low.tolist(), "high": robot.x0.high.tolist()}
    assert report["training_x0"]["high"] == inflated.high.tolist()
    assert report["training_x0"]["name"] == "X0 + 5%"
    assert {r["sampled"] for r in report["iterations"]} == {"X0 + 5%"}
    capsys.readouterr()
    code = evaluate_main([str(directory), "--x0", "margin", "--samples", "40", "--seed", "7"])
    assert code in (0, 1)
    out = capsys.readouterr().out
    assert "of 40 uniform starts of X0 + 5% violate" in out and "corners of X0 + 5%: " in out
    policy = load_controller(directory / "policy.pt")
    by_hand, _ = certify(policy, robot.with_margin(0.05), 40, seed=7)
    assert f"{by_hand.violations} of 40 uniform starts of X0 + 5%" in out


def test_verify_names_the_margin_s_set() -> None:
    robot = make_problem("FlyingRobot-v0")
    box = parse_x0("margin", robot, 0.05)
    assert box.low.tolist() == robot.with_margin(0.05).x0.low.tolist()
    assert parse_x0("margin", robot).low.tolist() == robot.x0.low.tolist()  # no margin: X0


def test_a_toml_margin_gives_one_share_per_free_coordinate(tmp_path: Path) -> None:
    toml = tmp_path / "run.toml"
    toml.write_text("margin = [0.05, 0.1, 0.05, 0.0]\n[certificate]\nlooks = 2\n")
    config = config_from_flags(["--config", str(toml)])
    assert config.margin == [0.05, 0.1, 0.05, 0.0] and config.certificate.looks == 2
    x0 = make_problem("FlyingRobot-v0").with_margin(config.margin).x0
    assert x0.high == pytest.approx([3.8, 3.8, 2.75, 1.92, 1.76, 0.8])
    assert config_from_flags(["--margin", "0.02"]).margin == 0.02
    assert config_from_flags([]).margin == 0  # the flying robot's default: X0 itself


def test_a_resumed_run_replays_its_last_look_s_violations(tiny_run, tmp_path: Path) -> None:
    """A run stopped after a look that found violations (here: the tiny run's certificate, its
    last iteration marked "No counter-example found.") goes on from them on --resume."""
    directory = Path(shutil.copytree(tiny_run[0], tmp_path / "looked"))
    run = Run.resume(directory, {})
    run.state.history[-1].status = NO_COUNTER_EXAMPLE
    run.save()
    assert Run.resume(directory, {}).status == CERTIFICATE_VIOLATED
    assert main(["--resume", str(directory), "--k-max", "3", "--no-progress"]) in (4, 6)
    rows = json.loads((directory / "report.json").read_text())["iterations"]
    assert rows[-1]["iteration"] == 3 and rows[-1]["source"] == CERTIFICATE
    assert rows[-1]["certificate_counter_examples"] == run.state.certificate.violations
