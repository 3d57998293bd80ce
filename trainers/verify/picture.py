"""The partition's picture and report.md's "Verification" section, for a run directory.

Kept apart from ``trainers/report.py``: ``python -m trainers.verify RUN`` adds both after the
run's report exists; a later ``python -m trainers.report`` rewrites report.md without the
section (report.json keeps ``"verification"``) until the next ``trainers.verify``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from trainers.storage import atomic_write
from trainers.verify import Verification

PICTURE = "verification.png"
COLOURS = {"proven": "tab:green", "unknown": "tab:gray", "falsified": "tab:red"}


def plane(result: Verification) -> tuple[int, int]:
    """The two free sides of X0 the partition split most (smallest median relative width);
    a single free side is drawn against itself."""
    free = np.flatnonzero(~result.x0.fixed)
    sides = (result.x0.high - result.x0.low)[free]
    widths = np.array([(b.high - b.low)[free] / sides for b in result.boxes])
    order = free[np.argsort(np.median(widths, axis=0), kind="stable")]
    return int(order[0]), int(order[1] if order.size > 1 else order[0])


def plot_partition(result: Verification, path: Path, state_names: tuple[str, ...]) -> None:
    """The boxes projected on :func:`plane`, coloured by verdict; a projection hides the
    other sides, so falsified boxes are drawn last (on top), then unknown, then proven."""
    from matplotlib.figure import Figure  # lazy, as trainers.report's
    from matplotlib.patches import Patch, Rectangle

    i, j = plane(result)
    figure = Figure(figsize=(6, 4.5), layout="constrained")
    axes = figure.subplots()
    for verdict in ("proven", "unknown", "falsified"):
        for b in (b for b in result.boxes if b.verdict == verdict):
            width, height = b.high[i] - b.low[i], b.high[j] - b.low[j]
            axes.add_patch(
                Rectangle(
                    (b.low[i], b.low[j]), width, height, facecolor=COLOURS[verdict],
                    edgecolor="white", linewidth=0.3, alpha=0.8,
                )
            )  # fmt: skip
    axes.set_xlim(result.x0.low[i], result.x0.high[i])
    axes.set_ylim(result.x0.low[j], result.x0.high[j])
    axes.set_xlabel(state_names[i])
    axes.set_ylabel(state_names[j])
    axes.set_title(f"{result.proven_share:.1%} of X0 proven, {len(result.boxes):,} boxes")
    axes.legend(handles=[Patch(color=c, label=v) for v, c in COLOURS.items()], loc="upper right")
    with atomic_write(path) as fh:
        figure.savefig(fh, format="png", dpi=120)


def add_section(directory: Path, result: Verification, state_names: tuple[str, ...]) -> None:
    """Write :data:`PICTURE` and replace (or append) report.md's "Verification" section."""
    plot_partition(result, directory / PICTURE, state_names)
    counts = result.to_dict()["counts"]
    section = (
        "## Verification\n\n"
        f"`python -m trainers.verify`: {result.proven_share:.2%} of X0's volume proven "
        f"({counts['proven']:,} boxes), {result.share('falsified'):.2%} falsified "
        f"({counts['falsified']:,}), {counts['unknown']:,} boxes unknown, "
        f"{result.wall_time:.1f} s.\n\n![verification]({PICTURE})\n"
    )
    page = directory / "report.md"
    text = page.read_text() if page.exists() else ""
    pattern = re.compile(r"^## Verification\n.*?(?=^## |\Z)", re.S | re.M)
    text = (
        pattern.sub(lambda _: section, text)
        if pattern.search(text)
        else (text.rstrip("\n") + "\n\n" + section)
    )
    with atomic_write(page) as fh:
        fh.write(text.lstrip("\n").encode())
