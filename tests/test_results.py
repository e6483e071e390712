"""Evaluation protocols, tables, curves and report files of torchrl_core.pipeline.results."""

from __future__ import annotations

import json
import math
import os
import sys

import matplotlib.image
import pytest

from torchrl_core.pipeline import results as R
from torchrl_core.pipeline.results import (
    CellResult,
    markdown_tables,
    mean_std,
    plot_training_curves,
    read_results,
    summarise,
    top_k_mean,
    wilson_interval,
    write_report,
)
from torchrl_core.tasks import task_group


def _cell(task, method, seed, eval_successes, final_successes, episodes=10, final_episodes=100):
    return {
        "task": task,
        "method": method,
        "seed": seed,
        "evaluations": [
            {"step": 100 * (i + 1), "successes": s, "episodes": episodes}
            for i, s in enumerate(eval_successes)
        ],
        "final": {"successes": final_successes, "episodes": final_episodes},
    }


@pytest.fixture
def cells():
    # Hand-computed values (episodes = 10 per evaluation, 100 final):
    # reach/dp3 top-5 per seed: (.9+.8+.7+.6+.5)/5 = .7, 1.0, .4 (one eval) -> .7 +- .3;
    #   final .8, .9, 1.0 -> .9 +- .1, pooled 270/300.
    # assembly/dp3 top-5 per seed: .6, .6, .3 -> .5 +- sqrt(.03) = .1732; final .5 +- 0.
    # dp3+core: reach only, one seed.
    return [
        _cell("reach", "dp3", 0, [2, 5, 9, 8, 7, 6], 80),
        _cell("reach", "dp3", 1, [10, 10, 10, 10, 10, 0], 90),
        _cell("reach", "dp3", 2, [4], 100),
        _cell("assembly", "dp3", 0, [6], 50),
        _cell("assembly", "dp3", 1, [6], 50),
        _cell("assembly", "dp3", 2, [3], 50),
        _cell("reach-v3", "dp3+core", 0, [10, 9], 95),
    ]


# --- statistics ------------------------------------------------------------------------------


def test_top_k_mean_hand_computed():
    assert top_k_mean([0.1, 0.9, 0.8, 0.2, 1.0, 0.7, 0.6]) == pytest.approx(0.8)
    assert top_k_mean([0.1, 0.9, 0.8], k=1) == pytest.approx(0.9)
    # Fewer than k evaluations: the mean of all of them.
    assert top_k_mean([0.5, 1.0]) == pytest.approx(0.75)
    assert top_k_mean([0.2, 0.4, 0.6], k=2) == pytest.approx(0.5)


def test_top_k_mean_errors():
    with pytest.raises(ValueError, match="at least one value"):
        top_k_mean([])
    with pytest.raises(ValueError, match=r"must be in \[0, 1\]"):
        top_k_mean([0.5, 85.0])
    with pytest.raises(ValueError, match="k must be an integer >= 1"):
        top_k_mean([0.5], k=0)


def test_mean_std_sample_std():
    mean, std = mean_std([0.8, 0.9, 1.0])
    assert mean == pytest.approx(0.9)
    assert std == pytest.approx(0.1)  # ddof=1; ddof=0 would give 0.0816
    assert mean_std([0.5]) == (0.5, 0.0)
    with pytest.raises(ValueError, match="at least one value"):
        mean_std([])


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3)
    assert hi == pytest.approx(0.9433, abs=1e-3)
    lo0, hi0 = wilson_interval(0, 10)
    assert lo0 == 0.0 and hi0 == pytest.approx(0.2775, abs=1e-3)
    assert wilson_interval(10, 10)[1] == 1.0
    # Symmetry: k/n and (n-k)/n mirror each other.
    lo2, hi2 = wilson_interval(2, 10)
    assert (lo2, hi2) == pytest.approx((1 - hi, 1 - lo))
    # A higher level is wider, more episodes narrower.
    lo99, hi99 = wilson_interval(8, 10, level=0.99)
    assert lo99 < lo and hi99 > hi
    lo_big, hi_big = wilson_interval(80, 100)
    assert lo < lo_big < 0.8 < hi_big < hi


