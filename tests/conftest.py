"""Shared fixtures: one small but real training run, reused by the tests that read run dirs."""

from __future__ import annotations

from pathlib import Path

import pytest

TINY_RUN = ["--eps", "1.2", "--budget", "24", "--epochs", "15", "--neigh-budget", "4",
            "--n-jobs", "1", "--no-progress"]  # fmt: skip
"""Trainer flags of a run that takes seconds: 12 expert traces, a short falsification."""


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A finished two-iteration CEGIL run: (its directory, the trainer's exit code)."""
    from trainers.cegil_dagger import main

    output = tmp_path_factory.mktemp("runs")
    code = main([*TINY_RUN, "--k-max", "2", "--output-dir", str(output)])
    (directory,) = output.iterdir()
    return directory, code
