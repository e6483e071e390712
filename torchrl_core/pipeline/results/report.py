"""A study's report folder: ``report.md`` (tables, faults, sweeps, rollout videos, environment),
``results.json`` and the plots."""

from __future__ import annotations

import json
import os
import platform
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from torchrl_core.errors import InputError
from torchrl_core.persistence import atomic_write_bytes
from torchrl_core.pipeline.results.plots import (
    plot_final_success,
    plot_paired_differences,
    plot_success_sweep,
    plot_training_curves,
)
from torchrl_core.pipeline.results.records import DIFFICULTY_GROUPS, PROTOCOLS, CellResult, _as_cell
from torchrl_core.pipeline.results.statistics import summarise
from torchrl_core.pipeline.results.tables import (
    _differences_table,
    _normalise_reference,
    default_comparisons,
    markdown_tables,
)
from torchrl_core.pipeline.study_statistics import comparison_table
from torchrl_core.tasks import TASK_GROUPS

__all__ = ["faults_section", "report_header", "sweep_section", "videos_section", "write_report"]


def write_report(
    cells: Iterable[CellResult | Mapping[str, Any]],
    out_dir: str | os.PathLike,
    *,
    title: str,
    paper_reference: Mapping[str, Mapping[str, Any]] | None = None,
    extra_markdown: str = "",
    comparisons: Sequence[tuple[str, str]] = (),
    k: int = 5,
    level: float = 0.95,
) -> dict[str, Path]:
    """Writes ``results.json`` (cells + summary), ``report.md`` (both protocols' tables and
    definitions, the paper's numbers beside ours when ``paper_reference`` is given),
    ``final_success.png`` (:func:`plot_final_success`), ``training_curves.png`` and, when it
    compares method pairs, ``paired_differences.png`` (:func:`plot_paired_differences`) into
    ``out_dir``, each atomically.

    Args:
        cells: evaluation records (:class:`CellResult` or their dicts).
        out_dir: directory, created if needed; the three files in it are replaced.
        title: the report's heading.
        paper_reference: {method: {group_or_task: percent or (mean, std)}}, e.g.
            ``{"DP3": {"Easy": 91.0, "average": (81.5, 2.2)}}``; method names match ours
            case-insensitively.
        extra_markdown: appended to the report as is (notes, commands, caveats).
        comparisons: ``(a, b)`` row pairs to compare paired by task, after
            :func:`default_comparisons` (e.g. a study's settings against its default one).
        k, level: top-k of the DP3 protocol and Wilson interval level.

    Returns:
        ``{"results": ..., "report": ..., "plot": ..., "final_plot": ...}`` paths, and
        ``"paired_plot"`` when there are pairs.

    Examples:
        >>> import shutil, tempfile
        >>> cells = [{"task": "reach", "method": "dp3", "seed": 0,
        ...           "evaluations": [{"step": 1, "successes": 9, "episodes": 10}],
        ...           "final": {"successes": 8, "episodes": 10}}]
        >>> paths = write_report(cells, tempfile.mkdtemp(), title="demo")
        >>> sorted(p.name for p in paths.values())
        ['final_success.png', 'report.md', 'results.json', 'training_curves.png']
        >>> shutil.rmtree(paths["report"].parent)
    """
    cell_list = [_as_cell(c) for c in cells]
    summary = summarise(cell_list, k=k, level=level)
    reference = _normalise_reference(paper_reference)  # fail before writing anything
    pairs = _comparison_pairs(summary, comparisons)  # likewise
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    results: dict[str, Any] = {
        "title": title,
        "cells": [c.to_dict() for c in cell_list],
        "summary": summary,
    }
    if paper_reference is not None:
        results["paper_reference"] = json.loads(json.dumps(paper_reference))
    results_path = atomic_write_bytes(
        out / "results.json", (json.dumps(results, indent=1) + "\n").encode()
    )
    plot_path = plot_training_curves(cell_list, out / "training_curves.png")
    bars_path = plot_final_success(
        summary, out / "final_success.png", paper_reference=paper_reference
    )
    seeds = sorted({c.seed for c in cell_list})
    parts = [
        f"# {title}\n",
        f"{len(cell_list)} results (task x method x seed; a multi-task policy gives one per "
        f"task): {len(summary['tasks'])} task(s), methods {', '.join(summary['methods'])}, "
        f"seeds {', '.join(map(str, seeds))}.\n",
        *_protocol_section(cell_list, k, level, bool(reference)),
        f"## DP3/MP1 protocol (top-{k} evaluations)\n",
        markdown_tables(summary, "dp3", paper_reference=paper_reference),
        "## Final-checkpoint protocol (honest)\n",
        markdown_tables(summary, "final", paper_reference=paper_reference),
        f"![final success per method]({bars_path.name})\n",
        *_paired_sections(cell_list, summary, pairs, len(seeds), level),
        *_paired_plot(cell_list, pairs, out / "paired_differences.png", level),
        "## Training curves\n",
        f"![training curves]({plot_path.name})\n",
    ]
    if extra_markdown:
        parts.append(extra_markdown.rstrip() + "\n")
    report_path = atomic_write_bytes(out / "report.md", "\n".join(parts).encode())
    return {
        "results": results_path,
        "report": report_path,
        "plot": plot_path,
        "final_plot": bars_path,
        **({"paired_plot": out / "paired_differences.png"} if pairs else {}),
    }


