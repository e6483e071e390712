"""The evaluation protocols as numbers: top-k and final-checkpoint success rates per cell, mean
and std over seeds, Wilson intervals, the per-task and per-group summary, paired differences."""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from scipy.stats import norm
from scipy.stats import t as student_t

from torchrl_core._validation import check_int
from torchrl_core.errors import InputError
from torchrl_core.pipeline.results.records import (
    DIFFICULTY_GROUPS,
    CellResult,
    _as_cell,
    _check_counts,
    _task_order,
)
from torchrl_core.tasks import TASK_GROUPS, task_group

__all__ = ["mean_std", "paired_difference", "summarise", "top_k_mean", "wilson_interval"]


def _check_rates(rates: Iterable[float], what: str) -> list[float]:
    values = [float(r) for r in rates]
    if not values:
        raise InputError(f"{what} needs at least one value, got none")
    bad = [r for r in values if not (0.0 <= r <= 1.0)]
    if bad:
        # A percentage (e.g. 85.0) passed as a rate is the usual mistake.
        raise InputError(f"{what}: success rates must be in [0, 1], got {bad[:3]}")
    return values


def top_k_mean(rates: Iterable[float], k: int = 5) -> float:
    """The DP3/MP1 protocol for one run: the mean of the ``k`` highest success rates.

    With fewer than ``k`` evaluations it is the mean of all of them (so a short run is not
    penalised by padding, nor rejected).

    Raises:
        ValueError: if ``rates`` is empty, a rate is outside [0, 1], or ``k < 1``.

    Examples:
        >>> round(top_k_mean([0.1, 0.9, 0.8, 0.2, 1.0, 0.7, 0.6]), 6)
        0.8
        >>> top_k_mean([0.5, 1.0])
        0.75
    """
    check_int(k, "k", minimum=1)
    values = _check_rates(rates, "top_k_mean")
    best = sorted(values, reverse=True)[:k]
    return statistics.fmean(best)


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (``ddof=1``; ``0.0`` for a single value).

    DP3 and MP1 (and the CORE paper) report this std over training seeds.

    Raises:
        ValueError: if ``values`` is empty.

    Examples:
        >>> [round(v, 6) for v in mean_std([0.8, 0.9, 1.0])]
        [0.9, 0.1]
        >>> mean_std([0.5])
        (0.5, 0.0)
    """
    xs = [float(v) for v in values]
    if not xs:
        raise InputError("mean_std needs at least one value, got none")
    return statistics.fmean(xs), statistics.stdev(xs) if len(xs) > 1 else 0.0


def wilson_interval(successes: int, episodes: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a success rate (``successes`` out of ``episodes``).

    Unlike the normal (Wald) interval it stays inside [0, 1] and is sensible at 0 or all
    successes, which is common for easy tasks.

    Raises:
        ValueError / TypeError: if the counts are not integers with ``0 <= successes <=
            episodes``, ``episodes >= 1``, or ``level`` is not in (0, 1).

    Examples:
        >>> lo, hi = wilson_interval(8, 10)
        >>> round(lo, 3), round(hi, 3)
        (0.49, 0.943)
    """
    successes, episodes = _check_counts(
        {"successes": successes, "episodes": episodes}, "wilson_interval"
    )
    if not 0.0 < level < 1.0:
        raise InputError(f"level must be in (0, 1), got {level}")
    return _wilson(successes / episodes, episodes, level)


def _wilson(p: float, n: float, level: float) -> tuple[float, float]:
    """The Wilson score interval of a rate ``p`` measured on ``n`` (possibly effective,
    non-integer) episodes."""
    z = float(norm.ppf(0.5 + level / 2.0))
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n))
    # The bounds are exactly 0 (no successes) and 1 (all successes) in theory; set them so
    # that float rounding does not print 100% as 99.99...
    lo = 0.0 if p == 0.0 else max(0.0, centre - half)
    hi = 1.0 if p == 1.0 else min(1.0, centre + half)
    return lo, hi


def _interval_of_mean(
    rates: list[float], episodes: list[int], successes: int, level: float
) -> tuple[float, float]:
    """A Wilson interval for the mean of ``rates`` (one per task, each measured on its
    ``episodes``): the pooled episodes' interval when every task has as many episodes (the
    pooled rate is then the mean); otherwise one centred on the mean with the effective number
    of episodes ``T^2 / sum(1 / n_t)`` (the binomial variance of an equally weighted mean), so
    that a task with more seeds so far does not pull the interval away from the mean."""
    if len(set(episodes)) == 1:
        return wilson_interval(successes, sum(episodes), level)
    effective = len(episodes) ** 2 / sum(1.0 / n for n in episodes)
    return _wilson(statistics.fmean(rates), effective, level)