def test_wilson_interval_without_scipy(monkeypatch):
    with_scipy = wilson_interval(8, 10)
    monkeypatch.setitem(sys.modules, "scipy.stats", None)  # makes `from scipy.stats ...` fail
    assert wilson_interval(8, 10) == pytest.approx(with_scipy, abs=1e-9)


def test_wilson_interval_errors():
    with pytest.raises(ValueError, match=r"successes must be in \[0, episodes=10\]"):
        wilson_interval(11, 10)
    with pytest.raises(ValueError, match="episodes must be an integer >= 1"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match=r"level must be in \(0, 1\)"):
        wilson_interval(1, 2, level=95)


# --- data model ------------------------------------------------------------------------------


def test_cell_result_normalises_and_round_trips():
    record = {
        "task": "drawer_open",
        "method": " dp3+core ",
        "seed": 3,
        "evaluations": [
            {"step": 200, "successes": 9, "episodes": 10},
            {"step": 100, "successes": 5, "episodes": 10},
        ],
        "final": {"successes": 87, "episodes": 100},
    }
    cell = CellResult.from_dict(record)
    assert cell.task == "drawer-open-v3"
    assert cell.method == "dp3+core"
    assert cell.steps == [100, 200]
    assert cell.rates == [0.5, 0.9]
    assert cell.final_rate == 0.87
    again = CellResult.from_dict(json.loads(json.dumps(cell.to_dict())))
    assert again == cell
    # The stored record is a copy: editing the caller's dicts changes nothing.
    record["evaluations"][0]["successes"] = 0
    assert cell.rates == [0.5, 0.9]


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        ({"task": "drawer-opne"}, ValueError, "Unknown Meta-World task.*drawer-open-v3"),
        ({"method": ""}, ValueError, "method must be a non-empty string"),
        ({"seed": "0"}, TypeError, "seed must be an integer"),
        ({"evaluations": {"step": 1}}, TypeError, "evaluations must be a list"),
        (
            {"evaluations": [{"step": 1, "successes": 11, "episodes": 10}]},
            ValueError,
            r"evaluations\[0\]\.successes must be in \[0, episodes=10\]",
        ),
        (
            {"evaluations": [{"step": 1, "successes": 1, "episodes": True}]},
            TypeError,
            r"evaluations\[0\]\.episodes must be an integer",
        ),
        (
            {"evaluations": [{"step": 1, "successes": 1, "episodes": 10, "rate": 0.1}]},
            ValueError,
            r"evaluations\[0\]: missing keys \[\], unknown keys \['rate'\]",
        ),
        (
            {
                "evaluations": [
                    {"step": 5, "successes": 1, "episodes": 10},
                    {"step": 5, "successes": 2, "episodes": 10},
                ]
            },
            ValueError,
            r"each step must appear once, repeated: \[5\]",
        ),
        ({"final": {"successes": 3}}, ValueError, r"final: missing keys \['episodes'\]"),
        ({"final": {"successes": 3, "episodes": 0}}, ValueError, "final.episodes must be"),
    ],
)
def test_cell_result_bad_fields(change, error, match):
    record = _cell("reach", "dp3", 0, [5], 50)
    record.update(change)
    with pytest.raises(error, match=match):
        CellResult.from_dict(record)


def test_cell_result_missing_and_unknown_keys():
    record = _cell("reach", "dp3", 0, [5], 50)
    del record["final"]
    record["score"] = 1
    with pytest.raises(ValueError, match=r"missing keys \['final'\], unknown keys \['score'\]"):
        CellResult.from_dict(record)


# --- summary ---------------------------------------------------------------------------------


