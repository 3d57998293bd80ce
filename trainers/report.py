"""``python -m trainers.report RUN_DIR``: judge a run's policy against the expert, draw it.

Writes into RUN_DIR, headless (matplotlib's Agg canvas, no pyplot):

* ``fronts.png``: the paper's Fig. 2 view, the Pareto fronts over the spec's last two
  parameters, the others held at p_bar (for the flying robot: over (tau_tr, s_st) at s_ov =
  15): the expert's False domain shaded, the final learner's front, one front per iteration
  when ``report.json`` holds them (``"front"``, ``"sigma"`` in each iteration);
* ``trajectories.png``: expert and final learner from the same starts: the problem's phase
  plane (x1-x2 for the flying robot) and each signal of the spec over time, with the p_bar
  levels the formula compares it with;
* ``rmse.png``: training and validation RMSE per iteration;
* ``robustness.png``: the learner's rho(Phi(p_bar)) over the certificate's held-out uniform
  starts of X0 (``trainers.certificate``);
* ``report.md``: one page linking them, with sigma and the other key numbers.

The numbers and pictures come from :func:`trainers.judging.judge_run` (the final network
against the expert, on the judging starts every run shares) and the run's typed iteration
records; this module only draws and writes.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cegil_gym.errors import CheckpointError, InputError, SpecificationError
from cegil_gym.executors import Executor, connect
from cegil_gym.problems import Problem, margin_label
from cegil_gym.specs import PSTLSpec
from cegil_gym.stl.mining import ParetoFront, similarity_from_fronts
from cegil_gym.stl.semantics import violated
from cegil_gym.stl.syntax import Formula, Predicate, Var
from trainers.environment import set_torch_threads_to_usable_cores, usable_cores
from trainers.iteration import IterationReport
from trainers.judging import JUDGING_SEED, RunJudgement, judge_run
from trainers.state import read_report

if TYPE_CHECKING:
    from matplotlib.figure import Figure

PICTURES = {
    "fronts": "fronts.png",
    "trajectories": "trajectories.png",
    "rmse": "rmse.png",
    "robustness": "robustness.png",
}
RASTER = 400  # pixels per axis of the False-domain raster of Fig. 2
SHOWN_TRAJECTORIES = 8


# -- pictures -------------------------------------------------------------------------------


def _figure(ncols: int = 1, width: float = 6.0) -> Figure:
    from matplotlib.figure import Figure  # lazy: the trainer imports this module headless

    return Figure(figsize=(width * ncols, 4.5), layout="constrained")


def front_axes(spec: PSTLSpec) -> tuple[tuple[str, ...], tuple[str, str]]:
    """Fig. 2's layout: the parameters held at p_bar and the two drawn (the last two)."""
    if len(spec.names) < 2:
        raise SpecificationError(f"drawing a front needs two parameters, the spec has {spec.names}")
    return spec.names[:-2], (spec.names[-2], spec.names[-1])


