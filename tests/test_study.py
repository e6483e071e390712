"""The study runner on a tiny setting: end to end, resume after a kill, config checks."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from torchrl_core.cli import main as cli_main
from torchrl_core.persistence import with_json_checksum
from torchrl_core.pipeline.results import CellResult
from torchrl_core.pipeline.study import (
    SHIPPED_STUDIES,
    StudyConfig,
    _Runner,
    _setting_comparisons,
    load_study_config,
    parse_method,
    run_study,
    study_cells,
)

TINY = {
    "name": "tiny",
    "description": "tiny test study",
    "tasks": ["reach"],
    "methods": ["mp1", "mp1+core"],
    "seeds": [0],
    "obs": "state",
    "demos": {"robot": 2, "action_free": 4, "failed": 2, "max_episode_steps": 150},
    "stage1": {"max_steps": 10, "batch_size": 8, "num_negatives": 4, "eval_fraction": 0.0},
    "stage2": {"num_clusters": 2, "top_k": 1},
    "stage3": {
        "epochs": 1,
        "batch_size": 16,
        "eval_every": 1,
        "eval_episodes": 2,
        "eval_envs": 2,
        "eval_max_steps": 10,
        "policy": {"horizon": 8, "n_action_steps": 4, "overrides": {"down_dims": [16, 32]}},
    },
    "final_episodes": 2,
    "final_envs": 2,
}


def _result_files(out):
    return sorted((out / "cells").rglob("result.json"))


def test_parse_method_and_config_errors(tmp_path):
    assert parse_method("dp3+text") == ("dp3", "text")
    with pytest.raises(ValueError, match=r"unknown method 'dp3\+lang'"):
        parse_method("dp3+lang")
    with pytest.raises(ValueError, match="unknown demo setting"):
        StudyConfig(**(TINY | {"demos": {"robots": 3}}))
    with pytest.raises(ValueError, match="not in the study's methods"):
        StudyConfig(**(TINY | {"settings": [{"name": "a", "methods": ["dp3"]}]}))
    with pytest.raises(FileNotFoundError, match="quickstart"):
        load_study_config(tmp_path / "missing.json")
    groups = StudyConfig(**(TINY | {"tasks": ["very_hard", "reach"]}))
    assert len(groups.tasks) == 6 and groups.tasks[-1] == "reach-v3"


def test_toml_config_with_comments_and_dotted_overrides(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(
        "# a study of one cell\n"
        'name = "tiny_toml"\n'
        'tasks = ["reach"]  # one Easy task\n'
        'methods = ["mp1"]\n'
        "[stage3]\n"
        "epochs = 3\n"
    )
    cfg = load_study_config(path, ["stage3.epochs=1", "stage3.policy.horizon=4", "obs=state"])
    assert cfg.name == "tiny_toml" and cfg.tasks == ["reach-v3"] and cfg.obs == "state"
    assert cfg.stage3["epochs"] == 1 and cfg.stage3["policy"] == {"horizon": 4}
    with pytest.raises(ValueError, match=r"unknown setting 'stage' .*the config's settings are"):
        load_study_config(path, ["stage.epochs=1"])
    with pytest.raises(ValueError, match=r"bad override 'epochs': write KEY=VALUE"):
        load_study_config(path, ["epochs"])
    with pytest.raises(ValueError, match=r"'name' is not a table"):
        load_study_config(path, ["name.first=1"])
    path.write_text('name = "unterminated\n')
    with pytest.raises(ValueError, match=r"bad config file .*tiny.toml.*line 1"):
        load_study_config(path)


def test_mixed_action_free_source(tmp_path):
    """``action_free_extra`` adds an action-free source (own folder, own seeds); a study
    without it keeps its former demo settings, hence the fingerprints of its kept cells."""
    from torchrl_core.pipeline.study import StudySetting, _Runner

    demos = {"robot": 0, "action_free": 1, "failed": 0, "max_episode_steps": 150}
    plain = _Runner(StudyConfig(**(TINY | {"demos": demos})), tmp_path, progress=False)
    assert "action_free_extra" not in plain.demo_settings(StudySetting())
    extra = {"action_free_extra": [{"count": 1, "demonstrator": "perturbed"}]}
    mixed = _Runner(StudyConfig(**(TINY | {"demos": demos | extra})), tmp_path, progress=False)
    root, _ = mixed.demos(StudySetting())
    assert sorted(p.name for p in (root / "reach-v3").iterdir()) == ["action_free", "action_free_2"]
    meta = json.loads((root / "reach-v3" / "action_free_2" / "metadata.json").read_text())
    assert meta["kind"] == "action_free" and meta["demonstrator"]["kind"] == "perturbed"
    for bad in (3, [{"count": -1}], [{"count": 1, "demonstrator": "human"}], [{"n": 1}]):
        with pytest.raises(ValueError, match="action_free_extra must be a list of"):
            StudyConfig(**(TINY | {"demos": {"action_free_extra": bad}}))


def test_demo_count_sweep_section(tmp_path):
    """A study whose settings differ only in a demo count gets a Figure-5 plot and table."""
    from torchrl_core.pipeline.results import CellResult, sweep_section
    from torchrl_core.pipeline.study import _Runner, _sweep_points

    rows = [
        {
            "name": f"af{n}",
            "demos": {"action_free": n},
            **({} if n == 4 else {"methods": ["mp1+core"]}),
        }
        for n in (2, 4, 8)
    ]
    cfg = StudyConfig(**(TINY | {"settings": rows}))
    runner = _Runner(cfg, tmp_path, progress=False)
    by_cell = []
    for cell in study_cells(cfg):
        n = cell.setting.demos["action_free"]
        final = {"successes": n if cell.method == "mp1+core" else 1, "episodes": 10}
        by_cell.append((cell, [CellResult("reach", cell.report_method(3), 0, final=final)]))
    text = sweep_section(*_sweep_points(runner, by_cell), tmp_path)
    assert "![success vs action-free demos per task](sweep.png)" in text
    assert "| mp1+core | 20.0 | 40.0 | 80.0 |" in text
    assert "| mp1 | — | 10.0 | — |" in text  # measured at one setting: a dashed baseline
    assert (tmp_path / "sweep.png").read_bytes()[:4] == b"\x89PNG"
    # settings that differ in a non-number (a demonstrator) are not a sweep
    other = [{"name": k, "demos": {"action_free_demonstrator": k}} for k in ("expert", "perturbed")]
    other.append({"name": "third", "demos": {"action_free_demonstrator": "stopped"}})
    runner = _Runner(StudyConfig(**(TINY | {"settings": other})), tmp_path, progress=False)
    assert sweep_section(*_sweep_points(runner, by_cell), tmp_path / "none") == ""


def test_shipped_configs_load_and_expand():
    sizes = {name: len(study_cells(load_study_config(name))) for name in SHIPPED_STUDIES}
    assert sizes["quickstart"] == 3 * 3  # one policy per task and method
    assert sizes["cpu"] == 6 * 3  # 6 methods x 3 seeds, multi-task
    assert sizes["point_cloud_hard"] == 2 * 6  # 2 methods x 6 tasks, one policy per task
    # 8 methods x 10 tasks x 3 seeds, and CORE from a random encoder on both backbones
    # the 10 tasks where MP1 alone scored within 10-80 % (seed 0), fixed before any goal method ran
    assert sizes["headline_state"] == 8 * 10 * 3 + 2 * 10 * 3
    # DP, DP+VIP, DP+CORE and DP3, MP1, FlowPolicy x 3 (alone, +TEXT, +CORE); one policy per task
    assert sizes["paper"] == 12 * 50 * 3
    # Tables 3 and 4 and Figure 5 on the headline's setting (MP1; the headline's rows reused)
    assert sizes["headline_ablations"] == (6 + 6) * 10 * 3
    assert sizes["headline_num_demos"] == (2 + 4) * 2 * 3
    # the headline's design on point clouds: 4 arms x 6 Hard tasks x 3 seeds, and the random encoder
    assert sizes["headline_point_cloud"] == 4 * 6 * 3 + 6 * 3
    assert sizes["table1_cpu"] == 7 * 5  # 7 methods on the point-cloud gate's 5 tasks
    paper = load_study_config("paper")
    assert {paper.method_obs(m) for m in paper.methods if m.startswith("dp+")} == {"pixels"}
    assert not load_study_config("headline_state").task_identity
    cfg = load_study_config("ablation_losses")
    methods = [c.report_method(len(cfg.settings)) for c in study_cells(cfg)]
    assert "mp1+core [w/o L_ttg]" in methods and "mp1+random_goal" in methods
    # the paper's numbers are keyed by the same method labels as our cells
    for name in SHIPPED_STUDIES:
        cfg = load_study_config(name)
        labels = {c.report_method(len(cfg.settings)) for c in study_cells(cfg)}
        assert set(cfg.paper_reference or {}) <= labels, name


def test_point_cloud_studies_name_their_crop_and_goal_visibility():
    base = dict(name="pc", tasks=["reach"], methods=["mp1"], obs="point_cloud")
    with pytest.raises(ValueError, match="must name its crop box in demos.crop"):
        StudyConfig(**base)
    with pytest.raises(ValueError, match="unknown crop 'tight'"):
        StudyConfig(**base, demos={"crop": "tight"})
    with pytest.raises(ValueError, match="goal_visible must be true or false"):
        StudyConfig(**base, demos={"crop": "table", "goal_visible": "yes"})
    cfg = StudyConfig(**base, demos={"crop": "workspace", "goal_visible": True})
    view = _Runner(cfg, Path("unused"), progress=False).view_settings(cfg.settings[0])
    assert view["goal_marker"] is True and view["crop_box"][1] == (0.3, 1.0)
    state = StudyConfig(name="s", tasks=["reach"], methods=["mp1"], demos={"goal_visible": True})
    runner = _Runner(state, Path("unused"), progress=False)
    assert runner.view_settings(state.settings[0])["include_goal"] is True
    assert runner.state_dim(state.settings[0]) == 21


def _fingerprints(out, *names):
    """The shipped configs ``names`` and, per config name, ``{cell folder: fingerprint}`` of
    all its cells: which cells two studies sharing a folder would share."""
    from torchrl_core.pipeline.study import _Runner

    cfgs = [load_study_config(n) for n in names]
    prints = {}
    for cfg in cfgs:
        runner = _Runner(cfg, out, progress=False)
        prints[cfg.name] = {c.folder: runner.cell_fingerprint(c) for c in study_cells(cfg)}
    return cfgs, prints


def test_source_study_reuses_the_cpu_cells_and_no_point_cloud_folder(tmp_path):
    """ablation_source's default rows are the cpu study's seed-0 cells (same fingerprint), and
    none of its cells shares a folder with the point-cloud version (which would be an error)."""
    (cpu, src, pc), prints = _fingerprints(
        tmp_path, "cpu", "ablation_source", "ablation_source_point_cloud"
    )
    reused = {f for f, h in prints["ablation_source"].items() if prints["cpu"].get(f) == h}
    assert reused == {"default/mp1/multitask/seed0", "default/mp1+core/multitask/seed0"}
    assert not set(prints["ablation_source"]) & set(prints["ablation_source_point_cloud"])
    removed = next(s for s in src.settings if s.name == "af_robot_removed")
    assert removed.demos == {"action_free_remove_robot": True} and src.obs == "state"


def test_headline_ablations_reuse_the_headline_cells(tmp_path):
    """The ablations of the identifiable study (Tables 3, 4 and Figure 5) run into the headline's
    folder: their rows that are headline cells (MP1 alone, +CORE, the fixed random vector per
    task, CORE from a frozen random encoder, CORE at 50 action-free demos) have the headline's
    fingerprints, so they are read rather than run again, and every other row is new."""
    (head, abl, nd), prints = _fingerprints(
        tmp_path, "headline_state", "headline_ablations", "headline_num_demos"
    )
    for cfg in (abl, nd):  # the same tasks, so the same Stage-I encoders
        assert cfg.tasks == head.tasks
        shared = set(prints[cfg.name]) & set(prints["headline_state"])
        assert all(prints[cfg.name][f] == prints["headline_state"][f] for f in shared), cfg.name
    reused = {
        f.rsplit("/", 2)[0] for f in set(prints["headline_ablations"]) & set(prints[head.name])
    }
    assert reused == {
        "default/mp1",
        "default/mp1+core",
        "default/mp1+random_task_goal",
        "untrained/mp1+core",
    }
    assert len(prints["headline_ablations"]) == (6 + 6) * 10 * 3  # 6 methods + 6 settings
    # Figure 5: the 50-demo row and MP1 alone are the headline's, 4 other counts are new
    new = set(prints["headline_num_demos"]) - set(prints[head.name])
    assert len(new) == 4 * 2 * 3 and all(f.startswith("af") for f in new)
    assert {f.split("/")[2] for f in prints["headline_num_demos"]} == {
        "pick-place-wall-v3",
        "shelf-place-v3",
    }
    assert len(set(prints["headline_ablations"].values())) == len(prints["headline_ablations"])


def test_point_cloud_headline_reuses_the_point_cloud_hard_cells(tmp_path):
    """The point-cloud headline runs into point_cloud_hard's folder: that study's 12 cells (MP1 alone
    and +CORE, seed 0, the 6 Hard tasks) are its own seed-0 cells (same fingerprints), every other
    cell is new, and it keeps the headline's arms and the frozen-random-encoder setting."""
    (hard, head), prints = _fingerprints(tmp_path, "point_cloud_hard", "headline_point_cloud")
    shared = set(prints[hard.name]) & set(prints[head.name])
    assert shared == set(prints[hard.name]) and len(shared) == 12
    assert all(prints[hard.name][f] == prints[head.name][f] for f in shared)
    assert head.methods == [m for m in load_study_config("headline_state").methods if "mp1" in m]
    assert [s.name for s in head.settings] == ["default", "untrained"]
    assert head.paired_statistics and not head.multi_task


