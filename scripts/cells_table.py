"""Prints a Markdown table of a study's kept cells, one value per seed: for a results page's status.

The study report (``scripts/report_from_cells.sh``) averages over seeds; while a study is still
running, the per-seed values are what a reader wants to see: which cells are in, and how far one
training seed moves a cell. Rows are tasks, columns methods, each entry the final success % of
seeds 0, 1, ... (``·`` where a seed has not run yet), in the order the cells are listed.

With ``--config``, rows and columns follow the study's own task and method lists (tasks with
no cell yet included), and only its cells are shown.

A results page keeps such a table between ``<!-- cells_table: CONFIG SETTING -->`` and
``<!-- /cells_table -->``; ``--update PAGE`` rewrites every such block of the page from the cells
of ``docs/results/CONFIG/cells/SETTING`` (the tests check the committed pages are current).

Usage:
    python scripts/cells_table.py docs/results/headline_state/cells/default --config headline_state \
        [--methods mp1 mp1+core]
    python scripts/cells_table.py --update docs/results/headline_state/README.md
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from torchrl_core.persistence import atomic_write_text
from torchrl_core.pipeline.study import _read_cell_result, load_study_config


def _finals(folder: Path) -> dict[tuple[str, str, int], float]:
    """(task, method, seed) -> final success % of every single-task cell under ``folder``."""
    finals = {}
    for file in sorted(folder.rglob("result.json")):
        for cell in _read_cell_result(file)["cells"]:
            final = cell["final"]
            finals[cell["task"], cell["method"], cell["seed"]] = (
                100.0 * final["successes"] / final["episodes"]
            )
    return finals


def _first_seen(values: list) -> list:
    return list(dict.fromkeys(values))


def table(
    finals: dict[tuple[str, str, int], float],
    methods: list[str] | None = None,
    tasks: list[str] | None = None,
    seeds: list[int] | None = None,
) -> str:
    """The Markdown table: one row per task, ``s0 / s1 / ...`` per method, and a row of seed means."""
    keys = list(finals)
    tasks = tasks or _first_seen([t for t, _, _ in keys])
    methods = methods or _first_seen([m for _, m, _ in keys])
    seeds = seeds or sorted({s for _, _, s in keys})
    unknown = sorted(set(methods) - {m for _, m, _ in keys})
    if unknown:
        raise ValueError(
            f"no kept cell has method(s) {unknown}; the cells have {_first_seen([m for _, m, _ in keys])}"
        )

    def entry(task: str, method: str) -> str:
        return " / ".join(
            f"{finals[task, method, s]:.0f}" if (task, method, s) in finals else "·" for s in seeds
        )

    lines = [
        "| task | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    lines += [
        f"| {t.removesuffix('-v3')} | " + " | ".join(entry(t, m) for m in methods) + " |"
        for t in tasks
    ]
    # a seed's mean only over the tasks where every listed method has that seed: a fair comparison
    for s in seeds:
        done = [t for t in tasks if all((t, m, s) in finals for m in methods)]
        if done:
            row = " | ".join(
                f"{sum(finals[t, m, s] for t in done) / len(done):.1f}" for m in methods
            )
            lines.append(
                f"| **mean, seed {s} ({len(done)} task{'s' * (len(done) != 1)})** | {row} |"
            )
    return "\n".join(lines)


ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(<!-- cells_table: (\S+) (\S+) -->\n)(.*?)(<!-- /cells_table -->)", re.S)


def config_table(config: str, cells: Path, methods: list[str] | None = None) -> str:
    """The table of ``cells`` in the order of the study ``config`` (its tasks, seeds, methods)."""
    cfg = load_study_config(config)
    tasks, seeds = cfg.policy_tasks, list(cfg.seeds)
    finals = {k: v for k, v in _finals(cells).items() if k[0] in tasks and k[2] in seeds}
    ran = {m for _, m, _ in finals}
    return table(finals, methods or [m for m in cfg.methods if m in ran], tasks, seeds)


def updated_page(text: str) -> str:
    """``text`` with each marked block replaced by the current table of its study's cells."""

    def block(match: re.Match) -> str:
        cells = ROOT / "docs/results" / match[2] / "cells" / match[3]
        return f"{match[1]}{config_table(match[2], cells)}\n{match[5]}"

    return BLOCK.sub(block, text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cells", type=Path, nargs="?", help="a folder of kept cells (recursive)")
    parser.add_argument("--methods", nargs="+", help="the columns, in this order (default: all)")
    parser.add_argument("--config", help="a study config: its task, method and seed order")
    parser.add_argument("--update", type=Path, help="rewrite this page's marked tables")
    args = parser.parse_args(argv)
    if args.update:
        text = args.update.read_text()
        if not BLOCK.search(text):
            print(
                f"error: {args.update} has no <!-- cells_table: CONFIG SETTING --> block.",
                file=sys.stderr,
            )
            return 2
        atomic_write_text(args.update, updated_page(text))
        print(f"[cells_table] {args.update} updated")
        return 0
    if args.cells is None or not args.cells.is_dir():
        print(f"error: {args.cells} is not a folder of cells.", file=sys.stderr)
        return 2
    finals = _finals(args.cells)
    if not finals:
        print(f"error: no result.json under {args.cells}.", file=sys.stderr)
        return 2
    try:
        if args.config:
            print(config_table(args.config, args.cells, args.methods))
        else:
            print(table(finals, args.methods))
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
