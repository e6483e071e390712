"""Evaluation records -> the two evaluation protocols, paper-style tables, training curves.

One training run (a *cell*: one task, one method, one seed) is recorded as a plain, JSON-ready
dict (see :class:`CellResult`)::

    {"task": "drawer-open-v3", "method": "dp3+core", "seed": 0,
     "evaluations": [{"step": 1000, "successes": 18, "episodes": 20}, ...],
     "final": {"successes": 87, "episodes": 100}}

Two protocols turn cells into numbers:

- ``"dp3"``: the protocol of DP3 and MP1 (and the CORE paper's Table 1): per seed, the mean of
  the ``k = 5`` best periodic evaluation success rates; then mean and std over seeds. It picks
  the best evaluations after the fact, so it is optimistic.
- ``"final"``: the honest one: per seed, the success rate of the final (EMA) checkpoint on its
  own evaluation episodes; then mean and std over seeds, plus a Wilson interval on all final
  episodes of all seeds pooled.

Difficulty groups and the average follow the paper's tables: the mean over tasks of the
per-task means, and the std likewise the mean over tasks of the per-task stds. (That is how
the paper's Table 1 averages are made: e.g. DP3's 81.5 +- 2.2 is the task-weighted mean of its
group entries, 91.0 +- 1.0 on 21 Easy, 78.9 +- 4.3 on 9 Medium, 52.5 +- 1.5 on 5 Hard and
74.3 +- 4.4 on 4 Very Hard tasks.)
"""

from __future__ import annotations

import io
import json
import math
import os
import platform
import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from torchrl_core._io import atomic_write_bytes
from torchrl_core.pipeline.study_statistics import comparison_table
from torchrl_core.tasks import ALL_TASKS, TASK_GROUPS, resolve_task_name, task_group

__all__ = [
    "DIFFICULTY_GROUPS",
    "PROTOCOLS",
    "CellResult",
    "markdown_tables",
    "mean_std",
    "default_comparisons",
    "paired_difference",
    "plot_final_success",
    "plot_success_sweep",
    "plot_training_curves",
    "read_results",
    "summarise",
    "top_k_mean",
    "wilson_interval",
    "write_report",
]

# Column order and headings of the paper's Table 1.
DIFFICULTY_GROUPS: dict[str, str] = {
    "easy": "Easy",
    "medium": "Medium",
    "hard": "Hard",
    "very_hard": "Very Hard",
}

# One sentence per protocol; the report prints these verbatim.
PROTOCOLS: dict[str, str] = {
    "dp3": (
        "DP3/MP1 protocol: for each seed, the mean of the {k} best success rates among the "
        "periodic evaluations during training (all of them if there are fewer than {k}), "
        "then mean +- sample std over seeds; it selects the best evaluations after the fact "
        "and is therefore optimistic."
    ),
    "final": (
        "Final-checkpoint (honest) protocol: for each seed, the success rate of the final EMA "
        "checkpoint on its own evaluation episodes, then mean +- sample std over seeds, with a "
        "{level:.0%} Wilson score interval on all final episodes of all seeds pooled."
    ),
}

_CELL_KEYS = ("task", "method", "seed", "evaluations", "final")
_EVAL_KEYS = ("step", "successes", "episodes")
_FINAL_KEYS = ("successes", "episodes")


# ---------------------------------------------------------------------------------------------
# Data model
# ---------------------------------------------------------------------------------------------


def _check_keys(obj: Any, accepted: Sequence[str], where: str) -> None:
    if not isinstance(obj, Mapping):
        raise TypeError(
            f"{where} must be a dict with keys {list(accepted)}, got {type(obj).__name__}"
        )
    missing = [key for key in accepted if key not in obj]
    unknown = [key for key in obj if key not in accepted]
    if missing or unknown:
        raise ValueError(
            f"{where}: missing keys {missing}, unknown keys {unknown}; "
            f"accepted keys are exactly {list(accepted)}"
        )