def test_summarise_per_task_hand_computed(cells):
    s = summarise(cells)
    assert s["methods"] == ["dp3", "dp3+core"]
    assert s["tasks"] == ["reach-v3", "assembly-v3"]  # easy before hard
    reach = s["per_task"]["reach-v3"]["dp3"]
    assert reach["seeds"] == [0, 1, 2]
    assert reach["dp3"]["per_seed"] == pytest.approx([0.7, 1.0, 0.4])
    assert reach["dp3"]["mean"] == pytest.approx(0.7)
    assert reach["dp3"]["std"] == pytest.approx(0.3)
    assert reach["final"]["mean"] == pytest.approx(0.9)
    assert reach["final"]["std"] == pytest.approx(0.1)
    assert (reach["final"]["successes"], reach["final"]["episodes"]) == (270, 300)
    assert (reach["final"]["ci_low"], reach["final"]["ci_high"]) == pytest.approx(
        wilson_interval(270, 300)
    )
    assembly = s["per_task"]["assembly-v3"]["dp3"]
    assert assembly["dp3"]["mean"] == pytest.approx(0.5)
    assert assembly["dp3"]["std"] == pytest.approx(math.sqrt(0.03))
    assert assembly["final"]["std"] == 0.0
    core = s["per_task"]["reach-v3"]["dp3+core"]
    assert core["dp3"]["mean"] == pytest.approx(0.95) and core["dp3"]["std"] == 0.0
    assert "dp3+core" not in s["per_task"]["assembly-v3"]


def test_summarise_groups_and_average(cells):
    s = summarise(cells)
    assert list(s["per_group"]) == ["easy", "hard"]  # only groups that have tasks
    assert s["groups"] == {"easy": ["reach-v3"], "hard": ["assembly-v3"]}
    assert s["per_group"]["easy"]["dp3"]["dp3"]["mean"] == pytest.approx(0.7)
    assert s["per_group"]["hard"]["dp3"]["dp3"]["std"] == pytest.approx(math.sqrt(0.03))
    avg = s["average"]["dp3"]
    assert avg["num_tasks"] == 2
    # Mean over tasks of the per-task means and of the per-task stds (the paper's convention).
    assert avg["dp3"]["mean"] == pytest.approx((0.7 + 0.5) / 2)
    assert avg["dp3"]["std"] == pytest.approx((0.3 + math.sqrt(0.03)) / 2)
    assert avg["final"]["mean"] == pytest.approx((0.9 + 0.5) / 2)
    assert avg["final"]["std"] == pytest.approx(0.05)
    assert (avg["final"]["successes"], avg["final"]["episodes"]) == (420, 600)
    assert avg["final"]["pooled_rate"] == pytest.approx(0.7)
    assert "dp3+core" not in s["per_group"]["hard"]
    assert s["average"]["dp3+core"]["tasks"] == ["reach-v3"]
    json.dumps(s)  # JSON-serialisable


def test_summarise_k_and_missing_evaluations():
    cells = [_cell("reach", "dp3", 0, [2, 10, 6], 50), _cell("reach", "dp3", 1, [], 60)]
    s = summarise(cells, k=2)
    assert s["per_task"]["reach-v3"]["dp3"]["dp3"] is None  # seed 1 has no evaluations
    assert s["average"]["dp3"]["dp3"] is None
    assert s["average"]["dp3"]["final"]["mean"] == pytest.approx(0.55)
    assert summarise(cells[:1], k=2)["per_task"]["reach-v3"]["dp3"]["dp3"]["mean"] == pytest.approx(
        0.8
    )
    assert "n/a" in markdown_tables(s, "dp3")


def test_summarise_errors(cells):
    with pytest.raises(ValueError, match="at least one cell"):
        summarise([])
    with pytest.raises(ValueError, match="duplicate cell: task='reach-v3' method='dp3' seed=0"):
        summarise([*cells, _cell("reach-v3", "dp3", 0, [1], 1)])


# --- tables ----------------------------------------------------------------------------------