def test_settings_are_compared_with_the_default_setting():
    """An ablation's report pairs each setting's row with the default setting's row."""
    cfg = load_study_config("ablation_prototypes")
    rows = [
        CellResult(
            task=t,
            method=c.report_method(len(cfg.settings)),
            seed=0,
            evaluations=[],
            final={"successes": 5, "episodes": 10},
        )
        for c in study_cells(cfg)
        for t in c.tasks
        if c.setting.name != "mean"  # an unfinished setting is left out
    ]
    assert _setting_comparisons(cfg, rows) == [("mp1+core [top-K]", "mp1+core [random terminal]")]
    assert _setting_comparisons(load_study_config("cpu"), rows) == []  # one setting


def test_study_end_to_end_resume_and_kill(tmp_path, monkeypatch):
    cfg = StudyConfig(**TINY)
    out = tmp_path / "study"
    # a "kill" in the middle of the second cell's final evaluation
    from torchrl_core.pipeline.policy_training import PolicyBundle

    real_evaluate = PolicyBundle.evaluate
    calls = {"n": 0}

    def flaky(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real_evaluate(self, *args, **kwargs)

    monkeypatch.setattr(PolicyBundle, "evaluate", flaky)
    with pytest.raises(KeyboardInterrupt):
        run_study(cfg, out, progress=False)
    monkeypatch.setattr(PolicyBundle, "evaluate", real_evaluate)
    first = _result_files(out)
    assert len(first) == 1  # the finished cell only; nothing half-written for the other
    mtime = first[0].stat().st_mtime_ns
    killed_run = out / "cells" / "default" / "mp1+core" / "reach-v3" / "seed0" / "run"
    assert (killed_run / "policy" / "config.json").is_file()

    result = run_study(cfg, out, progress=False)
    assert result["done"] == 2 and len(result["cells"]) == 2
    assert first[0].stat().st_mtime_ns == mtime  # the finished cell was not redone
    record = json.loads(_result_files(out)[0].read_text())
    assert set(record["seconds"]) >= {"demos", "stage3", "evaluation"}
    methods = {c.method for c in result["cells"]}
    assert methods == {"mp1", "mp1+core"}
    for cell in result["cells"]:
        assert cell.final["episodes"] == 2 and len(cell.evaluations) == 1
    report = (out / "report" / "report.md").read_text()
    assert "mp1+core" in report and "tiny test study" in report
    assert "evaluation faults: none" in report
    assert (out / "report" / "training_curves.png").stat().st_size > 5_000
    # the encoder and the prototypes are shared: one of each
    assert len(list((out / "encoders").rglob("encoder"))) == 1
    assert len(list((out / "prototypes").glob("*/config.json"))) == 1

    # a subset of the methods: the finished cells are read back, nothing is rerun
    subset = run_study(cfg, out, progress=False, only_methods=["mp1+core"])
    assert [c.method for c in subset["cells"]] == ["mp1+core"]
    assert first[0].stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="not in the study"):
        run_study(cfg, out, progress=False, only_methods=["dp3"])
    # a subset of the settings likewise (this study has one, "default")
    same = run_study(cfg, out, progress=False, only_settings=["default"])
    assert len(same["cells"]) == 2 and first[0].stat().st_mtime_ns == mtime
    with pytest.raises(
        ValueError, match=r"settings \['untrained'\] are not in the study's \['default'\]"
    ):
        run_study(cfg, out, progress=False, only_settings=["untrained"])
    with pytest.raises(ValueError, match="holds no finished cell of study 'tiny'"):
        run_study(cfg, tmp_path / "empty", progress=False, finished_only=True)
    assert not (tmp_path / "empty").exists()
    with pytest.raises(ValueError, match="no finished cell of study 'tiny' among the 0 asked"):
        run_study(cfg, out, progress=False, finished_only=True, only_methods=[])
    # a report of the finished cells alone runs nothing
    (out / "cells" / "default" / "mp1+core" / "reach-v3" / "seed0" / "result.json").unlink()
    partial = run_study(cfg, out, progress=False, finished_only=True)
    assert [c.method for c in partial["cells"]] == ["mp1"] and partial["total"] == 2
    assert first[0].stat().st_mtime_ns == mtime
    # the env faults met in a cell's final evaluation are listed in the report
    record = json.loads(first[0].read_text())
    fault = {"round": 0, "attempt": 1, "reason": "EOFError: worker 1 died", "outcome": "retried"}
    record["evaluation_faults"] = {"reach-v3": {"faults": [fault], "errors": []}}
    first[0].write_text(json.dumps(with_json_checksum(record)))
    run_study(cfg, out, progress=False, finished_only=True)
    report = (out / "report" / "report.md").read_text()
    row = "| default/mp1/reach-v3/seed0 | reach-v3 | 0 | retried | EOFError: worker 1 died |"
    assert "### Evaluation faults" in report and row in report
    # a cell kept without stage times (rebuilt from a report) is counted, not summed as zero
    assert "kept no stage times" not in report
    record["seconds"] = {}
    first[0].write_text(json.dumps(with_json_checksum(record)))
    run_study(cfg, out, progress=False, finished_only=True)
    report = (out / "report" / "report.md").read_text()
    assert "none recorded (1 of the cells kept no stage times)" in report
    with pytest.raises(ValueError, match="another config"):
        run_study(StudyConfig(**(TINY | {"seeds": [1]})), out, progress=False)
    # its words are not its identity: a corrected description resumes the same study
    reworded = StudyConfig(**(TINY | {"description": "the same cells, better words"}))
    assert run_study(reworded, out, progress=False, finished_only=True)["total"] == 2
    # a folder made before a config field existed resumes while the field keeps its default
    saved = json.loads((out / "config.json").read_text())
    del saved["image_stage1"]
    (out / "config.json").write_text(json.dumps(saved))
    run_study(cfg, out, progress=False, finished_only=True)
    with pytest.raises(ValueError, match="another config"):
        run_study(StudyConfig(**(TINY | {"image_stage1": {"max_steps": 5}})), out, progress=False)