def _check_int(value: Any, where: str, minimum: int | None = None) -> int:
    # bool is an int subclass; True as an episode count is always a bug.
    if not isinstance(value, int) or isinstance(value, bool):
        raise TypeError(f"{where} must be an integer, got {value!r} ({type(value).__name__})")
    if minimum is not None and value < minimum:
        raise ValueError(f"{where} must be an integer >= {minimum}, got {value}")
    return value


def _check_counts(obj: Mapping[str, Any], where: str) -> tuple[int, int]:
    episodes = _check_int(obj["episodes"], f"{where}.episodes", minimum=1)
    successes = _check_int(obj["successes"], f"{where}.successes", minimum=0)
    if successes > episodes:
        raise ValueError(f"{where}.successes must be in [0, episodes={episodes}], got {successes}")
    return successes, episodes


@dataclass(frozen=True)
class CellResult:
    """The evaluation record of one training run (one task, one method, one seed).

    Attributes:
        task: Meta-World v3 task name; given with or without ``-v3``, stored canonical.
        method: method name, e.g. ``"dp3"`` or ``"dp3+core"`` (any non-empty string).
        seed: training seed.
        evaluations: periodic evaluations during training, ``{"step", "successes",
            "episodes"}`` each, stored sorted by step (steps must be distinct). May be empty
            (then the cell has no DP3-protocol value).
        final: ``{"successes", "episodes"}`` of the honest evaluation of the final (EMA)
            checkpoint.

    Raises:
        TypeError / ValueError: naming the bad field and what it accepts.

    Examples:
        >>> cell = CellResult.from_dict({
        ...     "task": "drawer-open", "method": "dp3", "seed": 0,
        ...     "evaluations": [{"step": 200, "successes": 9, "episodes": 10},
        ...                     {"step": 100, "successes": 5, "episodes": 10}],
        ...     "final": {"successes": 80, "episodes": 100}})
        >>> cell.task, cell.steps, cell.rates, cell.final_rate
        ('drawer-open-v3', [100, 200], [0.5, 0.9], 0.8)
        >>> CellResult.from_dict(cell.to_dict()) == cell
        True
    """

    task: str
    method: str
    seed: int
    evaluations: tuple[Mapping[str, int], ...] = field(default_factory=tuple)
    final: Mapping[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Normalise into fresh plain dicts so that later edits of the caller's lists or dicts
        # cannot change a validated record.
        object.__setattr__(self, "task", resolve_task_name(self.task))
        if not isinstance(self.method, str) or not self.method.strip():
            raise ValueError(f"method must be a non-empty string, got {self.method!r}")
        object.__setattr__(self, "method", self.method.strip())
        _check_int(self.seed, "seed")
        if isinstance(self.evaluations, (str, bytes, Mapping)) or not isinstance(
            self.evaluations, Iterable
        ):
            raise TypeError(
                "evaluations must be a list of {'step', 'successes', 'episodes'} dicts, got "
                f"{type(self.evaluations).__name__}"
            )
        evaluations = []
        for i, ev in enumerate(self.evaluations):
            where = f"evaluations[{i}]"
            _check_keys(ev, _EVAL_KEYS, where)
            step = _check_int(ev["step"], f"{where}.step", minimum=0)
            successes, episodes = _check_counts(ev, where)
            evaluations.append({"step": step, "successes": successes, "episodes": episodes})
        evaluations.sort(key=lambda ev: ev["step"])
        steps = [ev["step"] for ev in evaluations]
        duplicated = sorted({s for s in steps if steps.count(s) > 1})
        if duplicated:
            raise ValueError(f"evaluations: each step must appear once, repeated: {duplicated}")
        object.__setattr__(self, "evaluations", tuple(evaluations))
        _check_keys(self.final, _FINAL_KEYS, "final")
        successes, episodes = _check_counts(self.final, "final")
        object.__setattr__(self, "final", {"successes": successes, "episodes": episodes})

    @property
    def steps(self) -> list[int]:
        """Training steps of the periodic evaluations, ascending."""
        return [ev["step"] for ev in self.evaluations]

    @property
    def rates(self) -> list[float]:
        """Success rates in [0, 1] of the periodic evaluations, in step order."""
        return [ev["successes"] / ev["episodes"] for ev in self.evaluations]

    @property
    def final_rate(self) -> float:
        """Success rate in [0, 1] of the final checkpoint."""
        return self.final["successes"] / self.final["episodes"]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable copy (the format :meth:`from_dict` reads)."""
        return {
            "task": self.task,
            "method": self.method,
            "seed": self.seed,
            "evaluations": [dict(ev) for ev in self.evaluations],
            "final": dict(self.final),
        }

    @classmethod
    def from_dict(cls, record: Mapping[str, Any]) -> CellResult:
        """Builds a validated cell from a record dict with exactly the keys
        ``task, method, seed, evaluations, final``."""
        _check_keys(record, _CELL_KEYS, "cell record")
        return cls(**{key: record[key] for key in _CELL_KEYS})


def _as_cell(cell: CellResult | Mapping[str, Any]) -> CellResult:
    return cell if isinstance(cell, CellResult) else CellResult.from_dict(cell)


# ---------------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------------


def _check_rates(rates: Iterable[float], what: str) -> list[float]:
    values = [float(r) for r in rates]
    if not values:
        raise ValueError(f"{what} needs at least one value, got none")
    bad = [r for r in values if not (0.0 <= r <= 1.0)]
    if bad:
        # A percentage (e.g. 85.0) passed as a rate is the usual mistake.
        raise ValueError(f"{what}: success rates must be in [0, 1], got {bad[:3]}")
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
    _check_int(k, "k", minimum=1)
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
        raise ValueError("mean_std needs at least one value, got none")
    return statistics.fmean(xs), statistics.stdev(xs) if len(xs) > 1 else 0.0


def _normal_quantile(p: float) -> float:
    try:
        from scipy.stats import norm
    except ImportError:  # scipy is optional: the standard library's quantile is as exact here
        return statistics.NormalDist().inv_cdf(p)
    return float(norm.ppf(p))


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
        raise ValueError(f"level must be in (0, 1), got {level}")
    z = _normal_quantile(0.5 + level / 2.0)
    n, p = episodes, successes / episodes
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n))
    # The bounds are exactly 0 (no successes) and 1 (all successes) in theory; set them so
    # that float rounding does not print 100% as 99.99...
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == episodes else min(1.0, centre + half)
    return lo, hi


# ---------------------------------------------------------------------------------------------
# Summary
# ---------------------------------------------------------------------------------------------


def _task_order(task: str) -> tuple[int, int]:
    return list(DIFFICULTY_GROUPS).index(task_group(task)), ALL_TASKS.index(task)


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
    lo, hi = wilson_interval(successes, episodes, level)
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
    protocol adds the Wilson interval of all final episodes of the group pooled (equal to a
    CI on the task mean when every task has the same number of episodes). ``num_tasks`` and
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
    _check_int(k, "k", minimum=1)
    cell_list = [_as_cell(c) for c in cells]
    if not cell_list:
        raise ValueError("summarise needs at least one cell, got none")
    by_key: dict[tuple[str, str], dict[int, CellResult]] = {}
    methods: list[str] = []
    for cell in cell_list:
        if cell.method not in methods:
            methods.append(cell.method)  # first-appearance order: the caller decides the rows
        seeds = by_key.setdefault((cell.task, cell.method), {})
        if cell.seed in seeds:
            raise ValueError(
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
            lo, hi = wilson_interval(successes, episodes, level)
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
            raise ValueError(f"method {m!r} is not in the summary; accepted: {summary['methods']}")
    per_task = {
        t: entry[b]["final"]["mean"] - entry[a]["final"]["mean"]
        for t, entry in summary["per_task"].items()
        if a in entry and b in entry
    }
    if not per_task:
        raise ValueError(f"methods {a!r} and {b!r} share no task")
    diffs = list(per_task.values())
    mean = statistics.fmean(diffs)
    lo = hi = None
    if len(diffs) > 1:
        from scipy.stats import t as student_t

        half = student_t.ppf(0.5 + level / 2, len(diffs) - 1) * statistics.stdev(diffs)
        lo, hi = mean - half / math.sqrt(len(diffs)), mean + half / math.sqrt(len(diffs))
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


def default_comparisons(methods: Sequence[str]) -> list[tuple[str, str]]:
    """The pairs a report compares: ``(x, x+core)``, ``(x+text, x+core)`` and
    ``(x+text_only, x+core)`` for each backbone ``x``, then each other variant of ``x`` (an
    ablation row) against ``x+core``.

    Examples:
        >>> default_comparisons(["dp3", "dp3+text", "dp3+core", "mp1+core", "mp1+no_z_goal"])
        [('dp3', 'dp3+core'), ('dp3+text', 'dp3+core'), ('mp1+core', 'mp1+no_z_goal')]
    """
    pairs = []
    for core in [m for m in methods if m.endswith("+core")]:
        base = core[: -len("+core")]
        refs = (base, f"{base}+text", f"{base}+text_only")
        pairs += [(ref, core) for ref in refs if ref in methods]
        pairs += [(core, m) for m in methods if m.startswith(f"{base}+") and m not in (core, *refs)]
    return pairs


def _differences_table(summary: Mapping[str, Any], pairs: Sequence[tuple[str, str]]) -> str:
    rows = []
    for a, b in pairs:
        d = paired_difference(summary, a, b, level=summary["level"])
        ci = (
            "—" if d["ci_low"] is None else f"[{100 * d['ci_low']:+.1f}, {100 * d['ci_high']:+.1f}]"
        )
        rows.append(
            [
                f"{b} − {a}",
                f"{100 * d['mean']:+.1f}",
                ci,
                f"{d['wins']} / {d['losses']} / {d['ties']}",
                str(d["num_tasks"]),
            ]
        )
    header = [
        "difference",
        "mean (points)",
        f"{summary['level']:.0%} CI over tasks",
        "tasks won / lost / tied",
        "tasks",
    ]
    return _table(header, rows)


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------

_AVERAGE_KEYS = ("average", "avg", "avg.", "mean")


def _reference_key(key: str) -> str:
    """``"Very Hard"``/``"very_hard"`` -> ``"very_hard"``, ``"Avg."`` -> ``"average"``, task
    names -> canonical task names."""
    norm = key.strip().lower()
    if norm in _AVERAGE_KEYS:
        return "average"
    as_group = norm.replace(" ", "_").replace("-", "_")
    if as_group in DIFFICULTY_GROUPS:
        return as_group
    try:
        return resolve_task_name(key)
    except ValueError:
        raise ValueError(
            f"paper_reference key {key!r} is neither a difficulty group "
            f"({', '.join(DIFFICULTY_GROUPS.values())}), the average ('average' or 'avg') "
            f"nor a Meta-World task name"
        ) from None


def _normalise_reference(
    paper_reference: Mapping[str, Mapping[str, Any]] | None,
) -> dict[str, tuple[str, dict[str, str]]]:
    """{method (lower case): (method as given, {canonical key: formatted percent})}; values
    are percentages, a number or a ``(mean, std)`` pair."""
    out: dict[str, tuple[str, dict[str, str]]] = {}
    for method, values in (paper_reference or {}).items():
        if not isinstance(values, Mapping):
            raise TypeError(
                f"paper_reference[{method!r}] must be a dict {{group_or_task: percent}}, "
                f"got {type(values).__name__}"
            )
        row: dict[str, str] = {}
        for key, value in values.items():
            pair = value if isinstance(value, (list, tuple)) else (value,)
            if len(pair) not in (1, 2) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in pair
            ):
                raise TypeError(
                    f"paper_reference[{method!r}][{key!r}] must be a percentage or a "
                    f"(mean, std) pair of percentages, got {value!r}"
                )
            if not 0.0 <= pair[0] <= 100.0:
                raise ValueError(
                    f"paper_reference[{method!r}][{key!r}] must be a percentage in [0, 100], "
                    f"got {pair[0]}"
                )
            text = f"{pair[0]:.1f}" + (f" ± {pair[1]:.1f}" if len(pair) == 2 else "")
            row[_reference_key(key)] = text
        out[str(method).strip().lower()] = (str(method).strip(), row)
    return out


def _check_protocol(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {list(PROTOCOLS)}, got {protocol!r}")


def _fmt(entry: dict[str, Any] | None, protocol: str, expected_tasks: int | None = None) -> str:
    if entry is None:
        return "—"  # the method was not run on this task / group
    if entry[protocol] is None:
        return "n/a"  # run, but without periodic evaluations
    value = entry[protocol]
    seeds = len(entry["seeds"]) if "seeds" in entry else entry.get("num_seeds", 2)
    # one seed has no seed-to-seed spread: no '± 0.0' that would read as a measured one
    text = f"{100 * value['mean']:.1f}"
    text += f" ± {100 * value['std']:.1f}" if seeds > 1 else " (1 seed)"
    if protocol == "final":
        text += f" [{100 * value['ci_low']:.1f}, {100 * value['ci_high']:.1f}]"
    if expected_tasks is not None and entry["num_tasks"] != expected_tasks:
        # The method lacks some of the group's tasks: its average covers other tasks.
        text += f" ({entry['num_tasks']}/{expected_tasks} tasks)"
    return text


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join([" --- "] * len(header)) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def markdown_tables(
    summary: Mapping[str, Any],
    protocol: str = "dp3",
    *,
    paper_reference: Mapping[str, Mapping[str, Any]] | None = None,
) -> str:
    """Table-1-like and Table-2-like markdown tables of one protocol of a :func:`summarise`
    result, in percent, "mean ± std" (the final protocol adds the Wilson interval in brackets).

    Table 1: rows = methods, columns = the difficulty groups that have tasks (with their task
    counts) and the average. Table 2: rows = tasks, columns = methods. ``paper_reference``
    ({method: {group_or_task: percent or (mean, std)}}) adds the paper's numbers beside ours,
    as rows / columns labelled "paper (reported)"; they are copied, never recomputed.

    Raises:
        ValueError: for an unknown protocol or a paper_reference key that is neither a group,
            the average nor a task.

    Examples:
        >>> cells = [{"task": "reach", "method": "dp3", "seed": 0,
        ...           "evaluations": [{"step": 1, "successes": 9, "episodes": 10}],
        ...           "final": {"successes": 8, "episodes": 10}}]
        >>> print(markdown_tables(summarise(cells)).splitlines()[2])
        | Method | Easy (1) | Average (1) |
    """
    _check_protocol(protocol)
    reference = _normalise_reference(paper_reference)
    methods: list[str] = list(summary["methods"])
    groups = [g for g in DIFFICULTY_GROUPS if g in summary["per_group"]]
    n_tasks = len(summary["tasks"])
    label = "DP3/MP1 protocol" if protocol == "dp3" else "final-checkpoint protocol"

    header = ["Method"]
    header += [f"{DIFFICULTY_GROUPS[g]} ({len(summary['groups'][g])})" for g in groups]
    header.append(f"Average ({n_tasks})")
    rows = []
    ours_lower = {m.lower() for m in methods}
    for method in methods:
        row = [method]
        for g in groups:
            row.append(
                _fmt(summary["per_group"][g].get(method), protocol, len(summary["groups"][g]))
            )
        row.append(_fmt(summary["average"][method], protocol, n_tasks))
        rows.append(row)
        if method.lower() in reference:
            _, ref = reference[method.lower()]
            rows.append(
                [f"{method}: paper (reported)"]
                + [ref.get(g, "—") for g in groups]
                + [ref.get("average", "—")]
            )
    for method_lower, (name, ref) in reference.items():
        if method_lower not in ours_lower:  # a paper baseline we did not run
            rows.append(
                [f"{name}: paper (reported)"]
                + [ref.get(g, "—") for g in groups]
                + [ref.get("average", "—")]
            )
    table1 = _table(header, rows)

    ref_columns = [
        (name, ref) for name, ref in reference.values() if any(t in ref for t in summary["tasks"])
    ]
    header2 = ["Task", "Group"] + methods + [f"{m}: paper (reported)" for m, _ in ref_columns]
    rows2 = []
    for task in summary["tasks"]:
        entries = summary["per_task"][task]
        row = [task, DIFFICULTY_GROUPS[task_group(task)]]
        row += [_fmt(entries.get(m), protocol) for m in methods]
        row += [ref.get(task, "—") for _, ref in ref_columns]
        rows2.append(row)
    table2 = _table(header2, rows2)

    note = (
        "Success rate in %, mean ± sample std over seeds"
        + (
            f", with the {summary['level']:.0%} Wilson interval of all final episodes pooled "
            "in brackets (it covers episode sampling only, not seed-to-seed variation)"
            if protocol == "final"
            else f" of each seed's top-{summary['k']} evaluation mean"
        )
        + ". Group and average values are the mean over tasks of the per-task mean and of "
        "the per-task std, as in the paper; '(1 seed)': no std (a single seed, or a task "
        "with one); '(m/n tasks)' marks a method that lacks some "
        "of the column's tasks; '—': not run; 'n/a': some run has no periodic evaluations."
    )
    return (
        f"**Table 1-like: success by difficulty group ({label})**\n\n{table1}\n\n"
        f"**Table 2-like: success per task ({label})**\n\n{table2}\n\n{note}\n"
    )


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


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
        raise ValueError("plot_training_curves needs at least one cell, got none")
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
        ValueError: plot_success_sweep needs at least one series with a point, got none
        >>> shutil.rmtree(folder)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    lines = {m: sorted(points) for m, points in series.items() if points}
    if not lines:
        raise ValueError("plot_success_sweep needs at least one series with a point, got none")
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


def read_results(path: str | os.PathLike) -> tuple[list[CellResult], dict[str, Any]]:
    """Reads a ``results.json`` written by :func:`write_report`: validated cells and summary.

    Returns:
        ``(cells, summary)``: the :class:`CellResult` s and the :func:`summarise` dict.

    Raises:
        ValueError: if the file lacks the ``cells`` or ``summary`` entry.

    Examples:
        >>> import json, shutil, tempfile
        >>> from pathlib import Path
        >>> folder = Path(tempfile.mkdtemp())
        >>> cell = CellResult("reach", "dp3", 0, evaluations=[{"step": 1, "successes": 9,
        ...                   "episodes": 10}], final={"successes": 8, "episodes": 10})
        >>> paths = write_report([cell], folder, title="demo")
        >>> cells, summary = read_results(paths["results"])
        >>> cells == [cell], summary["average"]["dp3"]["final"]["mean"]
        (True, 0.8)
        >>> _ = (folder / "other.json").write_text(json.dumps({"cells": []}))
        >>> read_results(folder / "other.json")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: ...other.json is not a results.json of write_report (needs 'cells', 'summary')
        >>> shutil.rmtree(folder)
    """
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or "cells" not in data or "summary" not in data:
        raise ValueError(f"{path} is not a results.json of write_report (needs 'cells', 'summary')")
    return [CellResult.from_dict(c) for c in data["cells"]], data["summary"]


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
    ``final_success.png`` (:func:`plot_final_success`) and ``training_curves.png`` into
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
        ``{"results": ..., "report": ..., "plot": ..., "final_plot": ...}`` paths.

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
    pairs = default_comparisons(summary["methods"])
    for a, b in comparisons:  # fail before writing anything
        for m in (a, b):
            if m not in summary["methods"]:
                raise ValueError(
                    f"comparison row {m!r} is not in the results; accepted: {summary['methods']}"
                )
        if (a, b) not in pairs:
            pairs.append((a, b))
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
        f"{len(cell_list)} results (task x method x seed; a multi-task policy gives one per task): {len(summary['tasks'])} task(s), methods "
        f"{', '.join(summary['methods'])}, seeds {', '.join(map(str, seeds))}.\n",
        "## Protocols\n",
        "- " + PROTOCOLS["dp3"].format(k=k),
        "- " + PROTOCOLS["final"].format(level=level) + "\n",
    ]
    if reference:
        parts.append(
            "Rows and columns labelled **paper (reported)** are numbers copied from the "
            "paper, not recomputed here; they come from the paper's own task set and seeds "
            "(the CORE paper's Meta-World Table 1 groups have 21/9/5/4 tasks, this package's "
            f"{'/'.join(str(len(TASK_GROUPS[g])) for g in DIFFICULTY_GROUPS)}), so compare "
            "them only where the tasks match. The paper does not restate its Meta-World "
            "protocol beyond mean and std over three seeds; its baselines DP3 and MP1 use the "
            "top-5 protocol, so its numbers are shown beside both protocols' tables.\n"
        )
    n_evals = sorted({len(c.evaluations) for c in cell_list if c.evaluations})
    if n_evals and n_evals[0] <= k:
        # the paper's protocol selects the best 5 of 15 evaluations; with <= k it is a plain mean
        count = str(n_evals[0]) if len(n_evals) == 1 else f"{n_evals[0]} to {n_evals[-1]}"
        parts.append(
            f"**The DP3/MP1 column is not the paper's protocol here**: cells have {count} "
            f"periodic evaluations, so where there are at most {k} 'top-{k}' is the mean of all "
            f"of them (early checkpoints included), not the best {k} of 15 as in DP3 and MP1.\n"
        )
    parts += [
        f"## DP3/MP1 protocol (top-{k} evaluations)\n",
        markdown_tables(summary, "dp3", paper_reference=paper_reference),
        "## Final-checkpoint protocol (honest)\n",
        markdown_tables(summary, "final", paper_reference=paper_reference),
        f"![final success per method]({bars_path.name})\n",
    ]
    if pairs:
        parts += [
            "## Paired differences (final-checkpoint protocol)\n",
            "Per task, the second method's final success minus the first's (each averaged "
            "over its seeds), then the mean over tasks with a Student-t interval over tasks: "
            "an interval that contains 0 means the difference is not resolved at this "
            "number of tasks.\n",
            _differences_table(summary, pairs) + "\n",
        ]
        if len(seeds) > 1:
            parts += [
                "## Paired over task x seed (stratified bootstrap)\n",
                "Each (task, seed) of the second method against the same (task, seed) of the "
                "first: the mean difference, the interquartile mean (IQM: the mean of the "
                "middle 50 % of the task x seed scores) of each and their difference, and the "
                "probability that a seed of the second beats a seed of the first on a task "
                "(ties one half), averaged over tasks (0.50: no difference). Intervals: "
                "stratified bootstrap, seeds resampled within each task with the same draws "
                "for both methods, 2000 replicates (Agarwal et al. 2021). Tasks are fixed: the "
                "intervals cover seed-to-seed and episode variation on these tasks, not "
                "other tasks."
                + (
                    f" With {len(seeds)} seeds a bootstrap sees only the seeds drawn and its "
                    "intervals are too narrow; read them as a lower bound on the uncertainty."
                    if len(seeds) < 5
                    else ""
                )
                + "\n",
                comparison_table(cell_list, pairs, level=level) + "\n",
            ]
    parts += [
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
    }


# ---------------------------------------------------------------------------------------------
# Study report sections
# ---------------------------------------------------------------------------------------------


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