def plot_fronts(
    path: Path,
    spec: PSTLSpec,
    expert: ParetoFront,
    learner: ParetoFront,
    sigma: float,
    history: Sequence[tuple[int, ParetoFront, float | None]] = (),
) -> float:
    """Fig. 2: the expert's and learners' fronts over the spec's last two parameters, the
    others held at p_bar (the slice; none for a two-parameter spec).

    :param path: where the PNG goes.
    :param spec: the requirement, whose parameters name the axes.
    :param expert: the expert's front (full box).
    :param learner: the final learner's front, on the same grid.
    :param sigma: sigma of the final learner over the full box.
    :param history: (iteration, front, sigma or None) of earlier learners, drawn thinner.
    :return: sigma on the slice (the ratio of the drawn areas).
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    held, axes = front_axes(spec)

    def cut(front: ParetoFront) -> ParetoFront:
        for name in held:
            front = front.slice(name, spec.default[name])
        return front

    cuts = [cut(f) for f in (expert, learner)]
    sigma_slice = similarity_from_fronts(*cuts)
    ix, iy = (expert.names.index(n) for n in axes)
    xs = np.linspace(expert.low[ix], expert.high[ix], RASTER)
    ys = np.linspace(expert.low[iy], expert.high[iy], RASTER)
    grid = np.zeros((RASTER, RASTER, len(expert.names)))
    for name in held:
        grid[..., expert.names.index(name)] = spec.default[name]
    grid[..., ix], grid[..., iy] = np.meshgrid(xs, ys)

    fig = _figure()
    ax = fig.add_subplot()
    ax.contourf(xs, ys, cuts[0].is_false(grid), levels=[0.5, 1.5], colors=["tab:red"], alpha=0.3)
    handles = [Patch(color="tab:red", alpha=0.3, label="False(C), expert")]
    colours = _colours(len(history))
    for (iteration, front, s), colour in zip(history, colours, strict=True):
        false = cut(front).is_false(grid)
        ax.contour(xs, ys, false, levels=[0.5], colors=[colour], linewidths=1.0, alpha=0.7)
        if iteration in _labelled(history):
            label = f"N_{iteration}" + ("" if s is None else f" ($\\sigma$ = {s:.3f})")
            handles.append(Line2D([], [], color=colour, lw=1.0, alpha=0.7, label=label))
    if len(history) > 1:  # the iteration of every other contour, read off its colour
        from matplotlib import colormaps
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import ListedColormap, Normalize

        ks = [k for k, _, _ in history]
        drawn = ListedColormap(colormaps["viridis"](np.linspace(0.0, 0.85, 256)))  # _colours'
        scale = ScalarMappable(Normalize(min(ks), max(ks)), drawn)
        fig.colorbar(scale, ax=ax, label="iteration k", shrink=0.8)
    learner_false = cuts[1].is_false(grid)
    ax.contourf(xs, ys, learner_false, levels=[0.5, 1.5], colors="none", hatches=["//"])
    ax.contour(xs, ys, learner_false, levels=[0.5], colors=["k"], linewidths=2.0)
    ax.plot(cuts[1].points[:, ix], cuts[1].points[:, iy], "k.", ms=4, clip_on=False)
    label = f"False(N), final learner ($\\sigma$ = {sigma:.3f}; slice {sigma_slice:.3f})"
    handles.insert(1, Patch(facecolor="none", edgecolor="k", hatch="//", label=label))
    where = ", ".join(f"{name} = {spec.default[name]:g}" for name in held)
    ax.set(
        xlabel=axes[0],
        ylabel=axes[1],
        xlim=(xs[0], xs[-1]),
        ylim=(ys[0], ys[-1]),
        title=f"Pareto fronts at {where}" if held else "Pareto fronts",
    )
    ax.legend(handles=handles, loc="upper right", fontsize="small")
    fig.savefig(path, dpi=120)
    return sigma_slice


def _labelled(history: Sequence[tuple[int, ParetoFront, float | None]]) -> set[int]:
    """The iterations the legend names: the first, the best (lowest sigma) and the last, so
    that it stays readable after any number of iterations."""
    if not history:
        return set()
    judged = [(s, k) for k, _, s in history if s is not None]
    best = {min(judged)[1]} if judged else set()
    return {history[0][0], history[-1][0], *best}


def _colours(n: int) -> list[tuple[float, ...]]:
    from matplotlib import colormaps

    return [colormaps["viridis"](v) for v in np.linspace(0.0, 0.85, n)]


def thresholds(formula: Formula, signal: str) -> set[str]:
    """The parameters that ``formula`` compares ``signal`` with directly (``y <= s_ov``)."""
    found: set[str] = set()
    stack: list[Any] = [formula]
    while stack:
        node = stack.pop()
        if isinstance(node, Predicate):
            sides = {node.left, node.right}
            if Var(signal) in sides:
                found |= {v.name for v in sides if isinstance(v, Var) and v.name != signal}
        elif dataclasses.is_dataclass(node):
            stack += [getattr(node, f.name) for f in dataclasses.fields(node)]
    return found


def plot_trajectories(
    path: Path, problem: Problem, expert: Sequence[np.ndarray], learner: Sequence[np.ndarray]
) -> None:
    """Expert (solid) and learner (dashed) from the same starts: the problem's phase plane,
    then each of the spec's signals over time with the p_bar levels it is compared with."""
    spec = problem.spec
    names = list(spec.signals(expert[0]))
    panels = ([problem.phase_plane] if problem.phase_plane else []) + names
    fig = _figure(ncols=len(panels))
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    colours = _colours(min(len(expert), SHOWN_TRAJECTORIES))
    for c, e, n in zip(colours, expert, learner, strict=False):
        for states, style in ((e, "-"), (n, "--")):
            signals = spec.signals(states)
            for ax, panel in zip(axes, panels, strict=True):
                if isinstance(panel, tuple):
                    i, j = (problem.state_names.index(name) for name in panel)
                    ax.plot(states[:, i], states[:, j], style, color=c, lw=1.2)
                else:
                    y = signals[panel]
                    ax.plot(np.arange(len(y)) * problem.dt, y, style, color=c, lw=1.2)
    for ax, panel in zip(axes, panels, strict=True):
        if isinstance(panel, tuple):
            ax.set(xlabel=panel[0], ylabel=panel[1], title="paths: expert solid, learner dashed")
            ax.set_aspect("equal", adjustable="datalim")
            continue
        for name in sorted(thresholds(spec.formula, panel)):
            ax.axhline(spec.default[name], color="grey", ls=":", lw=1)
            ax.annotate(
                f"{name} = {spec.default[name]:g}",
                (0.0, spec.default[name]),
                textcoords="offset points",
                xytext=(2, 2),
                fontsize="small",
            )
        ax.set(xlabel="t [s]", ylabel=panel, title=f"{panel}(t): expert solid, learner dashed")
    fig.savefig(path, dpi=120)


