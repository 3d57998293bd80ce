"""``python -m trainers.report RUN_DIR``: judge a run's policy against the expert, draw it.

Writes into RUN_DIR, headless (matplotlib's Agg canvas, no pyplot):

* ``fronts.png``: the paper's Fig. 2 view, the slice s_ov = p_bar of the Pareto fronts over
  (tau_tr, s_st): the expert's False domain shaded, the final learner's front, one front per
  iteration when ``report.json`` holds them (``"front"``, ``"sigma"`` in each iteration);
* ``trajectories.png``: expert and final learner from the same starts, x1-x2 paths and y(t)
  with the thresholds s_st and s_ov of p_bar;
* ``rmse.png``: training and validation RMSE per iteration;
* ``robustness.png``: the learner's rho(Phi(p_bar)) over the certificate's held-out uniform
  starts of X0 (``trainers.certificate``);
* ``report.md``: one page linking them, with sigma and the other key numbers.

The judging starts are the run's epsilon-net of X0 (its first nominal starts), a seeded subset
of at most ``max_starts`` of them: the expert is slow, so its traces are simulated once per run
and cached in ``expert_traces.npz``. The trainer judges each iteration with the same pieces::

    reference = expert_reference(run.dir, run.problem, run.config)  # once, cached
    front = learner_front(run.policy, reference.starts, run.problem.spec, run.config.dynamics)
    row["front"], row["sigma"] = front.to_dict(), similarity_from_fronts(reference.front, front)
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from cegil_gym.rollout import DT, Policy, rollout
from cegil_gym.specs import PSTLSpec
from cegil_gym.stl.mining import ParetoFront, check_monotone, mine_front, similarity_from_fronts
from trainers.certificate import Certificate, certify
from trainers.grid import Box, atomic_write, get_init_samples
from trainers.policies import load_policy

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from trainers.cegil_dagger import Config, Problem

EXPERT_TRACES = "expert_traces.npz"
CERTIFICATE_RHO = "certificate.npz"
"""The final policy's rho from each held-out start, beside report.json's certificate."""
SLICE_PARAMETER = "s_ov"
"""Fig. 2 holds this parameter at its p_bar value ..."""
SLICE_AXES = ("tau_tr", "s_st")
"""... and draws the fronts over these two (x, y)."""
OUTPUT_SIGNAL = "y"
THRESHOLDS = ("s_st", "s_ov")
"""Parameters of p_bar drawn as levels of the output signal y(t)."""
PICTURES = {
    "fronts": "fronts.png",
    "trajectories": "trajectories.png",
    "rmse": "rmse.png",
    "robustness": "robustness.png",
}
RASTER = 400  # pixels per axis of the False-domain raster of Fig. 2
SHOWN_TRAJECTORIES = 8


# -- judging: the trainer calls these ------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ExpertReference:
    """What a learner is judged against: the expert's traces from the judging starts.

    :param starts: the judging starts, (N, 6).
    :param traces: the expert's closed-loop states from each, (T_i, 6) at dt = ``DT``.
    :param front: their Pareto front (:func:`cegil_gym.stl.mining.mine_front` defaults).
    """

    starts: np.ndarray
    traces: list[np.ndarray]
    front: ParetoFront


def judging_starts(x0: Box, eps: float, max_starts: int, seed: int = 0) -> np.ndarray:
    """The epsilon-net of X0 with half side ``eps``, a seeded subset if it has more points.

    :param x0: the initial set.
    :param eps: the run's epsilon.
    :param max_starts: most starts kept (each costs one expert trace, ~0.2 s).
    :param seed: seed of the subset.
    """
    starts = get_init_samples(x0, eps)
    if len(starts) <= max_starts:
        return starts
    keep = np.random.default_rng(seed).choice(len(starts), max_starts, replace=False)
    return starts[np.sort(keep)]


def closed_loop_states(
    policy: Policy, starts: np.ndarray, dynamics: str, batched: bool = True, n_jobs: int = 1
) -> list[np.ndarray]:
    """States (T_i, 6) of ``policy``'s closed loop from each start (batched: the network)."""
    trajectories = rollout(
        policy, starts, batched=batched, n_jobs=n_jobs, env_kwargs={"dynamics": dynamics}
    )
    return [t.states for t in trajectories]


