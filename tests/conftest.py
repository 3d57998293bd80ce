"""Shared fixtures: one small but real training run, reused by the tests that read run dirs."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.common import QUICK_TRAINER_FLAGS

TINY_RUN = [*QUICK_TRAINER_FLAGS, "--no-progress"]
"""Trainer flags of a run that takes seconds: 12 expert traces, a short falsification."""


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A finished two-iteration CEGIL run: (its directory, the trainer's exit code)."""
    from trainers.cegil_dagger import main

    output = tmp_path_factory.mktemp("runs")
    code = main([*TINY_RUN, "--output-dir", str(output)])
    (directory,) = output.iterdir()
    return directory, code
