"""The learning side of cegil-gym: grids, the learner, the falsifier and the CEGIL loop.

``trainers.load_policy(path)`` reloads a policy saved by a run (any SB3 policy class).
"""

import os
from typing import Any

__all__ = ["load_policy"]

# torch's OpenMP (libgomp) lets a waiting thread spin 300,000 times before it sleeps, and spins
# less only when its own threads outnumber the cores: another process on them is invisible to
# it. Beside one busy process a first fit then took 3.1x its time alone, with 1,000 spins (the
# count libgomp itself falls back to) 2.2x, and the same alone within 3% (docs/design.md, "Why
# the defaults are what they are"). Read when torch loads: set before, and a user's own wins.
os.environ.setdefault("GOMP_SPINCOUNT", "1000")


def __getattr__(name: str) -> Any:
    """``load_policy`` on first use (PEP 562): importing ``trainers.policies`` loads torch and
    stable-baselines3, 300 MB in each worker process that only unpickles a validation batch's
    function (``trainers.certificate``); loky's leak check took that growth for a leak and
    restarted the workers, with a warning in the run's log."""
    if name == "load_policy":
        from trainers.policies import load_policy

        return load_policy
    raise AttributeError(f"module 'trainers' has no attribute {name!r}")
