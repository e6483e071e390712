"""Study results as records: :class:`CellResult` (one cell: a task, a method, a seed, its
evaluations), their validation, and reading them back from ``results.json``."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchrl_core._validation import check_int
from torchrl_core.errors import InputError, InputTypeError
from torchrl_core.tasks import ALL_TASKS, resolve_task_name, task_group

__all__ = ["CellResult", "DIFFICULTY_GROUPS", "PROTOCOLS", "read_results"]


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


def _check_keys(obj: Any, accepted: Sequence[str], where: str) -> None:
    if not isinstance(obj, Mapping):
        raise InputTypeError(
            f"{where} must be a dict with keys {list(accepted)}, got {type(obj).__name__}"
        )
    missing = [key for key in accepted if key not in obj]
    unknown = [key for key in obj if key not in accepted]
    if missing or unknown:
        raise InputError(
            f"{where}: missing keys {missing}, unknown keys {unknown}; "
            f"accepted keys are exactly {list(accepted)}"
        )


def _check_counts(obj: Mapping[str, Any], where: str) -> tuple[int, int]:
    episodes = check_int(obj["episodes"], f"{where}.episodes", minimum=1)
    successes = check_int(obj["successes"], f"{where}.successes", minimum=0)
    if successes > episodes:
        raise InputError(f"{where}.successes must be in [0, episodes={episodes}], got {successes}")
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
            raise InputError(f"method must be a non-empty string, got {self.method!r}")
        object.__setattr__(self, "method", self.method.strip())
        check_int(self.seed, "seed")
        if isinstance(self.evaluations, (str, bytes, Mapping)) or not isinstance(
            self.evaluations, Iterable
        ):
            raise InputTypeError(
                "evaluations must be a list of {'step', 'successes', 'episodes'} dicts, got "
                f"{type(self.evaluations).__name__}"
            )
        evaluations = []
        for i, ev in enumerate(self.evaluations):
            where = f"evaluations[{i}]"
            _check_keys(ev, _EVAL_KEYS, where)
            step = check_int(ev["step"], f"{where}.step", minimum=0)
            successes, episodes = _check_counts(ev, where)
            evaluations.append({"step": step, "successes": successes, "episodes": episodes})
        evaluations.sort(key=lambda ev: ev["step"])
        steps = [ev["step"] for ev in evaluations]
        duplicated = sorted({s for s in steps if steps.count(s) > 1})
        if duplicated:
            raise InputError(f"evaluations: each step must appear once, repeated: {duplicated}")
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


def _task_order(task: str) -> tuple[int, int]:
    return list(DIFFICULTY_GROUPS).index(task_group(task)), ALL_TASKS.index(task)


def read_results(path: str | os.PathLike) -> tuple[list[CellResult], dict[str, Any]]:
    """Reads a ``results.json`` written by :func:`write_report`: validated cells and summary.

    Returns:
        ``(cells, summary)``: the :class:`CellResult` s and the :func:`summarise` dict.

    Raises:
        ValueError: if the file lacks the ``cells`` or ``summary`` entry.

    Examples:
        >>> from torchrl_core.pipeline.results import write_report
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
        torchrl_core.errors.InputError: ...other.json is not a results.json of write_report (needs 'cells', 'summary')
        >>> shutil.rmtree(folder)
    """
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or "cells" not in data or "summary" not in data:
        raise InputError(f"{path} is not a results.json of write_report (needs 'cells', 'summary')")
    return [CellResult.from_dict(c) for c in data["cells"]], data["summary"]