def _comparison_pairs(
    summary: Mapping[str, Any], comparisons: Sequence[tuple[str, str]]
) -> list[tuple[str, str]]:
    """The default comparisons of the summary's methods, then the asked-for ones."""
    pairs = default_comparisons(summary["methods"])
    for a, b in comparisons:
        for m in (a, b):
            if m not in summary["methods"]:
                raise InputError(
                    f"comparison row {m!r} is not in the results; accepted: {summary['methods']}"
                )
        if (a, b) not in pairs:
            pairs.append((a, b))
    return pairs


def _protocol_section(
    cells: Sequence[CellResult], k: int, level: float, with_reference: bool
) -> list[str]:
    """The protocols' definitions, what the paper's numbers are, and when top-k is not top-k."""
    parts = [
        "## Protocols\n",
        "- " + PROTOCOLS["dp3"].format(k=k),
        "- " + PROTOCOLS["final"].format(level=level) + "\n",
    ]
    if with_reference:
        parts.append(
            "Rows and columns labelled **paper (reported)** are numbers copied from the "
            "paper, not recomputed here; they come from the paper's own task set and seeds "
            "(the CORE paper's Meta-World Table 1 groups have 21/9/5/4 tasks, this package's "
            f"{'/'.join(str(len(TASK_GROUPS[g])) for g in DIFFICULTY_GROUPS)}), so compare "
            "them only where the tasks match. The paper does not restate its Meta-World "
            "protocol beyond mean and std over three seeds; its baselines DP3 and MP1 use the "
            "top-5 protocol, so its numbers are shown beside both protocols' tables.\n"
        )
    n_evals = sorted({len(c.evaluations) for c in cells if c.evaluations})
    if n_evals and n_evals[0] <= k:
        # the paper's protocol selects the best 5 of 15 evaluations; with <= k it is a plain mean
        count = str(n_evals[0]) if len(n_evals) == 1 else f"{n_evals[0]} to {n_evals[-1]}"
        parts.append(
            f"**The DP3/MP1 column is not the paper's protocol here**: cells have {count} "
            f"periodic evaluations, so where there are at most {k} 'top-{k}' is the mean of all "
            f"of them (early checkpoints included), not the best {k} of 15 as in DP3 and MP1.\n"
        )
    return parts


def _paired_sections(
    cells: Sequence[CellResult],
    summary: Mapping[str, Any],
    pairs: Sequence[tuple[str, str]],
    n_seeds: int,
    level: float,
) -> list[str]:
    """Paired differences over tasks, and over task x seed when there are several seeds."""
    if not pairs:
        return []
    parts = [
        "## Paired differences (final-checkpoint protocol)\n",
        "Per task, the second method's final success minus the first's (each averaged "
        "over its seeds), then the mean over tasks with a Student-t interval over tasks: "
        "an interval that contains 0 means the difference is not resolved at this "
        "number of tasks.\n",
        _differences_table(summary, pairs) + "\n",
    ]
    if n_seeds < 2:
        return parts
    few_seeds = (
        f" With {n_seeds} seeds a bootstrap sees only the seeds drawn and its "
        "intervals are too narrow; read them as a lower bound on the uncertainty."
        if n_seeds < 5
        else ""
    )
    return parts + [
        "## Paired over task x seed (stratified bootstrap)\n",
        "Each (task, seed) of the second method against the same (task, seed) of the "
        "first: the mean difference, the interquartile mean (IQM: the mean of the "
        "middle 50 % of the task x seed scores) of each and their difference, and the "
        "probability that a seed of the second beats a seed of the first on a task "
        "(ties one half), averaged over tasks (0.50: no difference). Intervals: "
        "stratified bootstrap, seeds resampled within each task with the same draws "
        "for both methods, 2000 replicates (Agarwal et al. 2021). Tasks are fixed: the "
        "intervals cover seed-to-seed and episode variation on these tasks, not "
        "other tasks." + few_seeds + "\n",
        comparison_table(cells, pairs, level=level) + "\n",
    ]


def _paired_plot(
    cells: Sequence[CellResult], pairs: Sequence[tuple[str, str]], path: Path, level: float
) -> list[str]:
    """The paired comparisons' picture (:func:`plot_paired_differences`), where there are any;
    a stale one from an earlier report of the folder is removed, so it never shows other cells."""
    if not pairs:
        path.unlink(missing_ok=True)
        return []
    plot_paired_differences(cells, pairs, path, level=level)
    return [f"![paired differences per task and seed]({path.name})\n"]