def test_ablation_shares_the_main_study_folder(tmp_path):
    out = tmp_path / "study"
    run_study(StudyConfig(**(TINY | {"methods": ["mp1+core"]})), out, progress=False)
    baseline = out / "cells" / "default" / "mp1+core" / "reach-v3" / "seed0" / "result.json"
    mtime = baseline.stat().st_mtime_ns

    ablation = StudyConfig(
        **TINY
        | {
            "name": "tiny_ablation",
            "methods": ["mp1+core"],
            "settings": [
                {"name": "default"},
                {"name": "no_ttg", "label": "w/o L_ttg", "stage1": {"lambda_ttg": 0.0}},
            ],
        }
    )
    result = run_study(ablation, out, progress=False)
    assert baseline.stat().st_mtime_ns == mtime  # the shared cell was read, not rerun
    assert sorted(c.method for c in result["cells"]) == ["mp1+core", "mp1+core [w/o L_ttg]"]
    assert (out / "studies" / "tiny_ablation.json").is_file()
    assert "w/o L_ttg" in (out / "report-tiny_ablation" / "report.md").read_text()
    assert "tiny test study" in (out / "report" / "report.md").read_text()  # left alone
    assert len(list((out / "encoders").rglob("encoder"))) == 2  # lambda_ttg=0 trains its own

    # a study whose cell of the same name is another experiment is refused, not mixed in
    other = StudyConfig(
        **(TINY | {"name": "tiny_other", "methods": ["mp1+core"], "final_episodes": 3})
    )
    with pytest.raises(ValueError, match="other settings"):
        run_study(other, out, progress=False)

    # the same cell in a study of more tasks: same fingerprint, but its Stage I would see other
    # tasks' demos too, so the kept cell (made with a reach-only encoder) is not its
    assert json.loads(baseline.read_text())["stage1_tasks"] == ["reach-v3"]
    wider = StudyConfig(**(TINY | {"tasks": ["reach", "push"], "methods": ["mp1+core"]}))
    runner = _Runner(wider, out, progress=False)
    with pytest.raises(ValueError, match=r"encoder trained on the tasks \['reach-v3'\]"):
        runner.run_cell(study_cells(wider)[0])


