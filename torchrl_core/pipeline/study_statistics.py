r"""Statistics that can resolve a comparison of methods over tasks and seeds.

A study cell gives one success rate per (method, task, seed). Comparing two methods fairly means
pairing them on the same task and seed, saying how much of the spread is training (seed to seed)
and how much is episode sampling, and sizing the study so that the difference of interest is
resolved. This module follows the protocol of Agarwal et al., "Deep RL at the Edge of the
Statistical Precipice" (NeurIPS 2021), as rliable implements it, with numpy and scipy only
(rliable pulls pandas, statsmodels, arch and seaborn for these few lines):

- **scores** are ``[seeds, tasks]`` arrays of success rates (:func:`score_matrix`);
- **interquartile mean** (IQM): the mean of the middle 50 % of all ``seeds x tasks`` scores,
  robust to a task or seed at 0 or 1 (:func:`interquartile_mean`);
- **stratified bootstrap**: seeds are resampled with replacement within each task (tasks are the
  strata, fixed: the question is about these tasks), the same draws for both methods of a paired
  comparison, and the percentile interval of the statistic is returned
  (:func:`stratified_bootstrap_interval`);
- **probability of improvement** ``P(b > a)``: for each task, the probability that a seed of
  ``b`` scores above a seed of ``a`` (ties count one half: the Mann-Whitney U statistic over the
  seed pairs), averaged over tasks (:func:`probability_of_improvement`);
- **paired differences** ``d[s, t] = b[s, t] - a[s, t]`` over task x seed
  (:func:`paired_comparison`);
- **power**: how many seeds, at how many episodes, resolve a given difference
  (:func:`power_estimate`; its variance model is written out in ``docs/protocols.md``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.stats import norm, trim_mean

from torchrl_core.errors import InputError
from torchrl_core.tasks import resolve_task_name

if TYPE_CHECKING:
    from torchrl_core.pipeline.results.records import CellResult

__all__ = [
    "comparison_table",
    "interquartile_mean",
    "paired_comparison",
    "power_estimate",
    "probability_of_improvement",
    "score_matrix",
    "select_band_tasks",
    "stratified_bootstrap_interval",
]


def score_matrix(
    cells: Iterable[CellResult | Mapping[str, Any]],
    method: str,
    *,
    tasks: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
) -> tuple[np.ndarray, list[str], list[int]]:
    """The final success rates of ``method`` as a ``[seeds, tasks]`` array.

    Args:
        cells: study cell results (:class:`~torchrl_core.pipeline.CellResult` or their dicts).
        method: the method to read.

    Keyword Args:
        tasks, seeds: the order of the columns and rows; default: every task and seed the
            method has, sorted.

    Returns:
        ``(scores, tasks, seeds)``.

    Raises:
        ValueError: the method has no cell, or a (seed, task) of the grid is missing (a paired
            statistic needs the full grid: the message names the missing cells).

    Examples:
        >>> cells = [{"task": t, "method": "dp3", "seed": s, "evaluations": [],
        ...           "final": {"successes": n, "episodes": 10}}
        ...          for t, s, n in [("reach", 0, 5), ("reach", 1, 7), ("push", 0, 2), ("push", 1, 4)]]
        >>> scores, tasks, seeds = score_matrix(cells, "dp3")
        >>> scores.tolist(), tasks, seeds
        ([[0.2, 0.5], [0.4, 0.7]], ['push-v3', 'reach-v3'], [0, 1])
    """
    table: dict[tuple[int, str], float] = {}
    for cell in cells:
        if isinstance(cell, Mapping):
            if cell["method"] == method:
                rate = cell["final"]["successes"] / cell["final"]["episodes"]
                table[(int(cell["seed"]), resolve_task_name(cell["task"]))] = rate
        elif cell.method == method:
            table[(cell.seed, cell.task)] = cell.final_rate
    if not table:
        raise InputError(f"no cell of method {method!r}.")
    tasks = sorted({t for _, t in table}) if tasks is None else list(tasks)
    seeds = sorted({s for s, _ in table}) if seeds is None else list(seeds)
    missing = [(s, t) for s in seeds for t in tasks if (s, t) not in table]
    if missing:
        raise InputError(
            f"method {method!r} lacks {len(missing)} (seed, task) cell(s) of the grid, e.g. "
            f"{missing[:3]}: paired statistics need every seed of every task."
        )
    scores = np.array([[table[(s, t)] for t in tasks] for s in seeds], dtype=float)
    return scores, tasks, seeds


def _check_scores(*scores: np.ndarray) -> list[np.ndarray]:
    out = [np.asarray(s, dtype=float) for s in scores]
    for s in out:
        if s.ndim != 2 or s.size == 0:
            raise InputError(f"scores must be a non-empty [seeds, tasks] array, got {s.shape}.")
        if not np.isfinite(s).all():
            raise InputError("scores must be finite.")
    if any(s.shape[1] != out[0].shape[1] for s in out):
        raise InputError(f"scores must share their tasks (columns), got {[s.shape for s in out]}.")
    return out


def interquartile_mean(scores: np.ndarray) -> float:
    """The mean of the middle 50 % of all scores (25 % trimmed from each end, as rliable).

    Examples:
        >>> round(interquartile_mean(np.array([[0.0, 0.2, 0.4, 1.0]])), 6)
        0.3
    """
    (scores,) = _check_scores(scores)
    return float(trim_mean(scores.ravel(), proportiontocut=0.25))


def stratified_bootstrap_interval(
    statistic: Callable[..., float],
    *scores: np.ndarray,
    reps: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile interval of ``statistic(*scores)`` under the stratified bootstrap.

    Every replicate draws, for each task (column) independently, ``seeds`` row indices with
    replacement; all arrays get the same indices, so that a paired comparison stays paired
    (arrays must then have the same number of seeds).

    Examples:
        >>> a = np.array([[0.2, 0.5], [0.4, 0.7]])
        >>> lo, hi = stratified_bootstrap_interval(lambda x: float(x.mean()), a, reps=500)
        >>> 0.3 <= lo <= 0.45 <= hi <= 0.6
        True
    """
    arrays = _check_scores(*scores)
    if len({a.shape for a in arrays}) != 1:
        raise InputError(
            f"a stratified bootstrap over several arrays pairs them by seed: they need one "
            f"shape, got {[a.shape for a in arrays]}."
        )
    if reps < 1 or not 0 < level < 1:
        raise InputError(f"reps must be >= 1 and level in (0, 1), got {reps}, {level}.")
    n_seeds, n_tasks = arrays[0].shape
    rng = np.random.default_rng(seed)
    cols = np.arange(n_tasks)
    values = np.empty(reps)
    for r in range(reps):
        rows = rng.integers(0, n_seeds, size=(n_seeds, n_tasks))
        values[r] = statistic(*(a[rows, cols] for a in arrays))
    tail = 100 * (1 - level) / 2
    lo, hi = np.percentile(values, [tail, 100 - tail])
    return float(lo), float(hi)


