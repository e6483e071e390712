"""Paper-style markdown tables of a summary, with the paper's reference numbers beside them."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from torchrl_core.errors import InputError, InputTypeError
from torchrl_core.pipeline.results.records import DIFFICULTY_GROUPS, PROTOCOLS
from torchrl_core.pipeline.results.statistics import paired_difference
from torchrl_core.tasks import resolve_task_name, task_group

__all__ = ["default_comparisons", "markdown_tables"]


def default_comparisons(methods: Sequence[str]) -> list[tuple[str, str]]:
    """The pairs a report compares: ``(x, x+core)``, ``(x+text, x+core)``,
    ``(x+text_only, x+core)`` and ``(x+random_task_goal, x+core)`` for each backbone ``x`` (CORE
    minus each baseline and control: the fixed random vector per task is the control a
    single-task study reads CORE against), then each other variant of ``x`` (an ablation row)
    against ``x+core`` (the ablation minus CORE).

    Examples:
        >>> default_comparisons(["dp3", "dp3+text", "dp3+core", "mp1+core", "mp1+no_z_goal"])
        [('dp3', 'dp3+core'), ('dp3+text', 'dp3+core'), ('mp1+core', 'mp1+no_z_goal')]
        >>> default_comparisons(["mp1", "mp1+core", "mp1+random_task_goal"])
        [('mp1', 'mp1+core'), ('mp1+random_task_goal', 'mp1+core')]
    """
    pairs = []
    for core in [m for m in methods if m.endswith("+core")]:
        base = core[: -len("+core")]
        refs = (base, f"{base}+text", f"{base}+text_only", f"{base}+random_task_goal")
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
        raise InputError(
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
            raise InputTypeError(
                f"paper_reference[{method!r}] must be a dict {{group_or_task: percent}}, "
                f"got {type(values).__name__}"
            )
        row: dict[str, str] = {}
        for key, value in values.items():
            pair = value if isinstance(value, (list, tuple)) else (value,)
            if len(pair) not in (1, 2) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in pair
            ):
                raise InputTypeError(
                    f"paper_reference[{method!r}][{key!r}] must be a percentage or a "
                    f"(mean, std) pair of percentages, got {value!r}"
                )
            if not 0.0 <= pair[0] <= 100.0:
                raise InputError(
                    f"paper_reference[{method!r}][{key!r}] must be a percentage in [0, 100], "
                    f"got {pair[0]}"
                )
            text = f"{pair[0]:.1f}" + (f" ± {pair[1]:.1f}" if len(pair) == 2 else "")
            row[_reference_key(key)] = text
        out[str(method).strip().lower()] = (str(method).strip(), row)
    return out


def _check_protocol(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise InputError(f"protocol must be one of {list(PROTOCOLS)}, got {protocol!r}")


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
        >>> from torchrl_core.pipeline.results import summarise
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

    # a running study: some tasks have more seeds (episodes) than others for one method
    uneven = any(
        len({e[m]["final"]["episodes"] for e in summary["per_task"].values() if m in e}) > 1
        for m in methods
    )
    note = (
        "Success rate in %, mean ± sample std over seeds"
        + (
            f", with the {summary['level']:.0%} Wilson interval of all final episodes pooled "
            "in brackets (it covers episode sampling only, not seed-to-seed variation"
            + (
                "; where a method's tasks have unequal numbers of episodes, as here, its group "
                "and average intervals are centred on the task mean, with the effective number "
                "of episodes T^2 / sum(1/n_t)"
                if uneven
                else ""
            )
            + ")"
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