def test_cli_study(tmp_path, capsys):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY | {"methods": ["mp1", "dp3"]}))
    out = tmp_path / "cli"
    argv = ["study", "--config", str(config), "--out", str(out), "--no-progress"]
    assert cli_main([*argv, "--set", 'methods=["mp1"]']) == 0  # the override keeps one cell
    text = capsys.readouterr().out
    assert "mp1" in text and "report" in text and "cells 1/1" in text
    assert cli_main(["study", "--config", "nope", "--out", str(out)]) == 2
    assert "no study config" in capsys.readouterr().err


def test_task_identity_reaches_every_method_of_a_multi_task_study_only(tmp_path):
    import torch
    from tensordict import TensorDict

    from torchrl_core.envs import ALL_TASKS, task_id
    from torchrl_core.policies import build_policy

    methods = ["mp1", "mp1+text", "mp1+core", "mp1+random_task_goal", "dp3+no_z_goal"]
    base = TINY | {"tasks": ["reach", "push"], "methods": methods}
    multi = _Runner(StudyConfig(**base, multi_task=True), tmp_path, progress=False)
    single = _Runner(StudyConfig(**base), tmp_path, progress=False)
    assert multi.cfg.task_identity and not single.cfg.task_identity
    for runner, expected in ((multi, True), (single, False)):
        for cell in study_cells(runner.cfg):
            cfg = runner.policy_config(cell)
            policy, _ = build_policy(cfg)
            batch = TensorDict(
                {
                    ("observation", "state"): torch.randn(2, cfg.n_obs_steps, cfg.state_dim),
                    ("observation", "z_t"): torch.randn(2, cfg.n_obs_steps, cfg.goal_dim),
                    "z_goal": torch.randn(2, cfg.z_goal_dim),
                    "task_id": torch.tensor([task_id("reach"), task_id("push")]),
                },
                batch_size=[2],
            )
            cond = policy.condition(batch)
            tail = cond[:, -len(ALL_TASKS) :]
            one_hot = torch.nn.functional.one_hot(batch["task_id"], len(ALL_TASKS)).float()
            assert torch.equal(tail, one_hot) is expected, (cell.method, expected)
    # the identity is part of a cell's identity (fingerprint), absent when off
    cell = study_cells(multi.cfg)[0]
    assert multi.cell_settings(cell)["task_identity"] is True
    off = _Runner(StudyConfig(**base, multi_task=True, task_identity=False), tmp_path, False)
    assert "task_identity" not in off.cell_settings(study_cells(off.cfg)[0])


