"""The committed study results: the kept cells are valid, agree with the committed reports, and
survive a save / restore round trip (scripts/cell_archive.py)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from torchrl_core.pipeline.results import CellResult
from torchrl_core.pipeline.study import _read_cell_result, load_study_config, study_cells

ROOT = Path(__file__).resolve().parents[1]
ARCHIVE = ROOT / "docs" / "results" / "cells"


def _archive_module(name: str = "cell_archive"):
    spec = importlib.util.spec_from_file_location(name, ROOT / f"scripts/{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _kept_cells(archive: Path = ARCHIVE) -> dict[str, list[CellResult]]:
    return {
        str(f.parent.relative_to(archive)): [
            CellResult.from_dict(c) for c in _read_cell_result(f)["cells"]
        ]
        for f in sorted(archive.rglob("result.json"))
    }


# every committed study report (a folder's results.json is a study report, by this convention: other
# measurements keep other names); the quickstart's report is not made of kept cells
COMMITTED_STUDIES = sorted(
    p.parent.name
    for p in (ROOT / "docs" / "results").glob("*/results.json")
    if p.parent.name != "quickstart"
)


def test_the_main_studies_are_committed():
    assert {"cpu", "ablation_losses"} <= set(COMMITTED_STUDIES)


@pytest.mark.parametrize("study", COMMITTED_STUDIES)
def test_committed_report_matches_kept_cells(study):
    """Every cell in a committed report is a kept cell with the same counts, and vice versa: the
    cells of the study's own archive (``docs/results/<study>/cells``) where it keeps one, else of
    the cpu study's folder (``docs/results/cells``, shared by its ablations)."""
    cfg = load_study_config(study)
    own = ROOT / "docs" / "results" / study / "cells"
    kept = _kept_cells(own if own.is_dir() else ARCHIVE)
    report = json.loads((ROOT / "docs/results" / study / "results.json").read_text())
    reported = {
        (r["method"], r["seed"], CellResult.from_dict(r).task): CellResult.from_dict(r)
        for r in report["cells"]
    }
    expected = {}
    for cell in study_cells(cfg):
        for c in kept.get(cell.folder, []):
            name = cell.report_method(len(cfg.settings))
            expected[(name, cell.seed, c.task)] = (c.evaluations, c.final)
    assert set(expected) == set(reported)
    for key, (evaluations, final) in expected.items():
        assert reported[key].final == final, key
        assert reported[key].evaluations == evaluations, key


def test_save_restore_round_trip(tmp_path, capsys):
    archive = _archive_module()
    runs = tmp_path / "runs"
    assert archive.main(["restore", "--runs", str(runs), "--archive", str(ARCHIVE)]) == 0
    restored = sorted(p.relative_to(runs / "cells") for p in (runs / "cells").rglob("result.json"))
    assert restored == sorted(p.relative_to(ARCHIVE) for p in ARCHIVE.rglob("result.json"))
    assert restored, "the repository keeps no cells"
    # saving into a fresh archive copies each cell byte for byte; a second save copies nothing
    fresh = tmp_path / "kept"
    assert archive.main(["save", "--runs", str(runs), "--archive", str(fresh)]) == 0
    assert archive.main(["save", "--runs", str(runs), "--archive", str(fresh)]) == 0
    assert f"0 cells copied to {fresh}, {len(restored)} already there" in capsys.readouterr().out
    for rel in restored:
        assert (fresh / rel).read_bytes() == (ARCHIVE / rel).read_bytes()


def test_conflict_and_corrupt_cells_are_refused(tmp_path, capsys):
    archive = _archive_module()
    runs = tmp_path / "runs"
    archive.main(["restore", "--runs", str(runs), "--archive", str(ARCHIVE)])
    first = sorted((runs / "cells").rglob("result.json"))[0]
    record = json.loads(first.read_text())
    record["seconds"] = {"edited": 1.0}  # checksum no longer matches: refused, nothing copied
    first.write_text(json.dumps(record))
    with pytest.raises(Exception, match="checksum"):
        archive.main(["save", "--runs", str(runs), "--archive", str(tmp_path / "kept")])
    # a valid but different file on both sides is reported and left alone
    first.write_text(
        json.dumps(json.loads((ARCHIVE / first.relative_to(runs / "cells")).read_text()))
    )
    assert archive.main(["restore", "--runs", str(runs), "--archive", str(ARCHIVE)]) == 1
    assert "conflict (left alone)" in capsys.readouterr().err
    assert archive.main(["save", "--runs", str(tmp_path / "none")]) == 2


