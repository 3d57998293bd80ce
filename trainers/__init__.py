"""The learning side of cegil-gym: grids, the learner, the falsifier and the CEGIL loop.

``trainers.load_policy(path)`` reloads a policy saved by a run (any SB3 policy class).
"""

from trainers.policies import load_policy

__all__ = ["load_policy"]