def test_study_design_errors_before_any_cell_runs():
    with pytest.raises(ValueError, match="task_identity is a multi-task setting"):
        StudyConfig(**TINY, task_identity=True)
    mixed = [{"name": "default"}, {"name": "mt", "stage3": {"policy": {"task_identity": True}}}]
    with pytest.raises(ValueError, match="setting 'mt' sets task_identity"):
        StudyConfig(**TINY, settings=mixed)
    with pytest.raises(ValueError, match="paired_statistics needs >= 2 seeds"):
        StudyConfig(**TINY, paired_statistics=True)
    assert StudyConfig(**(TINY | {"seeds": [0, 1]}), paired_statistics=True).paired_statistics
    stage3 = TINY["stage3"] | {"policy": {"state_dim": 18}}
    with pytest.raises(ValueError, match="derives it from demos.goal_visible"):
        StudyConfig(**(TINY | {"stage3": stage3}))
    with pytest.raises(ValueError, match="crop is a point-cloud setting"):
        StudyConfig(**(TINY | {"demos": TINY["demos"] | {"crop": "workspace"}}))


def test_image_methods_read_pixels_in_a_point_cloud_study():
    """Table 1's image baselines keep their observation: in a point-cloud study ``dp`` cells get
    their own 84x84 image demos and an image Stage I; the 3-D cells' settings are unchanged."""
    base = dict(name="t1", tasks=["reach"], obs="point_cloud", demos={"crop": "workspace"})
    both = StudyConfig(**base, methods=["dp3+core", "dp+core"])
    alone = StudyConfig(**base, methods=["dp3+core"])
    runner, before = _Runner(both, Path("unused"), False), _Runner(alone, Path("unused"), False)
    cells = {c.method: c for c in study_cells(both)}
    old = study_cells(alone)[0]
    assert runner.cell_settings(cells["dp3+core"]) == before.cell_settings(old)
    image = runner.cell_settings(cells["dp+core"])
    assert image["obs"] == "pixels" and image["image_size"] == 84
    assert image["stage1"]["preset"] == "image" and image["stage1"]["obs_key"] == "pixels"
    assert runner.policy_config(cells["dp+core"]).obs_keys == ("pixels", "agent_pos")
    view = runner.view_settings(both.settings[0], "pixels")
    assert view == {"image_size": 84, "goal_marker": False}
    with pytest.raises(ValueError, match=r"unknown obs 'rgb'; accepted values: \['state'"):
        StudyConfig(name="x", tasks=["reach"], methods=["dp"], obs="rgb")
    pixels_only = StudyConfig(name="px", tasks=["reach"], methods=["dp", "dp+core"], obs="pixels")
    assert {pixels_only.method_obs(m) for m in pixels_only.methods} == {"pixels"}