def _rows(text):
    return [line for line in text.splitlines() if line.startswith("|")]


def test_markdown_tables_dp3_protocol(cells):
    text = markdown_tables(summarise(cells), "dp3")
    rows = _rows(text)
    assert rows[0] == "| Method | Easy (1) | Hard (1) | Average (2) |"
    assert "Medium" not in rows[0] and "Very Hard" not in rows[0]
    assert "| dp3 | 70.0 ± 30.0 | 50.0 ± 17.3 | 60.0 ± 23.7 |" in rows
    # dp3+core lacks the hard task: '—' there, and its average is marked as covering 1 of 2.
    assert "| dp3+core | 95.0 (1 seed) | — | 95.0 (1 seed) (1/2 tasks) |" in rows
    assert "| Task | Group | dp3 | dp3+core |" in rows
    assert "| reach-v3 | Easy | 70.0 ± 30.0 | 95.0 (1 seed) |" in rows
    assert "| assembly-v3 | Hard | 50.0 ± 17.3 | — |" in rows
    assert "top-5" in text


def test_markdown_tables_final_protocol(cells):
    text = markdown_tables(summarise(cells), "final")
    lo, hi = wilson_interval(270, 300)
    assert f"| reach-v3 | Easy | 90.0 ± 10.0 [{100 * lo:.1f}, {100 * hi:.1f}] |" in text
    lo, hi = wilson_interval(420, 600)
    assert "| dp3 | 90.0 ± 10.0 [" in text
    assert f"70.0 ± 5.0 [{100 * lo:.1f}, {100 * hi:.1f}] |" in text
    assert "Wilson" in text


def test_markdown_tables_paper_reference(cells):
    reference = {
        "DP3": {"Easy": (91.0, 1.0), "very hard": 74.3, "Avg.": (81.5, 2.2), "assembly": 50},
        "DP": {"easy": 50.7},
    }
    text = markdown_tables(summarise(cells), "dp3", paper_reference=reference)
    rows = _rows(text)
    i = rows.index("| dp3 | 70.0 ± 30.0 | 50.0 ± 17.3 | 60.0 ± 23.7 |")
    # Right below ours, and no Very Hard column since we have no such task.
    assert rows[i + 1] == "| dp3: paper (reported) | 91.0 ± 1.0 | — | 81.5 ± 2.2 |"
    assert "| DP: paper (reported) | 50.7 | — | — |" in rows
    assert "| Task | Group | dp3 | dp3+core | DP3: paper (reported) |" in rows
    assert "| assembly-v3 | Hard | 50.0 ± 17.3 | — | 50.0 |" in rows


def test_markdown_tables_errors(cells):
    s = summarise(cells)
    with pytest.raises(ValueError, match=r"protocol must be one of \['dp3', 'final'\]"):
        markdown_tables(s, "top5")
    with pytest.raises(ValueError, match="neither a difficulty group"):
        markdown_tables(s, paper_reference={"dp3": {"extreme": 10.0}})
    with pytest.raises(ValueError, match=r"percentage in \[0, 100\]"):
        markdown_tables(s, paper_reference={"dp3": {"easy": 0.91 * 1000}})
    with pytest.raises(TypeError, match="percentage or a \\(mean, std\\) pair"):
        markdown_tables(s, paper_reference={"dp3": {"easy": "91"}})


# --- files -----------------------------------------------------------------------------------


def test_plot_training_curves_layout(tmp_path, cells):
    path = plot_training_curves(cells, tmp_path / "sub" / "curves.png")
    image = matplotlib.image.imread(path)
    # 2 tasks + the average -> 3 panels of 4.0 x 3.2 inches in one row, at 120 dpi.
    assert image.shape[:2] == (384, 1440)
    one = plot_training_curves(cells[:3], tmp_path / "one.png")
    assert matplotlib.image.imread(one).shape[:2] == (384, 480)  # one task: no average panel
    no_evals = plot_training_curves([_cell("reach", "dp3", 0, [], 5)], tmp_path / "empty.png")
    assert no_evals.read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.png", "one.png", "sub"]


