"""``python -m trainers.export RUN_DIR [--format onnx|numpy] [--output PATH]``: deploy a policy.

Writes a run's ``policy.pt`` as an ONNX model (``--format onnx``, the default, ``policy.onnx``)
or as NumPy arrays (``--format numpy``, ``policy.npz``), both run without torch by
:class:`cegil_gym.deploy.ExportedPolicy`. The artefact is checked before it is written, byte for
byte the file that is then written:

1. on every observation of the run's ``dataset.npz``, and on the observations of the torch
   policy's closed loops from :data:`HELD_OUT_LOOPS` uniform starts of X0 that no run saw, its
   action against the torch policy's: max |difference| <= 1e-5, in batches and one
   observation at a time (the path a deployed controller takes);
2. in closed loop from 1,000 uniform starts of X0 (seed :data:`EXPORT_SEED`, not the
   certificate's, so held out from everything the run judged): the same verdict on
   Phi(p_bar) as the torch policy from every start, and rho within 1e-3 + 1e-4 |rho|.

A failed check writes nothing, names the figure (and the start) and exits 1.
``python -m trainers.evaluate RUN_DIR --policy PATH`` then certifies the written file itself.
"""

from __future__ import annotations

import argparse
import io
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from stable_baselines3.common.policies import BasePolicy

from cegil_gym.deploy import OPSET, ExportedPolicy, Network
from cegil_gym.errors import CegilError, CheckpointError
from cegil_gym.problems import Problem, make_problem
from cegil_gym.rollout import rollout
from cegil_gym.stl import violated
from trainers.certificate import judge, uniform_starts
from trainers.dataset import Dataset
from trainers.environment import set_torch_threads_to_usable_cores
from trainers.policies import act, load_policy, network_of
from trainers.state import read_report, run_config
from trainers.storage import atomic_write

FORMATS = {"onnx": ".onnx", "numpy": ".npz"}
"""``--format`` -> the file suffix (which ``ExportedPolicy.load`` and evaluate dispatch on)."""
ACTION_TOLERANCE = 1e-5
"""Max |exported - torch| action on the dataset, well above the ~1e-7 that float32 rounding of
the same matmuls gives."""
RHO_TOLERANCE = 1e-3
"""Max |rho exported - rho torch| in closed loop, plus :data:`RHO_RTOL` x |rho torch|."""
RHO_RTOL = 1e-4
"""The relative part of the closed-loop tolerance (``numpy.isclose``'s form): float32 rounding
differences of ~1e-7 per action grow along a closed loop of hundreds of steps with the size of
the trace (docs/design.md, "Why the defaults are what they are")."""
CLOSED_LOOP_STARTS = 1000
"""Uniform starts of X0 of the closed-loop check (~1 s for both policies)."""
EXPORT_SEED = 31415
"""Seed of the closed-loop check's starts: not the certificate's (12345) nor a run's streams."""
HELD_OUT_LOOPS = 8
"""Closed loops of the torch policy whose observations the action check also takes."""


class ExportCheckError(CegilError, RuntimeError):
    """The exported policy does not act as the torch policy it was made from: a failed
    check, not the user's input (the command exits 1, not 2)."""


def export_bytes(policy: BasePolicy, fmt: str) -> tuple[bytes, ExportedPolicy]:
    """The file of ``policy`` in format ``fmt`` (a key of :data:`FORMATS`), and the adapter
    that runs exactly those bytes."""
    network = network_of(policy)
    if fmt == "onnx":
        data = network.to_onnx()
        return data, ExportedPolicy.from_onnx(data, source="the ONNX export")
    data = network.to_npz()
    return data, ExportedPolicy.from_network(Network.load(io.BytesIO(data)), "the NumPy export")


def check_actions(
    policy: BasePolicy, exported: ExportedPolicy, obs: np.ndarray, one_at_a_time: bool = False
) -> float:
    """Max |exported - torch| action over ``obs`` (N, obs_dim), the exported policy given them
    as one batch or, ``one_at_a_time``, each alone as (obs_dim,).

    :raises ExportCheckError: above :data:`ACTION_TOLERANCE`, with the figure and where.
    """
    if one_at_a_time:
        actions = np.stack([exported.predict(o)[0].reshape(-1) for o in obs])
    else:
        actions = exported.predict(obs)[0]
    difference = np.abs(actions - act(policy, obs)).max(axis=-1)
    worst = int(np.argmax(difference))
    if difference[worst] > ACTION_TOLERANCE:
        raise ExportCheckError(
            f"{exported.source} differs from the torch policy by {difference[worst]:.3e} "
            f"> {ACTION_TOLERANCE:g} at observation {worst} of {len(obs)}: "
            f"{np.array2string(obs[worst], precision=4)}"
        )
    return float(difference[worst])


@dataclass(frozen=True)
class ClosedLoopCheck:
    """The closed-loop agreement of an export with its torch policy.

    :param samples: uniform starts of X0 simulated by both.
    :param seed: seed of the starts.
    :param violations: starts whose closed loop violates Phi(p_bar) (the same for both).
    :param max_rho_difference: max |rho exported - rho torch| over the starts.
    """

    samples: int
    seed: int
    violations: int
    max_rho_difference: float