def test_an_encoder_trained_on_other_tasks_is_refused(tmp_path):
    from torchrl_core.persistence import ARTIFACT_CONFIG, atomic_write_text
    from torchrl_core.pipeline.study import _key

    cfg = StudyConfig(**(TINY | {"tasks": ["reach", "push"], "methods": ["mp1+core"]}))
    runner = _Runner(cfg, tmp_path, progress=False)
    setting, demos = cfg.settings[0], tmp_path / "demos" / "abc"
    s1 = runner.stage1_settings(setting, 0)
    path = tmp_path / "encoders" / _key(demos.name, s1) / "seed0" / "encoder"
    record = {"extra": {"stage1": {"tasks": ["push-v3", "reach-v3"]}}}
    atomic_write_text(path / ARTIFACT_CONFIG, json.dumps(record))
    assert runner.encoder(setting, 0, demos) == (path, 0.0)  # same tasks: read as it is
    record["extra"]["stage1"]["tasks"] = ["reach-v3"]  # e.g. a study of one of the two tasks
    atomic_write_text(path / ARTIFACT_CONFIG, json.dumps(record))
    with pytest.raises(ValueError, match=r"trained on the tasks \['reach-v3'\].*another folder"):
        runner.encoder(setting, 0, demos)


def test_cell_tasks_run_some_tasks_cells_on_the_whole_studys_encoders(tmp_path):
    cfg = StudyConfig(**(TINY | {"tasks": ["reach", "push", "drawer-open"]}), cell_tasks=["push"])
    assert {tuple(c.tasks) for c in study_cells(cfg)} == {("push-v3",)}
    runner = _Runner(cfg, tmp_path, progress=False)
    whole = _Runner(StudyConfig(**(TINY | {"tasks": cfg.tasks})), tmp_path, progress=False)
    cell = study_cells(cfg)[-1]  # the same experiment as the whole study's cell of that task
    assert runner.cell_fingerprint(cell) == whole.cell_fingerprint(cell)
    assert cfg.policy_tasks == ["push-v3"] and cfg.tasks == [
        "reach-v3",
        "push-v3",
        "drawer-open-v3",
    ]
    bad = [
        ({"cell_tasks": ["pick-place"]}, r"\['pick-place-v3'\] are not"),
        ({"cell_tasks": []}, "distinct tasks"),
        ({"cell_tasks": ["push", "push-v3"]}, "distinct tasks"),
        ({"cell_tasks": ["push"], "multi_task": True}, "single-task setting"),
    ]
    for extra, match in bad:
        with pytest.raises(ValueError, match=match):
            StudyConfig(**(TINY | {"tasks": ["reach", "push"]} | extra))