def expert_reference(
    directory: Path, problem: Problem, config: Config, *, max_starts: int = 32, n_jobs: int = 2
) -> ExpertReference:
    """The expert's traces from the run's judging starts (cached in the run) and their front.

    :param directory: the run directory; ``expert_traces.npz`` there is reused when it holds
        the same starts and plant, else (re)written.
    :param problem: the run's problem (X0, spec, expert).
    :param config: the run's settings (eps, dynamics).
    :param max_starts: most judging starts.
    :param n_jobs: worker processes for the expert.
    """
    starts = judging_starts(problem.x0, config.eps, max_starts)
    path = Path(directory) / EXPERT_TRACES
    traces = _load_traces(path, starts, config.dynamics)
    if traces is None:
        expert = problem.expert(config)
        traces = closed_loop_states(expert, starts, config.dynamics, batched=False, n_jobs=n_jobs)
        _save_traces(path, starts, config.dynamics, traces)
    return ExpertReference(starts, traces, mine_front(problem.spec, traces, DT))


def learner_front(
    policy: Policy, starts: np.ndarray, spec: PSTLSpec, dynamics: str = "differential"
) -> ParetoFront:
    """The Pareto front of ``policy``'s traces from ``starts`` (batched rollouts: cheap)."""
    return mine_front(spec, closed_loop_states(policy, starts, dynamics), DT)


def _save_traces(path: Path, starts: np.ndarray, dynamics: str, traces: list[np.ndarray]) -> None:
    lengths = np.array([len(s) for s in traces])
    padded = np.full((len(traces), lengths.max(), traces[0].shape[1]), np.nan)
    for row, states in zip(padded, traces, strict=True):
        row[: len(states)] = states
    with atomic_write(path) as fh:
        np.savez(fh, starts=starts, dynamics=np.array(dynamics), states=padded, lengths=lengths)


def _load_traces(path: Path, starts: np.ndarray, dynamics: str) -> list[np.ndarray] | None:
    """The cached traces if ``path`` holds them for these starts and plant, else None."""
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as data:
        if str(data["dynamics"]) != dynamics or not np.array_equal(data["starts"], starts):
            return None
        return [row[:n] for row, n in zip(data["states"], data["lengths"], strict=True)]


# -- pictures -------------------------------------------------------------------------------


def _figure(ncols: int = 1, width: float = 6.0) -> Figure:
    from matplotlib.figure import Figure  # lazy: the trainer imports this module headless

    return Figure(figsize=(width * ncols, 4.5), layout="constrained")


