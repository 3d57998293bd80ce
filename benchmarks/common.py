"""Shared pieces of the benchmarks: machine description, timing, and BENCHMARKS.md sections."""

from __future__ import annotations

import contextlib
import datetime
import importlib
import os
import platform
import re
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from trainers.config import DEFAULT_NET_ARCH, HIDDEN_PRESETS
from trainers.environment import cpu_name
from trainers.quick import QUICK_TRAINER_FLAGS as QUICK_TRAINER_FLAGS  # the quick modes' run

if TYPE_CHECKING:
    from cegil_gym.problems import Problem

BENCHMARKS_MD = Path(__file__).resolve().parent.parent / "BENCHMARKS.md"


def machine() -> str:
    """One line naming the CPU, core count, OS and Python of this machine."""
    return (
        f"{cpu_name()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}; float32 4096 x 256 x 256 products at "
        f"{matmul_gflops():.0f} GFLOP/s now"
    )


def commit() -> str:
    """The commit of the code that measures, so that a section's figures can be rebuilt by
    checking it out: its short hash, with "+ changes" if the work tree differs from it (but for
    BENCHMARKS.md, which the benchmarks write)."""

    def git(*args: str) -> str:
        run = subprocess.run(["git", *args], cwd=BENCHMARKS_MD.parent, capture_output=True,
                             text=True, check=True)  # fmt: skip
        return run.stdout.strip()

    try:
        head = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!BENCHMARKS.md")
    except (OSError, subprocess.CalledProcessError):
        return "an unknown commit (no git checkout)"
    return head + (" + changes" if dirty else "")


def matmul_gflops() -> float:
    """The host's speed at the learner's hot path as it is now (shared hosts vary by the
    hour): float32 products of a 4,096 x 256 batch by a 256 x 256 layer, GFLOP/s."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((4096, 256), dtype=np.float32)
    b = rng.standard_normal((256, 256), dtype=np.float32)
    return 2 * 4096 * 256 * 256 / median_time(lambda: a @ b, repeats=21) / 1e9


def median_time(fn: Callable[[], object], repeats: int = 5, number: int = 1) -> float:
    """Median over ``repeats`` of the wall time of ``number`` calls of ``fn``, per call (s)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - start) / number)
    return float(np.median(times))


def importable(module: str) -> bool:
    """Whether an optional peer's ``module`` imports here (the benchmarks skip it if not)."""
    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True


def iterations_wall(iterations: Sequence[Mapping[str, Any]]) -> float:
    """A run's wall time from its ``report.json`` iterations, the one definition for every run
    the benchmarks compare: the sum of its iterations' (start-up, the final certificate and the
    report excluded), which a resumed run also has (a process's would count its last session)."""
    return sum(r["wall_time"] for r in iterations)


def load_note(before: float) -> str:
    """ "Load average (1 min): ... at the start, ... at the end", ``before`` from
    ``os.getloadavg()[0]`` at the start: wall times on a shared machine grow with the load."""
    return f"Load average (1 min): {before:.1f} at the start, {os.getloadavg()[0]:.1f} at the end"


def learner_layers(config: Mapping[str, Any]) -> list[int] | None:
    """The hidden layers a run's learner got, from its ``report.json`` ``config``: a preset's,
    and the paper's for ``imitation`` without ``hidden``; None for another policy's own."""
    hidden = config.get("hidden")
    if hidden is None and config.get("policy", "imitation") == "imitation":
        return list(DEFAULT_NET_ARCH)
    return HIDDEN_PRESETS.get(hidden, hidden) if isinstance(hidden, str) else hidden


def layers_label(widths: Sequence[int] | None) -> str:
    """``[32, 32]`` as ``2 x 32``, ``[64, 32]`` as ``64 - 32``; None as the policy's own."""
    if widths is None:
        return "the policy's own size"
    if len(set(widths)) == 1:
        return f"{len(widths)} x {widths[0]}"
    return " - ".join(map(str, widths))


def shell_starts(problem: Problem, margin: float, samples: int, seed: int) -> np.ndarray:
    """``samples`` uniform starts of the shell between X0 and X0 inflated by ``margin``
    (:meth:`~cegil_gym.problems.Problem.with_margin`): uniform starts of the inflated set,
    those inside X0 dropped, drawn from ``default_rng(seed)``."""
    from trainers.certificate import uniform_starts

    outer, x0 = problem.with_margin(margin).x0, problem.x0
    rng = np.random.default_rng(seed)
    kept: list[np.ndarray] = []
    while sum(map(len, kept)) < samples:
        draw = uniform_starts(outer, samples, rng)
        kept.append(draw[~x0.contains(draw)])
    return np.concatenate(kept)[:samples]


def write_section(title: str, body: str, command: str) -> None:
    """Replace (or append) the ``## title`` section of BENCHMARKS.md with a dated body.

    :param command: the exact command that produced the figures, printed beside them.
    """
    stamp = datetime.date.today().isoformat()
    section = (
        f"## {title}\n\n"
        f"Measured {stamp} at commit {commit()} on {machine()}.\n\n"
        f"Command: `{command}`\n\n{body.strip()}\n"
    )
    text = (
        BENCHMARKS_MD.read_text()
        if BENCHMARKS_MD.exists()
        else (
            "# Benchmarks\n\nRun by hand; every figure below was measured by the command beside "
            "it, peers in the same run.\n"
        )
    )
    pattern = re.compile(rf"^## {re.escape(title)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(text):
        text = pattern.sub(lambda _: section + "\n", text)
    else:
        text = text.rstrip("\n") + "\n\n" + section
    BENCHMARKS_MD.write_text(text.rstrip("\n") + "\n")


def run_trainer(
    flags: Sequence[str], output: Path, log: Path | None = None
) -> tuple[Path, int, float]:
    """Run ``python -m trainers.cegil_dagger`` as a user does, in a subprocess, into ``output``.

    :param log: write the trainer's stdout and stderr there, as a job redirected with
        ``> log 2>&1`` does (its progress bars then off by default); None: ``--no-progress``
        onto this process's stdout and stderr.
    :return: the new run directory, the trainer's exit code and the wall time (s).
    """
    command = [sys.executable, "-m", "trainers.cegil_dagger", "--output-dir", str(output),
               *([] if log else ["--no-progress"]), *flags]  # fmt: skip
    before = set(output.glob("*")) if output.exists() else set()
    started = time.perf_counter()
    with contextlib.ExitStack() as stack:
        stdout = stack.enter_context(log.open("w")) if log else None
        stderr = subprocess.STDOUT if log else None
        code = subprocess.run(command, check=False, stdout=stdout, stderr=stderr).returncode
    wall = time.perf_counter() - started
    new = set(output.glob("*")) - before
    if len(new) != 1:
        raise RuntimeError(
            f"the trainer exited {code} and left {len(new)} new run directories in "
            f"{output}, not one: {' '.join(command)}"
        )
    (run_dir,) = new
    return run_dir, code, wall
