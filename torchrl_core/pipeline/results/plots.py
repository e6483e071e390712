"""Plots of a study: training curves, final success per task and method, success over a sweep."""

from __future__ import annotations

import io
import math
import os
import statistics
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from torchrl_core.errors import InputError
from torchrl_core.persistence import atomic_write_bytes
from torchrl_core.pipeline.results.records import (
    DIFFICULTY_GROUPS,
    CellResult,
    _as_cell,
    _task_order,
)
from torchrl_core.pipeline.results.statistics import _t_half_width, mean_std
from torchrl_core.pipeline.results.tables import _normalise_reference

__all__ = [
    "plot_final_success",
    "plot_paired_differences",
    "plot_success_sweep",
    "plot_training_curves",
]


def _curve(cells: list[CellResult]) -> dict[int, tuple[float, float]]:
    """step -> (mean, std) over the cells (seeds) evaluated at that step."""
    by_step: dict[int, list[float]] = {}
    for cell in cells:
        for step, rate in zip(cell.steps, cell.rates, strict=True):
            by_step.setdefault(step, []).append(rate)
    return {step: mean_std(by_step[step]) for step in sorted(by_step)}


def plot_training_curves(
    cells: Iterable[CellResult | Mapping[str, Any]], path: str | os.PathLike
) -> Path:
    """Figure-4-like training curves: periodic evaluation success rate vs training step.

    One subplot per task with one line per method (mean over seeds, shaded ± sample std), and,
    with several tasks, an "Average" subplot: at each step where every task of that method
    has an evaluation, the mean over tasks of the per-task means (shaded: mean of the per-task
    stds, the tables' convention). Written atomically as PNG.

    Examples:
        >>> import shutil, tempfile, pathlib
        >>> cells = [{"task": "reach", "method": "dp3", "seed": 0,
        ...           "evaluations": [{"step": s, "successes": s, "episodes": 10}
        ...                           for s in (2, 5, 9)],
        ...           "final": {"successes": 9, "episodes": 10}}]
        >>> out = plot_training_curves(cells, pathlib.Path(tempfile.mkdtemp()) / "c.png")
        >>> out.read_bytes()[:4] == b"\\x89PNG"
        True
        >>> shutil.rmtree(out.parent)
    """
    # Figure + the Agg canvas directly: no pyplot, so no global backend switch in the caller.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cell_list = [_as_cell(c) for c in cells]
    if not cell_list:
        raise InputError("plot_training_curves needs at least one cell, got none")
    methods: list[str] = []
    for cell in cell_list:
        if cell.method not in methods:
            methods.append(cell.method)
    tasks = sorted({c.task for c in cell_list}, key=_task_order)
    colours = {m: f"C{i % 10}" for i, m in enumerate(methods)}
    present = {(c.task, c.method) for c in cell_list}
    curves = {
        (t, m): _curve([c for c in cell_list if c.task == t and c.method == m])
        for t in tasks
        for m in methods
    }
    panels: list[tuple[str, dict[str, dict[int, tuple[float, float]]]]] = [
        (t, {m: curves[t, m] for m in methods if curves[t, m]}) for t in tasks
    ]
    if len(tasks) > 1:
        average: dict[str, dict[int, tuple[float, float]]] = {}
        for m in methods:
            per_task = [curves[t, m] for t in tasks if (t, m) in present]
            common = set.intersection(*(set(c) for c in per_task)) if per_task else set()
            if common:
                average[m] = {
                    s: (
                        statistics.fmean(c[s][0] for c in per_task),
                        statistics.fmean(c[s][1] for c in per_task),
                    )
                    for s in sorted(common)
                }
        panels.append((f"Average ({len(tasks)} tasks)", average))

    ncols = min(4, len(panels))
    nrows = math.ceil(len(panels) / ncols)
    fig = Figure(figsize=(4.0 * ncols, 3.2 * nrows))
    FigureCanvasAgg(fig)
    for i, (name, lines) in enumerate(panels):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        for method, curve in lines.items():
            steps = list(curve)
            mean = [100 * curve[s][0] for s in steps]
            std = [100 * curve[s][1] for s in steps]
            colour = colours[method]
            ax.plot(
                steps, mean, color=colour, label=method, marker="." if len(steps) < 30 else None
            )
            ax.fill_between(
                steps,
                [max(0.0, m - s) for m, s in zip(mean, std, strict=True)],
                [min(100.0, m + s) for m, s in zip(mean, std, strict=True)],
                color=colour,
                alpha=0.2,
                linewidth=0,
            )
        if not lines:
            ax.text(
                0.5,
                0.5,
                "no periodic evaluations",
                ha="center",
                va="center",
                transform=ax.transAxes,
            )
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("training step")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        if lines:
            ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    return atomic_write_bytes(Path(path), buffer.getvalue())


