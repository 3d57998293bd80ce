"""``--algorithm bc``: behaviour cloning, one fit to the epsilon-net data, then checked."""

from __future__ import annotations

import json
from pathlib import Path

from tests.conftest import TINY_RUN
from trainers import config
from trainers.cegil_dagger import ALGORITHMS, EXIT_CODES, main
from trainers.run import NEW_DATA, NO_COUNTER_EXAMPLE, NO_NEW_DATA


def test_behaviour_cloning_fits_cegils_first_data_once_then_only_checks(
    tiny_run: tuple[Path, int], tmp_path: Path
) -> None:
    code = main([*TINY_RUN, "--algorithm", "bc", "--output-dir", str(tmp_path)])
    (directory,) = tmp_path.iterdir()
    rows = json.loads((directory / "report.json").read_text())["iterations"]
    cegil_rows = json.loads((tiny_run[0] / "report.json").read_text())["iterations"]
    first, check = rows
    # Iteration 1 is CEGIL's: the same epsilon-net traces, filtered, the same fit.
    assert first["status"] == NEW_DATA and first["dataset_size"] == cegil_rows[0]["dataset_size"]
    assert first["expert_solves"] == cegil_rows[0]["expert_solves"]
    assert first["val_rmse"] == cegil_rows[0]["val_rmse"]
    # Iteration 2 asks the expert nothing and trains nothing: it only says how N_1 fares.
    assert check["expert_solves"] == 0 and check["train_rmse"] is None
    assert check["dataset_size"] == first["dataset_size"] and check["simulations"] > 0
    assert check["status"] == (NO_NEW_DATA if check["source"] else NO_COUNTER_EXAMPLE)
    assert code == EXIT_CODES[check["status"]]


def test_the_configs_algorithm_names_are_the_trainers() -> None:
    """``trainers.config`` checks ``--algorithm`` against names, not the step modules."""
    assert tuple(ALGORITHMS) == config.ALGORITHMS