def probability_of_improvement(a: np.ndarray, b: np.ndarray) -> float:
    """``P(b > a)``: per task the probability that a seed of ``b`` beats a seed of ``a`` (ties
    one half), averaged over tasks. 0.5 means no difference.

    Examples:
        One task, seeds a = (0.2, 0.4), b = (0.4, 0.6): of the 4 pairs b wins 3, ties 1.

        >>> probability_of_improvement(np.array([[0.2], [0.4]]), np.array([[0.4], [0.6]]))
        0.875
    """
    a, b = _check_scores(a, b)
    per_task = []
    for t in range(a.shape[1]):
        x, y = a[:, t][:, None], b[:, t][None, :]
        per_task.append(float(np.mean((y > x) + 0.5 * (y == x))))
    return float(np.mean(per_task))


def paired_comparison(
    a: np.ndarray,
    b: np.ndarray,
    *,
    reps: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """``b`` against ``a`` on the same tasks and seeds.

    Returns:
        ``{"mean_difference", "mean_ci", "iqm_a", "iqm_b", "iqm_difference", "iqm_ci",
        "probability_of_improvement", "poi_ci", "pairs", "wins", "losses", "ties"}``; the
        intervals are stratified-bootstrap percentile intervals (paired by seed), ``None``
        with one seed (a bootstrap over one seed has no spread to show).

    Examples:
        >>> a = np.array([[0.2, 0.5], [0.4, 0.7]])
        >>> b = np.array([[0.3, 0.5], [0.6, 0.9]])
        >>> out = paired_comparison(a, b, reps=200)
        >>> round(out["mean_difference"], 3), out["wins"], out["ties"], out["pairs"]
        (0.125, 3, 1, 4)
    """
    a, b = _check_scores(a, b)
    if a.shape != b.shape:
        raise InputError(f"paired scores need one shape, got {a.shape} and {b.shape}.")
    diff = b - a
    out: dict[str, Any] = {
        "mean_difference": float(diff.mean()),
        "iqm_a": interquartile_mean(a),
        "iqm_b": interquartile_mean(b),
        "probability_of_improvement": probability_of_improvement(a, b),
        "pairs": int(diff.size),
        "wins": int((diff > 0).sum()),
        "losses": int((diff < 0).sum()),
        "ties": int((diff == 0).sum()),
    }
    out["iqm_difference"] = out["iqm_b"] - out["iqm_a"]
    out["mean_ci"] = out["iqm_ci"] = out["poi_ci"] = None
    if a.shape[0] > 1:
        kw = {"reps": reps, "level": level, "seed": seed}
        out["mean_ci"] = stratified_bootstrap_interval(
            lambda x, y: float((y - x).mean()), a, b, **kw
        )
        out["iqm_ci"] = stratified_bootstrap_interval(
            lambda x, y: interquartile_mean(y) - interquartile_mean(x), a, b, **kw
        )
        out["poi_ci"] = stratified_bootstrap_interval(probability_of_improvement, a, b, **kw)
    return out


def _z(p: float) -> float:
    return float(norm.ppf(p))


def power_estimate(
    a: np.ndarray,
    b: np.ndarray,
    *,
    episodes: int,
    delta: float = 0.05,
    alpha: float = 0.05,
    power: float = 0.8,
    episode_options: Sequence[int] = (50, 100, 200, 400),
    num_tasks: int | None = None,
) -> dict[str, Any]:
    """How many seeds, at how many final episodes per cell, resolve a difference ``delta``.

    From measured paired scores ``a``, ``b`` (``[seeds, tasks]``, at least 2 seeds, ``episodes``
    final episodes per cell), splits the seed-to-seed variance of the difference into episode
    noise and training variance (see the module doc) and solves for the seeds ``S`` each
    number of episodes needs on ``num_tasks`` tasks (default: the measured number).

    Returns:
        ``{"sigma_train", "sigma_episode", "tasks", "delta", "alpha", "power",
        "seeds_needed": {episodes: S}, "resolvable_delta": {episodes: {S: delta}}}``;
        ``sigma_*`` are root-mean-square over tasks, in rate units; ``seeds_needed`` is at
        least 2 (one seed has no seed-to-seed variance to estimate).

    Examples:
        Two seeds on two tasks; the seeds differ by 0.2 on each task's difference (variance
        0.02), of which the episodes explain about 0.0048 at 100 episodes:

        >>> a = np.array([[0.5, 0.5], [0.5, 0.5]])
        >>> b = np.array([[0.5, 0.6], [0.7, 0.8]])
        >>> est = power_estimate(a, b, episodes=100, delta=0.05, episode_options=(100,))
        >>> round(est["sigma_train"], 3), est["seeds_needed"][100]
        (0.123, 32)
    """
    a, b = _check_scores(a, b)
    if a.shape != b.shape or a.shape[0] < 2:
        raise InputError(
            f"a power estimate needs paired scores of one shape with >= 2 seeds (the seed "
            f"variance), got {a.shape} and {b.shape}."
        )
    if episodes < 1 or delta <= 0:
        raise InputError(f"episodes must be >= 1 and delta > 0, got {episodes}, {delta}.")
    diff = b - a
    var_total = diff.var(axis=0, ddof=1)  # per task, over seeds
    pa, pb = a.mean(axis=0), b.mean(axis=0)
    binom = pa * (1 - pa) + pb * (1 - pb)  # episode variance of the difference, times E
    var_train = np.clip(var_total - binom / episodes, 0.0, None)
    tasks = a.shape[1] if num_tasks is None else int(num_tasks)
    z = _z(1 - alpha / 2) + _z(power)

    def per_seed_variance(e: int) -> float:
        # variance of one seed's mean difference over `tasks` tasks like the measured ones
        return float(np.mean(var_train + binom / e)) / tasks

    seeds_needed = {}
    resolvable: dict[int, dict[int, float]] = {}
    for e in episode_options:
        v = per_seed_variance(e)
        seeds_needed[int(e)] = max(2, math.ceil(z * z * v / (delta * delta)))
        resolvable[int(e)] = {s: z * math.sqrt(v / s) for s in (2, 3, 5, 10)}
    return {
        "sigma_train": float(np.sqrt(var_train.mean())),
        "sigma_episode": float(np.sqrt((binom / episodes).mean())),
        "tasks": tasks,
        "delta": delta,
        "alpha": alpha,
        "power": power,
        "seeds_needed": seeds_needed,
        "resolvable_delta": resolvable,
    }


def comparison_table(
    cells: Iterable[CellResult | Mapping[str, Any]],
    pairs: Sequence[tuple[str, str]],
    *,
    level: float = 0.95,
    reps: int = 2000,
) -> str:
    """A markdown table of :func:`paired_comparison` for each ``(a, b)`` pair, over the tasks
    and seeds both methods have in full (pairs without such a grid or with one seed are listed
    under the table, not dropped silently).

    Examples:
        >>> cells = [{"task": t, "method": m, "seed": s, "evaluations": [],
        ...           "final": {"successes": n, "episodes": 10}}
        ...          for m, add in [("dp3", 0), ("dp3+core", 2)]
        ...          for t, s, n in [("reach", 0, 5), ("reach", 1, 6), ("push", 0, 2), ("push", 1, 4)]
        ...          for n in [n + add]]
        >>> print(comparison_table(cells, [("dp3", "dp3+core")], reps=100).splitlines()[2][:36])
        | dp3+core − dp3 | +20.0 [+20.0, +20
    """
    cells = list(cells)
    rows, skipped = [], []
    for a, b in pairs:
        try:
            sa, tasks, seeds = score_matrix(cells, a)
            sb, _, _ = score_matrix(cells, b, tasks=tasks, seeds=seeds)
        except ValueError as err:
            skipped.append(f"{b} − {a}: {err}")
            continue
        if len(seeds) < 2:
            skipped.append(f"{b} − {a}: one seed, no interval")
            continue
        c = paired_comparison(sa, sb, reps=reps, level=level)

        def pts(x: float, ci: tuple[float, float] | None) -> str:
            return f"{100 * x:+.1f} [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]"

        rows.append(
            f"| {b} − {a} | {pts(c['mean_difference'], c['mean_ci'])} | "
            f"{100 * c['iqm_a']:.1f} | {100 * c['iqm_b']:.1f} | "
            f"{pts(c['iqm_difference'], c['iqm_ci'])} | {c['probability_of_improvement']:.2f} "
            f"[{c['poi_ci'][0]:.2f}, {c['poi_ci'][1]:.2f}] | {c['wins']} / {c['losses']} / "
            f"{c['ties']} | {len(tasks)} x {len(seeds)} |"
        )
    header = (
        f"| difference | mean over task x seed (points) [{level:.0%} CI] | IQM first | "
        f"IQM second | IQM difference [{level:.0%} CI] | P(second > first) [{level:.0%} CI] | "
        "pairs won / lost / tied | tasks x seeds |\n|---|---|---|---|---|---|---|---|"
    )
    out = header + ("\n" + "\n".join(rows) if rows else "")
    if skipped:
        out += "\n\nNot compared: " + "; ".join(skipped) + "."
    return out


def select_band_tasks(
    rates: Mapping[str, float],
    *,
    low: float = 0.1,
    high: float = 0.8,
    min_tasks: int = 6,
    centre: float = 0.45,
) -> list[str]:
    """The tasks on which a comparison can show a difference, chosen from the backbone's rates
    before any other arm runs: those within ``[low, high]`` (at 0 % or 100 % nothing can
    differ); if fewer than ``min_tasks`` qualify, the ``min_tasks`` closest to ``centre``.

    Returns:
        the chosen task names, in the order of ``rates``.

    Examples:
        >>> rates = {"a": 0.0, "b": 0.35, "c": 0.85, "d": 0.6, "e": 1.0}
        >>> select_band_tasks(rates, min_tasks=2)
        ['b', 'd']
        >>> select_band_tasks(rates, min_tasks=3)  # only 2 in the band: the 3 closest to 0.45
        ['b', 'c', 'd']
    """
    if not 0 <= low < high <= 1 or min_tasks < 1:
        raise InputError(
            f"need 0 <= low < high <= 1 and min_tasks >= 1, got {low}, {high}, {min_tasks}."
        )
    if len(rates) < min_tasks:
        raise InputError(f"{len(rates)} task rate(s) given, fewer than min_tasks={min_tasks}.")
    band = [t for t, r in rates.items() if low <= r <= high]
    if len(band) >= min_tasks:
        return band
    closest = sorted(rates, key=lambda t: (abs(rates[t] - centre), t))[:min_tasks]
    return [t for t in rates if t in closest]