def report_header(
    description: str,
    cells_line: str,
    *,
    device: str,
    seconds: dict[str, float],
    wall: float,
    untimed: int = 0,
) -> str:
    """The top of a study report: what ran (``cells_line``), on which machine, and for how long."""
    lines = [
        f"{description}",
        "",
        cells_line,
        f"- machine: {platform.machine()}, {torch.get_num_threads()} torch threads, "
        f"{platform.python_implementation()} {platform.python_version()}, torch {torch.__version__}, "
        f"device {device}",
        f"- wall time of this invocation: {wall:.0f} s (cells already finished are read, not rerun)",
        "- time by stage over the cells' own runs (s): "
        + (", ".join(f"{k} {v:.0f}" for k, v in seconds.items()) or "none recorded")
        + (f" ({untimed} of the cells kept no stage times)" if untimed else ""),
    ]
    return "\n".join(lines)


def faults_section(faults: dict[str, Any]) -> str:
    """The report's account of the env faults met in the final evaluations (none: one line)."""
    if not faults:
        return "\n- evaluation faults: none (every episode of every cell ran to its end)"
    lines = ["", "", "### Evaluation faults", ""]
    lines.append(
        "Env or worker faults met during the final evaluations. A retried round was re-run "
        "from its seeds after the env was restarted (same episodes); a recorded one counts its "
        "episodes as failures, in the denominator."
    )
    lines += ["", "| cell | task | round | outcome | reason |", "|---|---|---|---|---|"]
    for folder, tasks in faults.items():
        for task, record in tasks.items():
            for fault in record.get("faults", []):
                reason = str(fault.get("reason", "")).replace("|", "/").replace("\n", " ")[:160]
                lines.append(
                    f"| {folder} | {task} | {fault.get('round', '')} | "
                    f"{fault.get('outcome', '')} | {reason} |"
                )
    return "\n".join(lines)


def sweep_section(
    key: str | None,
    points: dict[str, dict[float, tuple[float, float, float]]],
    report_dir: Path,
) -> str:
    """Figure 5: success vs the swept demo count ``key`` (plot + table) from ``points``
    (method -> {count: (mean, low, high)}); empty when nothing is swept."""
    if key is None or not points:
        return ""
    series = {m: [(x, *v) for x, v in p.items()] for m, p in points.items() if len(p) > 1}
    baselines = {  # methods measured at one setting only (e.g. the backbone alone)
        f"{m} (at {key}={x:g})": v for m, p in points.items() if len(p) == 1 for x, v in p.items()
    }
    if not series:
        return ""
    label = key.replace("_", "-") + " demos per task"
    plot = plot_success_sweep(series, report_dir / "sweep.png", xlabel=label, baselines=baselines)
    xs = sorted({x for p in points.values() for x in p})
    lines = ["", "", f"### Success vs {label}", "", f"![success vs {label}]({plot.name})", ""]
    lines += ["| method | " + " | ".join(f"{x:g}" for x in xs) + " |"]
    lines += ["|---|" + "---|" * len(xs)]
    for m, p in points.items():
        row = [f"{100 * p[x][0]:.1f}" if x in p else "—" for x in xs]
        lines.append(f"| {m} | " + " | ".join(row) + " |")
    lines += ["", "Final-checkpoint success (%), average over the study's tasks."]
    return "\n".join(lines)


def videos_section(
    videos: Mapping[tuple[str, str], Sequence[tuple[str, str | os.PathLike]]],
    report_dir: str | os.PathLike,
) -> str:
    """The report's "Rollout videos" table: per (method, task), a link to each video, relative
    to ``report_dir`` (where ``report.md`` is); empty when there is no video.

    Args:
        videos: ``{(method, task): [(label, path), ...]}``, e.g. one ``("seed 0", mp4)`` per
            seed of the cells that recorded their final evaluation's first episode.
        report_dir: the report's folder.

    Examples:
        >>> videos = {("dp3", "reach-v3"): [("seed 0", "out/cells/d/dp3/reach-v3/seed0/v.mp4")]}
        >>> print(videos_section(videos, "out/report"))  # doctest: +NORMALIZE_WHITESPACE
        <BLANKLINE>
        <BLANKLINE>
        ### Rollout videos
        <BLANKLINE>
        The first episode of each cell's final evaluation (the evaluated episode itself, replayed
        from its actions), from the env's camera.
        <BLANKLINE>
        | method | task | videos |
        |---|---|---|
        | dp3 | reach-v3 | [seed 0](../cells/d/dp3/reach-v3/seed0/v.mp4) |
        >>> videos_section({}, "out/report")
        ''
    """
    if not videos:
        return ""
    lines = ["", "", "### Rollout videos", ""]
    lines.append(
        "The first episode of each cell's final evaluation (the evaluated episode itself, "
        "replayed from its actions), from the env's camera."
    )
    lines += ["", "| method | task | videos |", "|---|---|---|"]
    for (method, task), links in videos.items():
        cells = []
        for label, path in links:
            rel = Path(os.path.relpath(Path(path), Path(report_dir))).as_posix()
            cells.append(f"[{label}]({rel.replace(' ', '%20')})")
        lines.append(f"| {method} | {task} | {', '.join(cells)} |")
    return "\n".join(lines)