def plot_rmse(path: Path, iterations: Sequence[IterationReport]) -> None:
    """Training and validation RMSE per iteration (untrained iterations are gaps)."""
    k = [r.iteration for r in iterations]
    fig = _figure()
    ax = fig.add_subplot()
    for key, label in (("train_rmse", "training"), ("val_rmse", "validation")):
        values = [np.nan if getattr(r, key) is None else getattr(r, key) for r in iterations]
        ax.plot(k, values, "o-", label=label)
    ax.set(xlabel="iteration k", ylabel="RMSE of the actions", title="imitation error")
    ax.set_xticks(k)
    ax.legend()
    fig.savefig(path, dpi=120)


def plot_robustness(path: Path, robustness: np.ndarray) -> None:
    """Histogram of rho(Phi(p_bar)) of the learner, violations (rho < 0) left of the line.

    Only finite rho have a bin; the title counts the others (NaN: a non-finite signal or an
    episode that left the state box; +-inf: a formula whose window saw no sample)."""
    fig = _figure()
    ax = fig.add_subplot()
    finite = np.isfinite(robustness)
    ax.hist(robustness[finite], bins=40, color="tab:blue")
    ax.axvline(0.0, color="tab:red", lw=1.5)
    violations = int(violated(robustness).sum())
    unbinned = "" if finite.all() else f", {int((~finite).sum())} not finite (not drawn)"
    ax.set(
        xlabel="rho(Phi(p_bar)) at t = 0",
        ylabel="starts",
        title=f"learner: {violations} violations out of {len(robustness)} starts{unbinned}",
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
    max_starts: int | None = None,
    samples: int = 10_000,
    executor: Executor | None = None,
) -> dict[str, str]:
    """Judge the run in ``directory`` (:func:`~trainers.judging.judge_run`), draw its pictures
    and write ``report.md``; the key numbers.

    :param directory: a finished run directory (``report.json``, ``policy.pt``).
    :param max_starts: how many judging starts (expert traces, cached); None: the run's.
    :param samples: held-out uniform starts of the certificate, when the run has none.
    :param executor: where the expert runs (None: one local process per usable core).
    """
    judged = judge_run(directory, max_starts=max_starts, samples=samples, executor=executor)
    sigma_slice = draw(directory, judged)
    numbers = key_numbers(judged, sigma_slice)
    write_page(directory / "report.md", f"Run {directory.name}", numbers)
    return numbers


def draw(directory: Path, judged: RunJudgement) -> float:
    """The four pictures of :data:`PICTURES` into ``directory``; sigma on Fig. 2's slice."""
    problem, reference = judged.problem, judged.reference
    history = [
        (r.iteration, ParetoFront.from_dict(r.front), r.sigma)
        for r in judged.iterations
        if r.front is not None
    ]
    sigma_slice = plot_fronts(
        directory / PICTURES["fronts"],
        problem.spec,
        reference.front,
        judged.front,
        judged.sigma,
        history,
    )
    plot_trajectories(
        directory / PICTURES["trajectories"], problem, reference.traces, judged.learner_traces
    )
    plot_rmse(directory / PICTURES["rmse"], judged.iterations)
    plot_robustness(directory / PICTURES["robustness"], judged.robustness)
    return sigma_slice