def plot_fronts(
    path: Path,
    expert: ParetoFront,
    learner: ParetoFront,
    sigma: float,
    value: float,
    history: Sequence[tuple[int, ParetoFront, float | None]] = (),
) -> float:
    """Fig. 2: the slices SLICE_PARAMETER = ``value`` of the expert's and learners' fronts.

    :param path: where the PNG goes.
    :param expert: the expert's front (full box).
    :param learner: the final learner's front, on the same grid.
    :param sigma: sigma of the final learner over the full box.
    :param value: where to slice, a grid value (p_bar's is one by default).
    :param history: (iteration, front, sigma or None) of earlier learners, drawn thinner.
    :return: sigma on the slice (the ratio of the drawn areas).
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    cut = [f.slice(SLICE_PARAMETER, value) for f in (expert, learner)]
    sigma_slice = similarity_from_fronts(*cut)
    ix, iy = (expert.names.index(n) for n in SLICE_AXES)
    xs = np.linspace(expert.low[ix], expert.high[ix], RASTER)
    ys = np.linspace(expert.low[iy], expert.high[iy], RASTER)
    grid = np.zeros((RASTER, RASTER, len(expert.names)))
    grid[..., expert.names.index(SLICE_PARAMETER)] = value
    grid[..., ix], grid[..., iy] = np.meshgrid(xs, ys)

    fig = _figure()
    ax = fig.add_subplot()
    ax.contourf(xs, ys, cut[0].is_false(grid), levels=[0.5, 1.5], colors=["tab:red"], alpha=0.3)
    handles = [Patch(color="tab:red", alpha=0.3, label="False(C), expert")]
    colours = _colours(len(history))
    for (iteration, front, s), colour in zip(history, colours, strict=True):
        false = front.slice(SLICE_PARAMETER, value).is_false(grid)
        ax.contour(xs, ys, false, levels=[0.5], colors=[colour], linewidths=1.0, alpha=0.7)
        label = f"N_{iteration}" + ("" if s is None else f" ($\\sigma$ = {s:.3f})")
        handles.append(Line2D([], [], color=colour, lw=1.0, alpha=0.7, label=label))
    learner_false = cut[1].is_false(grid)
    ax.contourf(xs, ys, learner_false, levels=[0.5, 1.5], colors="none", hatches=["//"])
    ax.contour(xs, ys, learner_false, levels=[0.5], colors=["k"], linewidths=2.0)
    ax.plot(cut[1].points[:, ix], cut[1].points[:, iy], "k.", ms=4, clip_on=False)
    label = f"False(N), final learner ($\\sigma$ = {sigma:.3f}; slice {sigma_slice:.3f})"
    handles.insert(1, Patch(facecolor="none", edgecolor="k", hatch="//", label=label))
    ax.set(
        xlabel=SLICE_AXES[0],
        ylabel=SLICE_AXES[1],
        xlim=(xs[0], xs[-1]),
        ylim=(ys[0], ys[-1]),
        title=f"Pareto fronts at {SLICE_PARAMETER} = {value:g}",
    )
    ax.legend(handles=handles, loc="upper right", fontsize="small")
    fig.savefig(path, dpi=120)
    return sigma_slice


def _colours(n: int) -> list[tuple[float, ...]]:
    from matplotlib import colormaps

    return [colormaps["viridis"](v) for v in np.linspace(0.0, 0.85, n)]


def plot_trajectories(
    path: Path, spec: PSTLSpec, expert: Sequence[np.ndarray], learner: Sequence[np.ndarray]
) -> None:
    """Expert (solid) and learner (dashed) from the same starts: x1-x2 paths and y(t)."""
    fig = _figure(ncols=2)
    paths, outputs = fig.subplots(1, 2)
    colours = _colours(min(len(expert), SHOWN_TRAJECTORIES))
    for c, e, n in zip(colours, expert, learner, strict=False):
        for states, style in ((e, "-"), (n, "--")):
            paths.plot(states[:, 0], states[:, 1], style, color=c, lw=1.2)
            y = spec.signals(states)[OUTPUT_SIGNAL]
            outputs.plot(np.arange(len(y)) * DT, y, style, color=c, lw=1.2)
    paths.plot(0.0, 0.0, "k+", ms=12)
    paths.set(xlabel="x1", ylabel="x2", title="paths: expert solid, learner dashed")
    paths.set_aspect("equal", adjustable="datalim")
    for name in THRESHOLDS:
        outputs.axhline(spec.default[name], color="grey", ls=":", lw=1)
        outputs.annotate(
            f"{name} = {spec.default[name]:g}",
            (0.0, spec.default[name]),
            textcoords="offset points",
            xytext=(2, 2),
            fontsize="small",
        )
    outputs.set(xlabel="t [s]", ylabel=OUTPUT_SIGNAL, title=f"{OUTPUT_SIGNAL}(t) = ||x(t)||")
    fig.savefig(path, dpi=120)


def plot_rmse(path: Path, iterations: Sequence[dict[str, Any]]) -> None:
    """Training and validation RMSE per iteration (untrained iterations are gaps)."""
    k = [r["iteration"] for r in iterations]
    fig = _figure()
    ax = fig.add_subplot()
    for key, label in (("train_rmse", "training"), ("val_rmse", "validation")):
        values = [np.nan if r[key] is None else r[key] for r in iterations]
        ax.plot(k, values, "o-", label=label)
    ax.set(xlabel="iteration k", ylabel="RMSE of the actions", title="imitation error")
    ax.set_xticks(k)
    ax.legend()
    fig.savefig(path, dpi=120)


def plot_robustness(path: Path, robustness: np.ndarray) -> None:
    """Histogram of rho(Phi(p_bar)) of the learner, violations (rho < 0) left of the line."""
    fig = _figure()
    ax = fig.add_subplot()
    ax.hist(robustness, bins=40, color="tab:blue")
    ax.axvline(0.0, color="tab:red", lw=1.5)
    violations = int((robustness < 0).sum())
    ax.set(
        xlabel="rho(Phi(p_bar)) at t = 0",
        ylabel="starts",
        title=f"learner: {violations} violations out of {len(robustness)} starts",
    )
    fig.savefig(path, dpi=120)


# -- the page -------------------------------------------------------------------------------


def write_page(path: Path, title: str, numbers: dict[str, str]) -> None:
    """``report.md``: the key numbers as a table, then every picture."""
    lines = [f"# {title}", "", "| | |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in numbers.items()]
    lines.append("")
    lines += [f"![{name}]({file})\n" for name, file in PICTURES.items()]
    path.write_text("\n".join(lines))


def report(
    directory: Path,
    *,
    max_starts: int = 32,
    samples: int = 10_000,
    n_jobs: int = 2,
) -> dict[str, str]:
    """Judge the run in ``directory``, write its pictures and ``report.md``; the key numbers.

    :param directory: a finished run directory (``report.json``, ``policy.pt``).
    :param max_starts: most judging starts (expert traces, cached).
    :param samples: held-out uniform starts of the certificate, when the run has none.
    :param n_jobs: worker processes for the expert.
    """
    # Imported here: trainers.cegil_dagger may import this module for per-iteration judging.
    from trainers.cegil_dagger import PROBLEMS, Config

    run = json.loads((directory / "report.json").read_text())
    config = Config(**run["config"])
    problem = PROBLEMS[config.env_id]
    policy = load_policy(directory / "policy.pt")
    reference = expert_reference(directory, problem, config, max_starts=max_starts, n_jobs=n_jobs)
    check_monotone(problem.spec, reference.traces, DT)
    learner_traces = closed_loop_states(policy, reference.starts, config.dynamics)
    front = mine_front(problem.spec, learner_traces, DT)
    sigma = similarity_from_fronts(reference.front, front)
    history = [
        (r["iteration"], ParetoFront.from_dict(r["front"]), r.get("sigma"))
        for r in run["iterations"]
        if r.get("front") is not None
    ]
    certificate, robustness = run_certificate(directory, run, policy, problem, config, samples)

    sigma_slice = plot_fronts(
        directory / PICTURES["fronts"],
        reference.front,
        front,
        sigma,
        problem.spec.default[SLICE_PARAMETER],
        history,
    )
    plot_trajectories(
        directory / PICTURES["trajectories"], problem.spec, reference.traces, learner_traces
    )
    plot_rmse(directory / PICTURES["rmse"], run["iterations"])
    plot_robustness(directory / PICTURES["robustness"], robustness)

    last = run["iterations"][-1]
    trained = next(r for r in reversed(run["iterations"]) if r["train_rmse"] is not None)
    numbers = {
        "status": f"{last['status']} (after {last['iteration']} iterations)",
        "sigma(C, N), whole box": f"{sigma:.4f}",
        f"sigma on the slice {SLICE_PARAMETER} = p_bar": f"{sigma_slice:.4f}",
        "vol False(C) / vol False(N)": f"{reference.front.false_volume:.2f} / "
        f"{front.false_volume:.2f}",
        "judging starts (epsilon-net)": f"{len(reference.starts)} (eps = {config.eps})",
        "violations of Phi(p_bar)": f"{certificate.violations} of {certificate.samples:,} "
        f"held-out i.i.d. uniform starts of X0 (seed {certificate.seed}, the starts of "
        "`python -m trainers.evaluate`)",
        "certificate": f"P(violation) <= {certificate.upper_bound:.2e} at "
        f"{100 * certificate.confidence:g}% confidence (Clopper-Pearson): the probability that "
        "a start drawn uniformly from X0 violates Phi(p_bar), not a guarantee for every start",
        "robustness min / 1% / median": f"{certificate.rho_min:+.4f} / "
        f"{certificate.rho_q01:+.4f} / {certificate.rho_median:+.4f}",
        "dataset": f"{last['dataset_size']} samples",
        "RMSE train / val (last training)": " / ".join(
            f"{trained[k]:.4f}" for k in ("train_rmse", "val_rmse")
        ),
    }
    write_page(directory / "report.md", f"Run {directory.name}", numbers)
    return numbers


def run_certificate(
    directory: Path,
    run: dict[str, Any],
    policy: Policy,
    problem: Problem,
    config: Config,
    samples: int,
) -> tuple[Certificate, np.ndarray]:
    """The run's certificate and rho per held-out start; computed here if the run has none."""
    path = Path(directory) / CERTIFICATE_RHO
    if run.get("certificate") and path.exists():
        with np.load(path) as saved:
            return Certificate(**run["certificate"]), saved["robustness"]
    certificate, judgement = certify(
        policy,
        problem.x0,
        problem.spec,
        samples,
        confidence=config.confidence,
        env_kwargs={"dynamics": config.dynamics},
    )
    return certificate, judgement.robustness


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m trainers.report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("run_dir", type=Path, help="a finished run of trainers.cegil_dagger")
    parser.add_argument("--max-starts", type=int, default=32, help="most judging starts")
    parser.add_argument(
        "--samples", type=int, default=10_000, help="certificate starts, if the run has none"
    )
    parser.add_argument("--n-jobs", type=int, default=2, help="worker processes, expert")
    args = parser.parse_args(argv)
    if not (args.run_dir / "report.json").exists() or not (args.run_dir / "policy.pt").exists():
        parser.error(f"{args.run_dir} is not a finished run directory (report.json, policy.pt)")
    # As the run did: more OpenMP threads than free cores made batched rollouts ~20x slower.
    torch.set_num_threads(
        json.loads((args.run_dir / "report.json").read_text())["config"]["torch_threads"]
    )
    numbers = report(
        args.run_dir,
        max_starts=args.max_starts,
        samples=args.samples,
        n_jobs=args.n_jobs,
    )
    for key, value in numbers.items():
        print(f"{key}: {value}")
    print(f"wrote {args.run_dir / 'report.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