def test_write_report_files_and_round_trip(tmp_path, cells):
    reference = {"DP3": {"easy": 91.0, "average": (81.5, 2.2)}}
    paths = write_report(
        cells,
        tmp_path / "out",
        title="Meta-World smoke test",
        paper_reference=reference,
        extra_markdown="Run with `make eval`.",
    )
    assert set(paths) == {"results", "report", "plot", "final_plot", "paired_plot"}
    assert all(p.is_file() for p in paths.values())
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "final_success.png",
        "paired_differences.png",
        "report.md",
        "results.json",
        "training_curves.png",
    ]  # no temporary files left behind

    loaded_cells, loaded_summary = read_results(paths["results"])
    assert loaded_cells == [CellResult.from_dict(c) for c in cells]
    assert loaded_summary == json.loads(json.dumps(summarise(cells)))
    assert json.loads(paths["results"].read_text())["paper_reference"]["DP3"]["average"] == [
        81.5,
        2.2,
    ]

    report = paths["report"].read_text()
    assert report.startswith("# Meta-World smoke test\n")
    assert R.PROTOCOLS["dp3"].format(k=5) in report
    assert R.PROTOCOLS["final"].format(level=0.95) in report
    assert "## DP3/MP1 protocol" in report and "## Final-checkpoint protocol" in report
    assert report.count("| dp3: paper (reported) | 91.0 | — | 81.5 ± 2.2 |") == 2
    assert "| dp3 | 70.0 ± 30.0 | 50.0 ± 17.3 | 60.0 ± 23.7 |" in report
    assert "![training curves](training_curves.png)" in report
    assert "![final success per method](final_success.png)" in report
    assert report.rstrip().endswith("Run with `make eval`.")


def test_write_report_without_reference_has_no_paper_rows(tmp_path, cells):
    paths = write_report(cells, tmp_path, title="t")
    assert "paper (reported)" not in paths["report"].read_text()
    assert "paper_reference" not in json.loads(paths["results"].read_text())


def test_write_report_bad_input_writes_nothing(tmp_path, cells):
    with pytest.raises(ValueError, match="neither a difficulty group"):
        write_report(cells, tmp_path / "out", title="t", paper_reference={"dp3": {"x": 1.0}})
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="Unknown Meta-World task"):
        write_report([_cell("nope", "dp3", 0, [1], 1)], tmp_path / "out", title="t")
    assert not (tmp_path / "out").exists()


def test_failed_write_keeps_the_old_file(tmp_path, cells, monkeypatch):
    paths = write_report(cells, tmp_path, title="first")
    before = paths["report"].read_bytes()

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)  # what every atomic write ends with
    with pytest.raises(OSError, match="disk full"):
        write_report(cells, tmp_path, title="second")
    assert paths["report"].read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "final_success.png",
        "paired_differences.png",
        "report.md",
        "results.json",
        "training_curves.png",
    ]