def rho_tolerance(reference: np.ndarray | float) -> np.ndarray:
    """The largest |rho exported - rho torch| allowed where the torch policy's rho is
    ``reference`` (finite or infinite: an infinite rho must be matched exactly)."""
    return np.nan_to_num(RHO_TOLERANCE + RHO_RTOL * np.abs(reference), posinf=0.0)


def held_out_observations(policy: BasePolicy, problem: Problem) -> np.ndarray:
    """The observations of ``policy``'s closed loops from :data:`HELD_OUT_LOOPS` uniform
    starts of X0 (stream (EXPORT_SEED, 1)): states no run's data holds."""
    starts = uniform_starts(problem.x0, HELD_OUT_LOOPS, np.random.default_rng((EXPORT_SEED, 1)))
    return np.concatenate([t.observations for t in rollout(policy, problem, starts)])


def check_closed_loop(
    policy: BasePolicy,
    exported: ExportedPolicy,
    problem: Problem,
    samples: int = CLOSED_LOOP_STARTS,
    seed: int = EXPORT_SEED,
) -> ClosedLoopCheck:
    """Both policies in closed loop from the same uniform starts of X0.

    :raises ExportCheckError: a start where the verdicts differ or rho differs by more than
        :data:`RHO_TOLERANCE` + :data:`RHO_RTOL` x |rho|, naming it.
    """
    starts = uniform_starts(problem.x0, samples, np.random.default_rng(seed))
    reference = judge(policy, problem, starts).robustness
    robustness = judge(exported, problem, starts).robustness
    # Equal infinities (a window past the trace's end) differ by 0, not NaN.
    difference = np.where(robustness == reference, 0.0, np.abs(robustness - reference))
    tolerance = rho_tolerance(reference)
    excess = difference - tolerance
    flipped = np.flatnonzero(violated(robustness) != violated(reference))
    bad = flipped[0] if flipped.size else int(np.argmax(excess))
    if flipped.size or excess[bad] > 0:
        raise ExportCheckError(
            f"in closed loop from start {bad} of {samples} (seed {seed}), x0 = "
            f"{np.array2string(starts[bad], precision=4)}: rho {robustness[bad]:+.6f} with "
            f"{exported.source}, {reference[bad]:+.6f} with the torch policy "
            + (
                f"(the verdict on Phi(p_bar) differs at {flipped.size} starts)"
                if flipped.size
                else f"(|difference| {difference[bad]:.3e} > {tolerance[bad]:.3e})"
            )
        )
    return ClosedLoopCheck(samples, seed, int(violated(reference).sum()), float(difference.max()))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m trainers.export",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("run_dir", type=Path, help="a run directory of trainers.cegil_dagger")
    parser.add_argument("--format", choices=FORMATS, default="onnx", help="default: onnx")
    parser.add_argument("--output", type=Path, help="default: RUN_DIR/policy.onnx or .npz")
    args = parser.parse_args(argv)
    output = args.output or args.run_dir / f"policy{FORMATS[args.format]}"
    if output.suffix != FORMATS[args.format]:
        parser.error(f"--format {args.format} writes a {FORMATS[args.format]} file, not {output}")
    try:
        config = run_config(args.run_dir, read_report(args.run_dir)[1])
    except CheckpointError as e:
        parser.error(str(e))
    try:
        policy = load_policy(args.run_dir / "policy.pt")
        dataset = Dataset.load(args.run_dir / "dataset.npz")
    except (OSError, KeyError, ValueError) as e:
        parser.error(f"{args.run_dir} is not a finished run directory: {e}")
    set_torch_threads_to_usable_cores()
    problem = make_problem(config.problem, **config.problem_kwargs)
    data, exported = export_bytes(policy, args.format)
    what = f"ONNX (opset {OPSET})" if args.format == "onnx" else "NumPy"
    try:
        difference = check_actions(policy, exported, dataset.obs)
        print(
            f"actions: max |{what} - torch| = {difference:.2e} over the {len(dataset):,} "
            f"observations of dataset.npz (tolerance {ACTION_TOLERANCE:g})"
        )
        held_out = held_out_observations(policy, problem)
        batched = check_actions(policy, exported, held_out)
        single = check_actions(policy, exported, held_out, one_at_a_time=True)
        print(
            f"actions: max |{what} - torch| = {max(batched, single):.2e} over the "
            f"{len(held_out):,} observations of {HELD_OUT_LOOPS} closed loops from held-out "
            "starts, in a batch and one at a time"
        )
        loop = check_closed_loop(policy, exported, problem)
    except ExportCheckError as e:
        print(f"export failed, nothing written: {e}", file=sys.stderr)
        return 1
    print(
        f"closed loop: the same verdict on Phi(p_bar) as the torch policy from all "
        f"{loop.samples:,} uniform starts of X0 (seed {loop.seed}; {loop.violations} violate), "
        f"max |rho difference| = {loop.max_rho_difference:.2e} "
        f"(tolerance {RHO_TOLERANCE:g} + {RHO_RTOL:g} |rho|)"
    )
    with atomic_write(output) as fh:
        fh.write(data)
    print(f"wrote {output} ({what}, {len(data) / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
