"""``python -m trainers.evaluate RUN_DIR``: an independent check of a trained policy.

Simulates the saved policy from N i.i.d. uniform starts of X0 and from every corner of X0, in
batches through the vector env, on ``--n-jobs`` worker processes as the trainer's validation
(the same rho on any count). By default the starts are fresh: drawn from a new seed at each
call (printed, so ``--seed N`` replays them), never the trainer's, so the check is independent
of everything the run saw; ``--seed 12345`` replays the run's own held-out certificate set and
prints the bound the trainer wrote. N and the confidence are the run's certificate's unless
``--samples`` / ``--confidence`` say otherwise. Prints the
certificate (the Clopper-Pearson upper bound on the probability that a start drawn uniformly
from X0 violates Phi(p_bar); not a guarantee for every start), the corners' verdict and the
worst start. Exit code 0 if no start violates, 1 otherwise. ``--policy`` judges another file
of the run's policy: a ``.pt``, or an ``.onnx`` / ``.npz`` export of ``trainers.export``, so that
the certificate is that of the deployed artefact itself. ``--x0 margin`` judges X0 inflated by
the run's ``--margin`` (the set its loop sampled) instead of the requirement's X0.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cegil_gym.deploy import ExportedPolicy
from cegil_gym.errors import CheckpointError
from cegil_gym.executors import local
from cegil_gym.problems import Box, make_problem, margin_label
from cegil_gym.rollout import Policy
from trainers.certificate import HELD_OUT_SEED, Judgement, certify, judge
from trainers.config import CertificateSettings
from trainers.environment import set_torch_threads_to_usable_cores, usable_cores
from trainers.falsify import corners, from_unit
from trainers.policies import judging_form, load_policy
from trainers.state import read_report, run_config


def fresh_seed() -> int:
    """A seed from the OS's entropy, short enough to type back (``--seed``); 1 in 4 billion
    it is the certificate's, and then the output says so (it prints the seed)."""
    return int(np.random.SeedSequence().generate_state(1)[0])


def corner_starts(x0: Box) -> np.ndarray:
    """Every corner of X0 over its free dimensions, (2^d, dim)."""
    return from_unit(x0, corners(int((~x0.fixed).sum())))


def load_controller(path: Path) -> Policy:
    """A saved policy as the trainer judged it: a ``.pt`` in its judging form, an ``.onnx`` or
    ``.npz`` export as it is (:class:`~cegil_gym.deploy.ExportedPolicy`).

    :raises OSError, KeyError, ValueError: no such file, or not a policy.
    """
    return judging_form(load_policy(path)) if path.suffix == ".pt" else ExportedPolicy.load(path)


def worst(judgement: Judgement) -> str:
    """Where the minimum robustness occurred."""
    start = np.array2string(judgement.worst_start, precision=3)
    return f"min robustness {judgement.robustness.min():+.4f} at x0 = {start}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m trainers.evaluate", description=__doc__)
    parser.add_argument("run_dir", type=Path, help="a run directory of trainers.cegil_dagger")
    parser.add_argument(
        "--samples", type=int, help="i.i.d. uniform starts in X0 (default: the run's certificate)"
    )
    parser.add_argument(
        "--seed", type=int,
        help=f"seed of the uniform starts (default: a fresh one, printed; {HELD_OUT_SEED}: the "
        "run's certificate set)",
    )  # fmt: skip
    parser.add_argument(
        "--confidence", type=float, help="1 - delta of the bound (default: the run's)"
    )
    parser.add_argument(
        "--policy", type=Path, help="a .pt, .onnx or .npz policy (default: RUN_DIR/policy.pt)"
    )
    parser.add_argument(
        "--x0", choices=("training", "margin"), default="training",
        help="the starts' set: training, the requirement's X0 (default), or margin, X0 "
        "inflated by the run's --margin, where its loop sampled",
    )  # fmt: skip
    parser.add_argument(
        "--n-jobs", type=int, default=usable_cores(),
        help="worker processes that simulate the batches, one thread each, as the trainer's "
        "validation (default: the cores this process may use)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.n_jobs < 1:
        parser.error(f"--n-jobs must be >= 1, got {args.n_jobs}")
    path = args.policy or args.run_dir / "policy.pt"
    try:
        config = run_config(args.run_dir, read_report(args.run_dir)[1])
    except CheckpointError as e:
        parser.error(str(e))
    try:
        policy = load_controller(path)
    except (OSError, KeyError, ValueError) as e:
        parser.error(f"{path} is no policy: {e}")
    samples = args.samples
    if samples is None:
        samples = config.certificate.samples or CertificateSettings().samples
    confidence = config.certificate.confidence if args.confidence is None else args.confidence
    if samples < 1 or not 0 < confidence < 1:
        parser.error(f"need --samples >= 1 and 0 < --confidence < 1, got {samples}, {confidence}")
    set_torch_threads_to_usable_cores()
    problem = make_problem(config.problem, **config.problem_kwargs)
    drawn_from = "X0"
    if args.x0 == "margin":
        problem, drawn_from = problem.with_margin(config.margin), margin_label(config.margin)
    seed = fresh_seed() if args.seed is None else args.seed
    certificate, uniform = certify(
        policy, problem, samples, confidence=confidence, seed=seed, drawn_from=drawn_from,
        executor=local(args.n_jobs),
    )  # fmt: skip
    at_corners = judge(policy, problem, corner_starts(problem.x0))
    print(f"certificate: {certificate.summary()}")
    print(f"uniform starts: {worst(uniform)}")
    print(f"corners of {drawn_from}: {at_corners.violations} of {len(at_corners.starts)} "
          f"violate; {worst(at_corners)}")  # fmt: skip
    return 0 if certificate.violations == 0 and at_corners.violations == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
