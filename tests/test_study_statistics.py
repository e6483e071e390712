"""The statistics of the identifiable experiment (issue 20) against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from torchrl_core.pipeline.study_statistics import (
    interquartile_mean,
    paired_comparison,
    power_estimate,
    probability_of_improvement,
    score_matrix,
    stratified_bootstrap_interval,
)


def _cells(method, table):
    return [
        {
            "task": task,
            "method": method,
            "seed": seed,
            "evaluations": [],
            "final": {"successes": n, "episodes": 10},
        }
        for (task, seed), n in table.items()
    ]


# seeds x tasks (push, reach) of a small study, as success counts out of 10
A = {
    ("push", 0): 2,
    ("push", 1): 4,
    ("push", 2): 3,
    ("reach", 0): 5,
    ("reach", 1): 7,
    ("reach", 2): 6,
}
B = {
    ("push", 0): 3,
    ("push", 1): 4,
    ("push", 2): 6,
    ("reach", 0): 8,
    ("reach", 1): 7,
    ("reach", 2): 9,
}


def test_score_matrix_and_missing_cells():
    scores, tasks, seeds = score_matrix(_cells("a", A) + _cells("b", B), "a")
    assert tasks == ["push-v3", "reach-v3"] and seeds == [0, 1, 2]
    np.testing.assert_allclose(scores, [[0.2, 0.5], [0.4, 0.7], [0.3, 0.6]])
    partial = {k: v for k, v in A.items() if k != ("reach", 2)}
    with pytest.raises(ValueError, match=r"lacks 1 \(seed, task\) cell"):
        score_matrix(_cells("a", partial), "a")
    with pytest.raises(ValueError, match="no cell of method 'c'"):
        score_matrix(_cells("a", A), "c")


def test_interquartile_mean_by_hand():
    # 8 scores: the lowest 2 and highest 2 are dropped, the mean of 0.2, 0.3, 0.4, 0.5 is 0.35
    scores = np.arange(8, dtype=float).reshape(2, 4) / 10
    assert interquartile_mean(scores) == pytest.approx(0.35)
    # robust to one collapsed run, where the mean is not
    with_outlier = np.array([[0.5, 0.5, 0.5, 0.0]])
    assert interquartile_mean(with_outlier) == pytest.approx(0.5)


def test_probability_of_improvement_by_hand():
    a = score_matrix(_cells("a", A), "a")[0]
    b = score_matrix(_cells("b", B), "b")[0]
    # push: a = (.2, .4, .3), b = (.3, .4, .6): of the 9 seed pairs b wins 6, ties 2 (.4 = .4,
    #   .3 = .3), loses 1 (.3 vs .4) -> (6 + 1) / 9; reach: a = (.5, .7, .6), b = (.8, .7, .9):
    #   wins 8, ties 1 -> 8.5 / 9; the average over the two tasks:
    expected = (7 / 9 + 8.5 / 9) / 2
    assert probability_of_improvement(a, b) == pytest.approx(expected)
    assert probability_of_improvement(a, a) == pytest.approx(0.5)
    assert probability_of_improvement(b, a) == pytest.approx(1 - expected)


def test_paired_comparison_by_hand():
    a = score_matrix(_cells("a", A), "a")[0]
    b = score_matrix(_cells("b", B), "b")[0]
    out = paired_comparison(a, b, reps=500)
    # differences: push (.1, 0, .3), reach (.3, 0, .3): mean 1.0 / 6
    assert out["mean_difference"] == pytest.approx(1.0 / 6)
    assert (out["wins"], out["losses"], out["ties"], out["pairs"]) == (4, 0, 2, 6)
    lo, hi = out["mean_ci"]
    assert 0 <= lo < out["mean_difference"] < hi <= 0.3
    assert out["poi_ci"][0] <= out["probability_of_improvement"] <= out["poi_ci"][1]
    # one seed: no interval to show
    one = paired_comparison(a[:1], b[:1])
    assert one["mean_ci"] is None and one["iqm_ci"] is None and one["poi_ci"] is None
    with pytest.raises(ValueError, match="one shape"):
        paired_comparison(a, b[:2])


def test_stratified_bootstrap_is_paired_and_stays_within_tasks():
    rng = np.random.default_rng(0)
    a = rng.uniform(size=(5, 3))
    # b beats a by exactly 0.1 on every (seed, task): a paired bootstrap has no spread at all,
    # an unpaired one would
    lo, hi = stratified_bootstrap_interval(lambda x, y: float((y - x).mean()), a, a + 0.1, reps=300)
    assert lo == pytest.approx(0.1) and hi == pytest.approx(0.1)
    # resampling stays inside each task's column: every drawn value of column t is one of its own
    seen = []

    def record(x):
        seen.append(x.copy())
        return float(x.mean())

    stratified_bootstrap_interval(record, a, reps=50)
    for x in seen:
        for t in range(3):
            assert np.isin(x[:, t], a[:, t]).all()


def test_power_estimate_by_hand():
    a = np.full((2, 2), 0.5)
    b = np.array([[0.5, 0.6], [0.7, 0.8]])
    est = power_estimate(a, b, episodes=100, delta=0.05, episode_options=(100, 400))
    # per task the difference varies by 0.2 between the seeds: variance 0.02; the episodes
    # explain (0.25 + 0.24) / 100 and (0.25 + 0.21) / 100 of it
    var_train = np.array([0.02 - 0.0049, 0.02 - 0.0046])
    assert est["sigma_train"] == pytest.approx(np.sqrt(var_train.mean()))
    z = 1.959964 + 0.841621
    v100 = np.mean(var_train + np.array([0.49, 0.46]) / 100) / 2
    assert est["seeds_needed"][100] == int(np.ceil(z * z * v100 / 0.05**2))
    # more episodes per cell never need more seeds
    assert est["seeds_needed"][400] <= est["seeds_needed"][100]
    assert est["resolvable_delta"][100][10] == pytest.approx(z * np.sqrt(v100 / 10), rel=1e-4)
    with pytest.raises(ValueError, match=">= 2 seeds"):
        power_estimate(a[:1], b[:1], episodes=100)


def test_select_band_tasks_by_hand():
    from torchrl_core.pipeline import select_band_tasks

    rates = {"t1": 0.05, "t2": 0.10, "t3": 0.50, "t4": 0.80, "t5": 0.81, "t6": 0.97, "t7": 0.3}
    # the band is inclusive: 0.10 and 0.80 are in, 0.81 is out
    assert select_band_tasks(rates, min_tasks=4) == ["t2", "t3", "t4", "t7"]
    # too few in the band: the 5 closest to 0.45 (0.50, 0.30, 0.10 / 0.80 at 0.35, 0.81 at 0.36)
    assert select_band_tasks(rates, min_tasks=5) == ["t2", "t3", "t4", "t5", "t7"]
    with pytest.raises(ValueError, match="fewer than min_tasks"):
        select_band_tasks({"a": 0.5}, min_tasks=2)
    with pytest.raises(ValueError, match="low < high"):
        select_band_tasks(rates, low=0.9, high=0.1)
