"""The learning side of cegil-gym: grids, the learner, the falsifier and the CEGIL loop.

``trainers.load_policy(path)`` reloads a policy saved by a run (any SB3 policy class).
"""

from typing import Any

__all__ = ["load_policy"]


def __getattr__(name: str) -> Any:
    """``load_policy`` on first use (PEP 562): importing ``trainers.policies`` loads torch and
    stable-baselines3, 300 MB in each worker process that only unpickles a validation batch's
    function (``trainers.certificate``); loky's leak check took that growth for a leak and
    restarted the workers, with a warning in the run's log."""
    if name == "load_policy":
        from trainers.policies import load_policy

        return load_policy
    raise AttributeError(f"module 'trainers' has no attribute {name!r}")
