"""Study cells as jobs: the executors that :func:`~torchrl_core.pipeline.run_study` hands cells to.

:func:`~torchrl_core.pipeline.run_study` takes ``executor=``: any object with ``submit(fn, *args)``
returning a job with ``result()`` (a :mod:`concurrent.futures` executor, a
`submitit <https://github.com/facebookincubator/submitit>`_ executor for Slurm).
:func:`make_study_executor` builds the usual ones by name. submitit is an optional extra
(``pip install "torchrl-core[cluster]"``), imported only when asked for. See
``docs/scale_out.md`` for the command lines.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
from pathlib import Path
from typing import Any

from torchrl_core.errors import InputError, MissingDependencyError, RunError

__all__ = ["EXECUTOR_KINDS", "make_study_executor"]

#: the names :func:`make_study_executor` accepts.
EXECUTOR_KINDS = ("processes", "local", "debug", "slurm")


def make_study_executor(kind: str, folder: str | Path | None = None, **parameters: Any) -> Any:
    """An executor for :func:`~torchrl_core.pipeline.run_study` (``executor=``), by name.

    Args:
        kind: ``"processes"``: a :class:`concurrent.futures.ProcessPoolExecutor` on this machine
            (``max_workers`` cells at a time, default 1; spawned processes); ``"slurm"``:
            submitit's Slurm executor, one job per cell, submitted as one job array;
            ``"local"``: submitit's local executor (each cell a subprocess with its own logs,
            all started at once: a dry run of the Slurm path); ``"debug"``: submitit's
            in-process debug executor.
        folder: where submitit keeps its job files and logs (required for the submitit kinds).
        parameters: submitit's ``update_parameters`` (e.g. ``timeout_min``, ``gpus_per_node``,
            ``cpus_per_task``, ``mem_gb``, ``slurm_partition``, ``slurm_array_parallelism``);
            ``timeout_min`` defaults to 720 (submitit's own default, a few minutes, would cut
            a cell short). For ``"processes"``: ``max_workers`` only.

    Raises:
        ValueError: an unknown ``kind`` or parameter, or no ``folder`` for submitit.
        ImportError: submitit is not installed (``pip install "torchrl-core[cluster]"``).
        RuntimeError: ``"slurm"`` on a machine without Slurm's ``srun``.

    Examples:
        >>> ex = make_study_executor("processes", max_workers=2)
        >>> type(ex).__name__
        'ProcessPoolExecutor'
        >>> ex.shutdown()
        >>> make_study_executor("cloud")
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: unknown executor 'cloud'; accepted values: 'processes', 'local', 'debug', 'slurm'.
    """
    if kind not in EXECUTOR_KINDS:
        raise InputError(
            f"unknown executor {kind!r}; accepted values: "
            + ", ".join(repr(k) for k in EXECUTOR_KINDS)
            + "."
        )
    if kind == "processes":
        extra = set(parameters) - {"max_workers"}
        if extra:
            raise InputError(f"executor 'processes' takes only max_workers, not {sorted(extra)}.")
        # spawned, not forked: a forked torch process with running threads can deadlock
        return concurrent.futures.ProcessPoolExecutor(
            max_workers=int(parameters.get("max_workers", 1)),
            mp_context=multiprocessing.get_context("spawn"),
        )
    try:
        import submitit
    except ImportError as err:
        raise MissingDependencyError(
            f"executor {kind!r} needs submitit, which is not installed: "
            'pip install "torchrl-core[cluster]" (or pip install submitit).'
        ) from err
    if folder is None:
        raise InputError(f"executor {kind!r} needs a folder for submitit's job files and logs.")
    try:
        executor = submitit.AutoExecutor(folder=str(folder), cluster=kind)
    except RuntimeError as err:  # submitit's Slurm executor looks for srun at once
        raise RunError(
            f"executor {kind!r}: no Slurm here ({err}); submit from a Slurm login node, or use "
            "executor 'local' to try the same jobs on this machine."
        ) from err
    parameters = {"timeout_min": 720, "name": "torchrl-core-cell", **parameters}
    try:
        executor.update_parameters(**parameters)
    except (NameError, AssertionError, ValueError) as err:
        raise InputError(f"bad parameters for submitit's {kind!r} executor: {err}") from err
    return executor
