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

The package, by concern: :mod:`~torchrl_core.pipeline.results.records` (the cell records),
:mod:`~torchrl_core.pipeline.results.statistics` (the protocols' numbers),
:mod:`~torchrl_core.pipeline.results.tables`, :mod:`~torchrl_core.pipeline.results.plots` and
:mod:`~torchrl_core.pipeline.results.report`; the paired statistics of a study (IQM, stratified
bootstrap, power) are :mod:`torchrl_core.pipeline.study_statistics`.
"""

from __future__ import annotations

from torchrl_core.pipeline.results.plots import (
    plot_final_success,
    plot_paired_differences,
    plot_success_sweep,
    plot_training_curves,
)
from torchrl_core.pipeline.results.records import (
    DIFFICULTY_GROUPS,
    PROTOCOLS,
    CellResult,
    read_results,
)
from torchrl_core.pipeline.results.report import (
    faults_section,
    report_header,
    sweep_section,
    videos_section,
    write_report,
)
from torchrl_core.pipeline.results.statistics import (
    mean_std,
    paired_difference,
    summarise,
    top_k_mean,
    wilson_interval,
)
from torchrl_core.pipeline.results.tables import default_comparisons, markdown_tables

__all__ = [
    "DIFFICULTY_GROUPS",
    "PROTOCOLS",
    "CellResult",
    "default_comparisons",
    "faults_section",
    "markdown_tables",
    "mean_std",
    "paired_difference",
    "plot_final_success",
    "plot_paired_differences",
    "plot_success_sweep",
    "plot_training_curves",
    "read_results",
    "report_header",
    "summarise",
    "sweep_section",
    "top_k_mean",
    "videos_section",
    "wilson_interval",
    "write_report",
]