def _panel_entries(summary: Mapping[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """(panel title, reference key, {method: aggregate entry}) per group present, then the
    average when there is more than one group."""
    panels = [
        (DIFFICULTY_GROUPS[g], g, entries) for g, entries in summary["per_group"].items() if entries
    ]
    if len(panels) != 1:
        panels.append((f"Average ({len(summary['tasks'])} tasks)", "average", summary["average"]))
    return panels


def plot_final_success(
    summary: Mapping[str, Any],
    path: str | os.PathLike,
    *,
    paper_reference: Mapping[str, Mapping[str, Any]] | None = None,
) -> Path:
    """Table 1 as a picture: final-checkpoint success per method, one panel per difficulty
    group and one for the average, with the pooled 95% (Wilson) interval as a whisker and the
    paper's reported value, where given, as a black diamond. Written atomically as PNG.

    Args:
        summary: a :func:`summarise` dict.
        path: the PNG to write.
        paper_reference: as in :func:`write_report`.

    Examples:
        >>> from torchrl_core.pipeline.results import summarise
        >>> import shutil, tempfile, pathlib
        >>> cells = [{"task": "reach", "method": m, "seed": 0, "evaluations": [],
        ...           "final": {"successes": n, "episodes": 20}} for m, n in [("a", 9), ("b", 14)]]
        >>> folder = pathlib.Path(tempfile.mkdtemp())
        >>> out = plot_final_success(summarise(cells), folder / "f.png",
        ...                          paper_reference={"b": {"Easy": 80.0}})
        >>> out.read_bytes()[:4] == b"\\x89PNG"
        True
        >>> shutil.rmtree(folder)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    reference = _normalise_reference(paper_reference)
    methods = list(summary["methods"])
    panels = _panel_entries(summary)
    marked = False
    fig = Figure(figsize=(3.6 * len(panels), 0.9 + 0.38 * len(methods)))
    FigureCanvasAgg(fig)
    for i, (title, key, entries) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        rows = [m for m in methods if m in entries]
        means = [100 * entries[m]["final"]["mean"] for m in rows]
        lows = [100 * entries[m]["final"]["ci_low"] for m in rows]
        highs = [100 * entries[m]["final"]["ci_high"] for m in rows]
        y = list(range(len(rows)))
        ax.barh(y, means, color=[f"C{methods.index(m) % 10}" for m in rows], alpha=0.8)
        ax.errorbar(
            means,
            y,
            xerr=[
                [m - lo for m, lo in zip(means, lows, strict=True)],
                [hi - m for m, hi in zip(means, highs, strict=True)],
            ],
            fmt="none",
            ecolor="black",
            capsize=2,
            linewidth=0.8,
        )
        for j, m in enumerate(rows):
            ax.text(1, j, f"{means[j]:.1f}", va="center", fontsize=7, color="white")
            paper = reference.get(m.lower(), ("", {}))[1].get(key)
            if paper is not None:
                ax.plot(float(paper.split()[0]), j, "D", color="black", markersize=4)
                marked = True
        ax.set_yticks(y, rows if i == 0 else [""] * len(rows), fontsize=8)
        ax.invert_yaxis()
        ax.set_xlim(0, 100)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("final success (%)")
        ax.grid(axis="x", alpha=0.3)
    # one legend for the figure, below the panels, where it hides no bar
    rect = (0.0, 0.0, 1.0, 1.0)
    if marked:
        diamond = Line2D([], [], marker="D", color="black", linestyle="none", markersize=4)
        fig.legend([diamond], ["paper (reported)"], loc="lower center", fontsize=7, frameon=False)
        rect = (0.0, 0.06, 1.0, 1.0)
    fig.tight_layout(rect=rect)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    return atomic_write_bytes(Path(path), buffer.getvalue())


def _seed_differences(
    cells: Sequence[CellResult], a: str, b: str
) -> dict[str, list[tuple[int, float]]]:
    """task -> [(seed, b's final rate - a's)] over the seeds where both methods have the task."""
    final = {(c.task, c.method, c.seed): c.final_rate for c in cells}
    out: dict[str, list[tuple[int, float]]] = {}
    for (task, method, seed), rate in final.items():
        if method == a and (task, b, seed) in final:
            out.setdefault(task, []).append((seed, final[task, b, seed] - rate))
    return {t: sorted(out[t]) for t in sorted(out, key=_task_order)}


def _bars_and_mean(
    by_task: Mapping[str, list[tuple[int, float]]], level: float
) -> tuple[list[float], float, float | None]:
    """Each task's mean paired difference (its bar), their mean over tasks and the Student-t
    half-width over tasks (``None`` for one task). The mean is of the bars (seeds paired), so
    the last row summarises the rows above it even while one method has more seeds."""
    bars = [statistics.fmean(d for _, d in pairs) for pairs in by_task.values()]
    return bars, statistics.fmean(bars), _t_half_width(bars, level)


def plot_paired_differences(
    cells: Iterable[CellResult | Mapping[str, Any]],
    pairs: Sequence[tuple[str, str]],
    path: str | os.PathLike,
    *,
    level: float = 0.95,
) -> Path:
    """The paired comparisons as a picture: one panel per pair ``(a, b)``, one row per task,
    each seed's final-checkpoint difference ``b - a`` (same task, same seed) as a dot, their
    mean as a bar, and a last row with the mean of the bars over tasks and its Student-t
    interval over tasks (:func:`paired_difference`'s, on the seeds both methods have). A reader sees at once whether a mean difference comes from
    every task or from a few, and how far one seed moves it. Written atomically as PNG.

    Args:
        cells: evaluation records (:class:`CellResult` or their dicts).
        pairs: ``(a, b)`` method pairs, e.g. from :func:`default_comparisons`.
        path: the PNG to write.
        level: the interval's level.

    Raises:
        InputError: no pair, or a pair whose methods share no task and seed.

    Examples:
        >>> import shutil, tempfile, pathlib
        >>> cells = [{"task": t, "method": m, "seed": s, "evaluations": [],
        ...           "final": {"successes": n, "episodes": 20}}
        ...          for t, m, s, n in [("reach", "a", 0, 9), ("reach", "b", 0, 14),
        ...                             ("reach", "a", 1, 10), ("reach", "b", 1, 12),
        ...                             ("push", "a", 0, 5), ("push", "b", 0, 4)]]
        >>> folder = pathlib.Path(tempfile.mkdtemp())
        >>> out = plot_paired_differences(cells, [("a", "b")], folder / "d.png")
        >>> out.read_bytes()[:4] == b"\\x89PNG"
        True
        >>> shutil.rmtree(folder)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    cell_list = [_as_cell(c) for c in cells]
    if not pairs:
        raise InputError("plot_paired_differences needs at least one (a, b) method pair")
    panels = []
    for a, b in pairs:
        by_task = _seed_differences(cell_list, a, b)
        if not by_task:
            raise InputError(f"methods {a!r} and {b!r} share no (task, seed) cell to pair")
        panels.append((a, b, by_task))
    rows = max(len(by_task) for _, _, by_task in panels) + 1
    fig = Figure(figsize=(4.2 * len(panels), 1.3 + 0.32 * rows))
    FigureCanvasAgg(fig)
    for i, (a, b, by_task) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        tasks = list(by_task)
        for y, task in enumerate(tasks):
            diffs = [100 * d for _, d in by_task[task]]
            ax.barh(y, statistics.fmean(diffs), color="C0", alpha=0.35)
            for seed, d in by_task[task]:
                ax.plot(100 * d, y, "o", color=f"C{1 + seed % 9}", markersize=3.5)
        bars, mean, half = _bars_and_mean(by_task, level)
        y = len(tasks)
        ax.plot(100 * mean, y, "D", color="black", markersize=5)
        if half is not None:
            ax.hlines(y, 100 * (mean - half), 100 * (mean + half), color="black", linewidth=1.2)
        ax.axvline(0, color="black", linewidth=0.8)
        labels = [t.removesuffix("-v3") for t in tasks] + [f"mean of {len(bars)}"]
        ax.set_yticks(range(len(labels)), labels, fontsize=7)
        ax.invert_yaxis()
        ax.set_title(f"{b} − {a}", fontsize=9)
        ax.set_xlabel("final success difference (points)")
        ax.grid(axis="x", alpha=0.3)
    seeds = sorted({c.seed for c in cell_list})
    handles = [
        Line2D([], [], marker="o", color=f"C{1 + s % 9}", linestyle="none", markersize=4)
        for s in seeds
    ] + [Line2D([], [], marker="D", color="black", markersize=4)]
    labels = [f"seed {s}" for s in seeds] + [f"mean over tasks, {level:.0%} Student-t interval"]
    fig.legend(handles, labels, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    fig.tight_layout(rect=(0.0, 0.07, 1.0, 1.0))
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    return atomic_write_bytes(Path(path), buffer.getvalue())


def plot_success_sweep(
    series: Mapping[str, Sequence[tuple[float, float, float, float]]],
    path: str | os.PathLike,
    *,
    xlabel: str,
    baselines: Mapping[str, tuple[float, float, float]] | None = None,
) -> Path:
    """Figure-5-like: final success vs a swept setting (e.g. the number of action-free demos).

    Args:
        series: method -> ``(x, mean, ci_low, ci_high)`` points (rates in [0, 1]); a line with
            a shaded interval each, on a log x axis when the x values span 10x or more.
        path: the PNG to write (atomically).
        xlabel: what is swept.
        baselines: method -> ``(mean, ci_low, ci_high)`` of methods measured at one setting
            only (e.g. the backbone alone): dashed horizontal lines.

    Examples:
        >>> import shutil, tempfile, pathlib
        >>> folder = pathlib.Path(tempfile.mkdtemp())
        >>> out = plot_success_sweep({"mp1+core": [(5, .4, .3, .5), (50, .6, .5, .7)]},
        ...                          folder / "s.png", xlabel="action-free demos",
        ...                          baselines={"mp1": (.35, .25, .45)})
        >>> out.read_bytes()[:4] == b"\\x89PNG"
        True
        >>> plot_success_sweep({}, folder / "t.png", xlabel="x")
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: plot_success_sweep needs at least one series with a point, got none
        >>> shutil.rmtree(folder)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    lines = {m: sorted(points) for m, points in series.items() if points}
    if not lines:
        raise InputError("plot_success_sweep needs at least one series with a point, got none")
    fig = Figure(figsize=(5.0, 3.4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    xs = [p[0] for points in lines.values() for p in points]
    for i, (method, points) in enumerate(lines.items()):
        x = [p[0] for p in points]
        ax.plot(x, [100 * p[1] for p in points], marker="o", color=f"C{i % 10}", label=method)
        ax.fill_between(
            x,
            [100 * p[2] for p in points],
            [100 * p[3] for p in points],
            color=f"C{i % 10}",
            alpha=0.15,
            linewidth=0,
        )
    for j, (method, (mean, lo, hi)) in enumerate((baselines or {}).items()):
        colour = f"C{(len(lines) + j) % 10}"
        ax.axhline(100 * mean, color=colour, linestyle="--", linewidth=1, label=method)
        ax.axhspan(100 * lo, 100 * hi, color=colour, alpha=0.08, linewidth=0)
    if min(xs) > 0 and max(xs) >= 10 * min(xs):
        ax.set_xscale("log")
    ax.set_xticks(sorted(set(xs)), [f"{x:g}" for x in sorted(set(xs))])
    ax.set_xlabel(xlabel)
    ax.set_ylabel("final success (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    return atomic_write_bytes(Path(path), buffer.getvalue())