def test_cells_table_shows_each_seed_and_fair_means(capsys):
    """The status table (scripts/cells_table.py) of the headline's kept cells: one row per task of
    the config, one value per seed, and each seed's mean only over tasks complete for every column."""
    table_script = _archive_module("cells_table")
    cells = ROOT / "docs/results/headline_state/cells/default"
    finals = table_script._finals(cells)
    cfg = load_study_config("headline_state")
    assert table_script.main([str(cells), "--config", "headline_state", "--methods", "mp1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line for line in lines[2:] if not line.startswith("| **")]
    assert [r.split(" | ")[0].removeprefix("| ") for r in rows] == [
        t.removesuffix("-v3") for t in cfg.tasks
    ]
    assert all(r.count(" / ") == len(cfg.seeds) - 1 for r in rows)
    seed0 = [finals[t, "mp1", 0] for t in cfg.tasks]
    assert f"| **mean, seed 0 ({len(seed0)} tasks)** | {sum(seed0) / len(seed0):.1f} |" in lines
    assert table_script.main([str(cells), "--methods", "nope"]) == 2
    assert "no kept cell has method(s) ['nope']" in capsys.readouterr().err


def test_results_pages_status_tables_are_current():
    """A results page's marked per-seed table (<!-- cells_table ... -->) is what its kept cells
    give now: a kept cell added without updating the page fails here
    (fix: python scripts/cells_table.py --update PAGE)."""
    table_script = _archive_module("cells_table")
    pages = [
        p
        for p in sorted((ROOT / "docs/results").glob("*/README.md"))
        if table_script.BLOCK.search(p.read_text())
    ]
    assert pages, "no results page keeps a cells_table block"
    for page in pages:
        text = page.read_text()
        assert table_script.updated_page(text) == text, f"{page} is stale: run --update on it"


def _fake_encoder(runs: Path, key: str, seed: int, offset: float = 0.0) -> Path:
    """A finished encoder folder as the study writes it: self-checksummed weights and config."""
    import torch

    from torchrl_core.persistence import save_artifact

    path = runs / "encoders" / key / f"seed{seed}" / "encoder"
    weights = {"w": torch.arange(4.0) + seed + offset}
    return save_artifact(path, {"width": 4}, format="demo", version=1, tensors=weights)


def test_encoders_survive_a_round_trip_and_damage_is_refused(tmp_path, capsys):
    archive = _archive_module()
    runs, kept, cells = tmp_path / "runs", tmp_path / "kept", tmp_path / "cells"
    (runs / "cells").mkdir(parents=True)
    cells.mkdir()
    first = _fake_encoder(runs, "abc", 0)
    _fake_encoder(runs, "abc", 1)
    (first.parent / "checkpoint").mkdir()  # an unfinished encoder's checkpoint is not kept
    save = ["save", "--runs", str(runs), "--archive", str(cells), "--encoders", str(kept)]
    assert archive.main(save) == 0
    assert "2 encoders copied" in capsys.readouterr().out
    assert sorted(p.name for p in (kept / "abc" / "seed0" / "encoder").iterdir()) == [
        "config.json",
        "model.safetensors",
    ]
    fresh = tmp_path / "fresh"
    restore = ["restore", "--runs", str(fresh), "--archive", str(cells), "--encoders", str(kept)]
    assert archive.main(restore) == 0
    for seed in (0, 1):
        rel = Path("abc") / f"seed{seed}" / "encoder" / "model.safetensors"
        assert (fresh / "encoders" / rel).read_bytes() == (runs / "encoders" / rel).read_bytes()
    capsys.readouterr()
    assert archive.main(restore) == 0  # both already there, byte for byte
    assert "0 encoders copied" in capsys.readouterr().out
    # a damaged kept encoder is refused before it reaches a study folder
    weights = kept / "abc" / "seed1" / "encoder" / "model.safetensors"
    good = weights.read_bytes()
    weights.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))
    with pytest.raises(Exception, match="checksum"):
        archive.main(["restore", "--runs", str(tmp_path / "other"), *restore[3:]])
    weights.write_bytes(good)
    # another run's encoder under the same key is reported and left alone
    _fake_encoder(fresh, "abc", 1, offset=0.5)
    assert archive.main(["save", "--runs", str(fresh), *save[3:]]) == 1
    assert "conflict (left alone): encoder abc/seed1/encoder" in capsys.readouterr().err
    assert (kept / "abc" / "seed1" / "encoder" / "model.safetensors").read_bytes() == good


def test_kept_encoders_match_their_checksums():
    archive = _archive_module()
    kept = sorted((ROOT / "docs" / "results").glob("*/encoders/*/seed*/encoder/config.json"))
    for config in kept:
        archive._check_encoder(config.parent)  # raises on a damaged or hand-edited file
    for config in kept:  # only finished encoders are kept: weights and their config, nothing else
        assert sorted(p.name for p in config.parent.iterdir()) == [
            "config.json",
            "model.safetensors",
        ]