def _aggregate(entries: list[dict[str, Any]], level: float) -> dict[str, Any]:
    """Group/average entry from per-task entries of one method (the paper's convention)."""
    out: dict[str, Any] = {
        "tasks": [e["task"] for e in entries],
        "num_tasks": len(entries),
        "num_seeds": min(len(e["seeds"]) for e in entries),  # the fewest seeds of a task
    }
    dp3 = [e["dp3"] for e in entries if e["dp3"] is not None]
    # A group value is only given when every task has one, so that it averages the same tasks
    # as the final-protocol value beside it.
    out["dp3"] = (
        {
            "mean": statistics.fmean(d["mean"] for d in dp3),
            "std": statistics.fmean(d["std"] for d in dp3),
        }
        if dp3 and len(dp3) == len(entries)
        else None
    )
    finals = [e["final"] for e in entries]
    successes = sum(f["successes"] for f in finals)
    episodes = sum(f["episodes"] for f in finals)
    lo, hi = _interval_of_mean(
        [f["mean"] for f in finals], [f["episodes"] for f in finals], successes, level
    )
    out["final"] = {
        "mean": statistics.fmean(f["mean"] for f in finals),
        "std": statistics.fmean(f["std"] for f in finals),
        "successes": successes,
        "episodes": episodes,
        "pooled_rate": successes / episodes,
        "ci_low": lo,
        "ci_high": hi,
    }
    return out


def summarise(
    cells: Iterable[CellResult | Mapping[str, Any]], *, k: int = 5, level: float = 0.95
) -> dict[str, Any]:
    """Both protocols per (task, method), per (difficulty group, method) and on average.

    Per task and method, over its seeds:

    - ``dp3``: ``mean``/``std`` (sample std, 0.0 for one seed) of each seed's top-``k`` mean,
      with ``per_seed`` values; ``None`` if a seed has no periodic evaluations;
    - ``final``: ``mean``/``std`` of each seed's final success rate, ``per_seed``, the pooled
      ``successes``/``episodes`` of all seeds and their Wilson interval ``ci_low``/``ci_high``.

    Per group and for the average (as in the paper's tables): ``mean`` is the mean over tasks
    of the per-task means and ``std`` the mean over tasks of the per-task stds; the final
    protocol adds the Wilson interval of all final episodes of the group pooled when every task
    has the same number of episodes (it is then a CI on the task mean); when they differ (a
    study still running, where some tasks have more seeds), a Wilson interval centred on the
    task mean with the effective number of episodes ``T^2 / sum(1 / n_t)``, so the interval
    always brackets the mean it is printed beside. ``num_tasks`` and
    ``tasks`` say which tasks a method's group value covers. All rates are in [0, 1].

    Raises:
        ValueError: if there are no cells or a (task, method, seed) appears twice.

    Examples:
        >>> cells = [{"task": "reach", "method": "dp3", "seed": s,
        ...           "evaluations": [{"step": 1, "successes": r, "episodes": 10}],
        ...           "final": {"successes": r, "episodes": 10}} for s, r in [(0, 8), (1, 10)]]
        >>> s = summarise(cells)
        >>> s["per_task"]["reach-v3"]["dp3"]["final"]["mean"], s["average"]["dp3"]["dp3"]["mean"]
        (0.9, 0.9)
    """
    check_int(k, "k", minimum=1)
    cell_list = [_as_cell(c) for c in cells]
    if not cell_list:
        raise InputError("summarise needs at least one cell, got none")
    by_key: dict[tuple[str, str], dict[int, CellResult]] = {}
    methods: list[str] = []
    for cell in cell_list:
        if cell.method not in methods:
            methods.append(cell.method)  # first-appearance order: the caller decides the rows
        seeds = by_key.setdefault((cell.task, cell.method), {})
        if cell.seed in seeds:
            raise InputError(
                f"duplicate cell: task={cell.task!r} method={cell.method!r} seed={cell.seed}"
            )
        seeds[cell.seed] = cell
    tasks = sorted({task for task, _ in by_key}, key=_task_order)

    per_task: dict[str, dict[str, Any]] = {}
    for task in tasks:
        per_task[task] = {}
        for method in methods:
            seeds = by_key.get((task, method))
            if not seeds:
                continue
            ordered = [seeds[s] for s in sorted(seeds)]
            entry: dict[str, Any] = {
                "task": task,
                "group": task_group(task),
                "seeds": sorted(seeds),
            }
            if all(c.evaluations for c in ordered):
                tops = [top_k_mean(c.rates, k) for c in ordered]
                mean, std = mean_std(tops)
                entry["dp3"] = {"mean": mean, "std": std, "per_seed": tops}
            else:
                entry["dp3"] = None
            rates = [c.final_rate for c in ordered]
            mean, std = mean_std(rates)
            successes = sum(c.final["successes"] for c in ordered)
            episodes = sum(c.final["episodes"] for c in ordered)
            lo, hi = _interval_of_mean(
                rates, [c.final["episodes"] for c in ordered], successes, level
            )
            entry["final"] = {
                "mean": mean,
                "std": std,
                "per_seed": rates,
                "successes": successes,
                "episodes": episodes,
                "ci_low": lo,
                "ci_high": hi,
            }
            per_task[task][method] = entry

    per_group: dict[str, dict[str, Any]] = {}
    for group in DIFFICULTY_GROUPS:
        group_tasks = [t for t in tasks if t in TASK_GROUPS[group]]
        if not group_tasks:
            continue
        per_group[group] = {}
        for method in methods:
            entries = [per_task[t][method] for t in group_tasks if method in per_task[t]]
            if entries:
                per_group[group][method] = _aggregate(entries, level)
    average = {
        method: _aggregate([per_task[t][method] for t in tasks if method in per_task[t]], level)
        for method in methods
    }
    return {
        "k": k,
        "level": level,
        "methods": methods,
        "tasks": tasks,
        "groups": {g: [t for t in tasks if t in TASK_GROUPS[g]] for g in per_group},
        "per_task": per_task,
        "per_group": per_group,
        "average": average,
    }