def _png_size(path) -> tuple[int, int]:
    header = path.read_bytes()[:24]
    assert header[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(header[16:20], "big"), int.from_bytes(header[20:24], "big")


def test_final_success_plot_has_a_panel_per_group_and_the_average(tmp_path, cells):
    """One panel per difficulty group present, plus the average when there are several; one
    bar row per method (the figure grows with both)."""
    one_group = [c for c in cells if task_group(c["task"]) == "easy"]
    assert one_group and len(one_group) < len(cells)
    groups = {task_group(c["task"]) for c in cells}
    small = R.plot_final_success(summarise(one_group), tmp_path / "one.png")
    full = R.plot_final_success(
        summarise(cells), tmp_path / "all.png", paper_reference={"DP3": {"easy": 91.0}}
    )
    (w1, _), (w2, _) = _png_size(small), _png_size(full)
    assert round(w2 / w1) == len(groups) + 1  # a panel per group, plus the average
    with pytest.raises(ValueError, match="neither a difficulty group"):
        R.plot_final_success(
            summarise(cells), tmp_path / "x.png", paper_reference={"dp3": {"x": 1}}
        )
    assert not (tmp_path / "x.png").exists()


def test_paired_difference_against_hand_computed_values():
    # per task (b - a): +0.3, -0.1, +0.1 -> mean 0.1, sample std 0.2, t(0.975, 2) = 4.302653
    rows = [("reach", 5, 8), ("push", 6, 5), ("assembly", 2, 3)]
    cells = [_cell(t, "dp3", 0, [], a, final_episodes=10) for t, a, _ in rows]
    cells += [_cell(t, "dp3+core", 0, [], b, final_episodes=10) for t, _, b in rows]
    cells += [_cell("reach", "dp3+text", 0, [], 9, final_episodes=10)]
    summary = summarise(cells)
    d = R.paired_difference(summary, "dp3", "dp3+core")
    half = 4.302653 * 0.2 / 3**0.5
    assert d["mean"] == pytest.approx(0.1)
    assert (d["ci_low"], d["ci_high"]) == (pytest.approx(0.1 - half), pytest.approx(0.1 + half))
    assert (d["wins"], d["losses"], d["ties"], d["num_tasks"]) == (2, 1, 0, 3)
    one = R.paired_difference(summary, "dp3+text", "dp3+core")  # one shared task: no interval
    assert one["num_tasks"] == 1 and one["mean"] == pytest.approx(-0.1) and one["ci_low"] is None
    with pytest.raises(ValueError, match="not in the summary"):
        R.paired_difference(summary, "dp3", "mp1")
    pairs = R.default_comparisons(summary["methods"])
    assert pairs == [("dp3", "dp3+core"), ("dp3+text", "dp3+core")]
    assert R.default_comparisons(["mp1", "mp1+core", "mp1+core [w/o L_ttg]", "dp3"]) == [
        ("mp1", "mp1+core"),
        ("mp1+core", "mp1+core [w/o L_ttg]"),
    ]


def test_paired_differences_plot_pairs_each_seed(tmp_path):
    """The paired plot's rows are each task's per-seed differences (same task, same seed), one
    panel per pair; bad pairs are refused before a file is written; a report without pairs
    removes a stale plot."""
    from torchrl_core.pipeline.results.plots import _bars_and_mean, _seed_differences

    rows = [("reach", 0, 5, 8), ("reach", 1, 6, 5), ("push", 0, 2, 3), ("push", 1, 4, 4)]
    cells = [_cell(t, "dp3", s, [], a, final_episodes=10) for t, s, a, _ in rows]
    cells += [_cell(t, "dp3+core", s, [], b, final_episodes=10) for t, s, _, b in rows]
    cells += [_cell("reach", "dp3+text", 0, [], 9, final_episodes=10)]  # seed 0 only
    as_cells = [R.CellResult.from_dict(c) for c in cells]
    diffs = _seed_differences(as_cells, "dp3", "dp3+core")
    assert {t: [(s, round(d, 6)) for s, d in v] for t, v in diffs.items()} == {
        "reach-v3": [(0, 0.3), (1, -0.1)],
        "push-v3": [(0, 0.1), (1, 0.0)],
    }
    assert _seed_differences(as_cells, "dp3+text", "dp3+core") == {
        "reach-v3": [(0, pytest.approx(-0.1))]
    }
    # bars (0.1, 0.05) -> mean 0.075, half-width t(0.975, 1) * std / sqrt(2) = 12.7062 * 0.025
    bars, mean, half = _bars_and_mean(diffs, 0.95)
    assert bars == pytest.approx([0.1, 0.05]) and mean == pytest.approx(0.075)
    assert half == pytest.approx(12.7062 * 0.0353553 / 2**0.5, rel=1e-4)
    assert _bars_and_mean({"reach-v3": [(0, 0.2)]}, 0.95)[2] is None
    one = R.plot_paired_differences(cells, [("dp3", "dp3+core")], tmp_path / "one.png")
    two = R.plot_paired_differences(
        cells, [("dp3", "dp3+core"), ("dp3+text", "dp3+core")], tmp_path / "two.png"
    )
    (w1, _), (w2, _) = _png_size(one), _png_size(two)
    assert round(w2 / w1) == 2  # a panel per pair
    with pytest.raises(ValueError, match="at least one"):
        R.plot_paired_differences(cells, [], tmp_path / "x.png")
    with pytest.raises(ValueError, match="share no \\(task, seed\\) cell"):
        R.plot_paired_differences(cells, [("dp3", "mp1")], tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
    out = tmp_path / "report"
    assert write_report(cells, out, title="t")["paired_plot"].is_file()
    alone = [c for c in cells if c["method"] == "dp3"]
    assert "paired_plot" not in write_report(alone, out, title="t")
    assert not (out / "paired_differences.png").exists()


def test_report_lists_paired_differences(tmp_path, cells):
    report = write_report(cells, tmp_path, title="t")["report"].read_text()
    assert "## Paired differences" in report and "| dp3+core − dp3 |" in report


def test_report_lists_requested_comparisons(tmp_path):
    """Rows that are settings of one method (an ablation) are compared when asked."""
    rows = [
        _cell(t, m, 0, [5], n)
        for t, m, n in [
            ("reach", "mp1+core [top-K]", 60),
            ("reach", "mp1+core [mean]", 70),
            ("push", "mp1+core [top-K]", 40),
            ("push", "mp1+core [mean]", 40),
        ]
    ]
    assert (
        "## Paired differences"
        not in write_report(rows, tmp_path / "a", title="t")["report"].read_text()
    )
    pair = ("mp1+core [top-K]", "mp1+core [mean]")
    report = write_report(rows, tmp_path / "b", title="t", comparisons=[pair])["report"]
    assert "| mp1+core [mean] − mp1+core [top-K] | +5.0 |" in report.read_text()
    with pytest.raises(ValueError, match="comparison row 'mp1' is not in the results"):
        write_report(rows, tmp_path / "c", title="t", comparisons=[("mp1", "mp1+core [mean]")])
    assert not (tmp_path / "c").exists()


def test_group_interval_brackets_the_mean_when_tasks_have_unequal_seeds():
    """A running study: one task has 3 seeds (30 of 30 episodes), another 1 (0 of 10). The
    group's mean is the task mean 0.5; the pooled episodes (30 of 40) would put its interval at
    [0.60, 0.86], away from it. The interval is centred on the mean with the effective episodes
    T^2 / sum(1/n_t) = 4 / (1/30 + 1/10) = 30: by hand, 0.5 -+ 0.16846."""
    cells = [_cell("reach", "dp3", s, [], 10, final_episodes=10) for s in range(3)]
    cells += [_cell("push", "dp3", 0, [], 0, final_episodes=10)]
    group = summarise(cells)["average"]["dp3"]["final"]
    assert group["mean"] == pytest.approx(0.5) and group["pooled_rate"] == pytest.approx(0.75)
    assert (group["ci_low"], group["ci_high"]) == (
        pytest.approx(0.33154, abs=1e-4),
        pytest.approx(0.66846, abs=1e-4),
    )
    table = R.markdown_tables(summarise(cells), "final")
    assert "effective number of episodes" in table
    # equal episodes: the pooled interval, as before
    even = summarise(cells[:1] + cells[3:])["average"]["dp3"]["final"]
    assert (even["ci_low"], even["ci_high"]) == pytest.approx(R.wilson_interval(10, 20))
    assert "effective number" not in R.markdown_tables(summarise(cells[:1] + cells[3:]), "final")