def key_numbers(judged: RunJudgement, sigma_slice: float) -> dict[str, str]:
    """report.md's table: the status, sigma and what it means, the certificate, the data."""
    config, reference, front = judged.config, judged.reference, judged.front
    certificate = judged.certificate
    last = judged.iterations[-1]
    trained = next(r for r in reversed(judged.iterations) if r.train_rmse is not None)
    held, _ = front_axes(judged.problem.spec)
    box = float(np.prod(reference.front.high - reference.front.low))
    ceiling = box / reference.front.false_volume
    return {
        "status": f"{last.status} (after {last.iteration} iterations)",
        "learner": f"{config.policy} ({config.algorithm}; eps {config.eps}, k_max {config.k_max}, "
        f"falsification {config.falsify.method}, budget {config.falsify.budget}, validation "
        f"{config.validation.starts:,} starts, final search {config.falsify.final_search:,})",
        "sampled by the loop": f"{margin_label(config.margin)} (margin {config.margin}): the "
        "epsilon-net, the falsifier, the validation and the final search; the certificate and "
        "sigma judge X0",
        "sigma(C, N), whole box": f"{judged.sigma:.4f}",
        "what sigma means": "vol False(N) / vol False(C), the volume of the parameter "
        "valuations the learner N violates over the expert C's: 1 is the expert's, larger is "
        f"worse; {ceiling:.3f} is the ceiling for this spec (every valuation false), so a new "
        "network sitting there satisfies nothing yet",
        f"sigma on the slice {', '.join(held) or 'none'} = p_bar": f"{sigma_slice:.4f}",
        "vol False(C) / vol False(N)": f"{reference.front.false_volume:.2f} / "
        f"{front.false_volume:.2f}",
        "judging starts": f"{len(reference.starts)} i.i.d. uniform starts of X0 (seed "
        f"{JUDGING_SEED}), the same for every run",
        "violations of Phi(p_bar)": f"{certificate.violations} of {certificate.samples:,} "
        f"held-out i.i.d. uniform starts of X0 (seed {certificate.seed}, the starts of "
        "`python -m trainers.evaluate`)",
        "certificate": f"P(violation) <= {certificate.upper_bound:.2e} at "
        f"{100 * certificate.confidence:.4g}% confidence (Clopper-Pearson): the probability that "
        "a start drawn uniformly from X0 violates Phi(p_bar), not a guarantee for every start; "
        f"look {certificate.look} of at most {certificate.looks}, each at 1 - delta / "
        f"{certificate.looks} (Bonferroni: {100 * certificate.run_confidence:.3g}% for the run)",
        "certificate looks": "; ".join(
            f"iteration {look.iteration}: {look.violations} of {look.samples:,} (seed {look.seed})"
            for look in judged.looks
        )
        or "-",
        "robustness min / 1% / median": f"{certificate.rho_min:+.4f} / "
        f"{certificate.rho_q01:+.4f} / {certificate.rho_median:+.4f}",
        "dataset": f"{last.dataset_size} samples",
        "RMSE train / val (last training)": f"{trained.train_rmse:.4f} / {trained.val_rmse:.4f}",
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m trainers.report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("run_dir", type=Path, help="a finished run of trainers.cegil_dagger")
    parser.add_argument(
        "--max-starts", type=int, help="how many judging starts (default: the run's --judging)"
    )
    parser.add_argument(
        "--samples", type=int, default=10_000, help="certificate starts, if the run has none"
    )
    parser.add_argument(
        "--n-jobs",
        type=int,
        default=usable_cores(),
        help="worker processes, expert (default: the cores this process may use)",
    )
    parser.add_argument(
        "--scheduler",
        help="run the expert on the Dask cluster at this address, or 'local[:N]' (see "
        "python -m trainers.cegil_dagger --help)",
    )
    args = parser.parse_args(argv)
    try:
        read_report(args.run_dir)  # a broken run is named here, before any judging
    except CheckpointError as e:
        parser.error(str(e))
    if not (args.run_dir / "policy.pt").exists():
        parser.error(f"{args.run_dir} is not a finished run directory: no policy.pt")
    set_torch_threads_to_usable_cores()
    with ExitStack() as stack:
        try:
            executor = stack.enter_context(connect(args.scheduler, args.n_jobs))
        except (InputError, OSError) as e:  # a bad --scheduler; anything else is a bug
            parser.error(str(e))
        numbers = report(
            args.run_dir,
            max_starts=args.max_starts,
            samples=args.samples,
            executor=executor,
        )
    for key, value in numbers.items():
        print(f"{key}: {value}")
    print(f"wrote {args.run_dir / 'report.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