def _t_half_width(values: Sequence[float], level: float = 0.95) -> float | None:
    """Half-width of the Student-t interval of the mean of ``values`` (``None`` for one value).

    Examples:
        >>> round(_t_half_width([0.3, -0.1, 0.1]), 4)  # t(0.975, 2) * 0.2 / sqrt(3)
        0.4968
    """
    if len(values) < 2:
        return None
    scale = statistics.stdev(values) / math.sqrt(len(values))
    return float(student_t.ppf(0.5 + level / 2, len(values) - 1)) * scale


def paired_difference(
    summary: Mapping[str, Any], a: str, b: str, *, level: float = 0.95
) -> dict[str, Any]:
    """How much method ``b`` beats method ``a``, paired by task (final-checkpoint protocol).

    For every task both methods have, ``d_i`` is ``b``'s final success rate minus ``a``'s
    (each the mean over its seeds). Returned: the mean of ``d_i`` (which equals the difference
    of the two tables' averages when both cover the same tasks), a Student-t interval over
    tasks (it counts task-to-task variation, the larger uncertainty here, not episode noise),
    and how many tasks ``b`` wins, loses and ties.

    Returns:
        ``{"a", "b", "tasks", "num_tasks", "mean", "ci_low", "ci_high", "wins", "losses",
        "ties", "per_task"}`` (rates in [-1, 1]; the interval is ``None`` for one task).

    Raises:
        ValueError: a method not in the summary, or no task that both have.

    Examples:
        >>> cells = [{"task": t, "method": m, "seed": 0, "evaluations": [],
        ...           "final": {"successes": n, "episodes": 10}}
        ...          for t, m, n in [("reach", "dp3", 5), ("reach", "dp3+core", 7),
        ...                          ("push", "dp3", 4), ("push", "dp3+core", 4)]]
        >>> d = paired_difference(summarise(cells), "dp3", "dp3+core")
        >>> round(d["mean"], 3), d["wins"], d["ties"], d["num_tasks"]
        (0.1, 1, 1, 2)
    """
    for m in (a, b):
        if m not in summary["methods"]:
            raise InputError(f"method {m!r} is not in the summary; accepted: {summary['methods']}")
    per_task = {
        t: entry[b]["final"]["mean"] - entry[a]["final"]["mean"]
        for t, entry in summary["per_task"].items()
        if a in entry and b in entry
    }
    if not per_task:
        raise InputError(f"methods {a!r} and {b!r} share no task")
    diffs = list(per_task.values())
    mean = statistics.fmean(diffs)
    half = _t_half_width(diffs, level)
    lo, hi = (None, None) if half is None else (mean - half, mean + half)
    return {
        "a": a,
        "b": b,
        "tasks": list(per_task),
        "num_tasks": len(diffs),
        "mean": mean,
        "ci_low": lo,
        "ci_high": hi,
        "wins": sum(d > 0 for d in diffs),
        "losses": sum(d < 0 for d in diffs),
        "ties": sum(d == 0 for d in diffs),
        "per_task": per_task,
    }
