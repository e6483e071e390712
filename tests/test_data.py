"""Demonstration generation, on-disk datasets and the ``generate`` CLI."""

from __future__ import annotations

import json
import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import SliceSampler

import torchrl_core  # noqa: F401  (chooses the MuJoCo GL backend)
from torchrl_core.cli import main as cli_main
from torchrl_core.data import (
    FORMAT_VERSION,
    SEED_OFFSETS,
    DatasetFormatError,
    DemoDataset,
    DemonstratorConfig,
    DemoSpec,
    ObservationConfig,
    ScriptedDemonstrator,
    find_demo_datasets,
    generate_demo_dataset,
    generate_demos,
    generate_task_datasets,
    read_metadata,
    write_demo_dataset,
)
from torchrl_core.envs import make_metaworld_env, task_id

STATE = ObservationConfig(obs=("state", "agent_pos"))
SMALL_PC = ObservationConfig(obs=("point_cloud", "agent_pos"), num_points=64, image_size=64)


@pytest.fixture(scope="module")
def reach_robot():
    return generate_demos(DemoSpec("reach", "robot", 3, observation=STATE), progress=False)


def _episode_ids_are_contiguous(ids: torch.Tensor) -> bool:
    values, counts = torch.unique_consecutive(ids, return_counts=True)
    return values.tolist() == list(range(len(values))) and bool((counts > 0).all())


class TestDemonstrators:
    def test_expert_succeeds_and_perturbed_moves_differently(self):
        env = make_metaworld_env("reach", obs="full_state", seed=None, terminate_on_success=True)
        trajs = {}
        for kind in ("expert", "perturbed"):
            dem = ScriptedDemonstrator("reach", kind)
            dem.reset(5)
            trajs[kind] = env.rollout(
                200, dem, auto_reset=False, tensordict=env.reset(seed=5), break_when_any_done=True
            )
            assert bool(trajs[kind]["next", "success"][-1]), kind
        env.close()
        # Same start, different motion: the perturbed demonstrator is slower and noisy.
        assert torch.equal(trajs["expert"]["full_state"][0], trajs["perturbed"]["full_state"][0])
        assert trajs["perturbed"].shape[0] > trajs["expert"].shape[0]

    def test_per_episode_randomness_comes_from_the_seed(self):
        a, b = ScriptedDemonstrator("push", "stopped"), ScriptedDemonstrator("push", "stopped")
        a.reset(11)
        b.reset(11)
        assert a.stop_step == b.stop_step
        assert a.horizon(300) == a.stop_step + a.config.hold_steps
        stops = set()
        for s in range(20):
            a.reset(s)
            stops.add(a.stop_step)
        assert len(stops) > 5

    def test_bad_demonstrator(self):
        with pytest.raises(ValueError, match="accepted: expert, perturbed, stopped"):
            DemonstratorConfig(kind="teleop")
        with pytest.raises(ValueError, match="speed_range"):
            DemonstratorConfig(kind="perturbed", speed_range=(0.0, 1.0))


class TestGeneration:
    def test_robot_demos_layout(self, reach_robot):
        episodes, info = reach_robot
        assert info["seeds"] == [0, 1, 2] and info["rejected_seeds"] == []
        assert _episode_ids_are_contiguous(episodes["episode"])
        # TorchRL layout: root is step t, "next" is t + 1, one done per episode at its end.
        assert episodes["next", "done"].sum() == 3
        assert torch.equal(
            episodes["next", "state"][:-1][~episodes["next", "done"][:-1, 0]],
            episodes["state"][1:][~episodes["next", "done"][:-1, 0]],
        )
        assert episodes["action"].shape[-1] == 4 and ("next", "reward") in episodes.keys(True)
        assert episodes["episode_success"].all()
        assert (episodes["task_id"] == task_id("reach")).all()
        assert "full_state" not in episodes.keys()  # read by the expert, not stored unless asked
        for e in range(3):
            ep = episodes[episodes["episode"] == e]
            n = ep.shape[0]
            assert ep["step_count"].squeeze(-1).tolist() == list(range(n))
            assert (ep["episode_length"] == n).all()
            assert bool(ep["next", "terminated"][-1]) and bool(ep["next", "success"][-1])
            assert not ep["next", "success"][:-1].any()  # stopped at the first success

    def test_kinds_use_disjoint_seeds_and_drop_actions(self):
        spec_af = DemoSpec("reach", "action_free", 2, observation=STATE)
        spec_f = DemoSpec("reach", "failed", 2, observation=STATE)
        af, af_info = generate_demos(spec_af, progress=False)
        failed, f_info = generate_demos(spec_f, progress=False)
        assert af_info["seeds"][0] == SEED_OFFSETS["action_free"]
        assert f_info["seeds"][0] >= SEED_OFFSETS["failed"]
        for eps in (af, failed):
            keys = eps.keys(True)
            assert "action" not in keys and ("next", "reward") not in keys
        assert af["episode_success"].all()
        assert not failed["episode_success"].any() and not failed["next", "success"].any()
        # Failed demos end by truncation (the demonstrator gave up), not by success.
        ends = failed["next", "done"].squeeze(-1)
        assert failed["next", "truncated"].squeeze(-1)[ends].all()

    def test_same_seed_same_dataset(self, reach_robot):
        again, info = generate_demos(
            DemoSpec("reach", "robot", 3, observation=STATE), progress=False
        )
        assert info["seeds"] == reach_robot[1]["seeds"]
        assert torch.equal(again["state"], reach_robot[0]["state"])
        assert torch.equal(again["action"], reach_robot[0]["action"])

    def test_point_cloud_action_free_without_robot(self):
        spec = DemoSpec(
            "drawer-open",
            "action_free",
            1,
            observation=ObservationConfig(
                obs=("point_cloud",), num_points=64, image_size=64, remove_robot=True
            ),
            demonstrator=DemonstratorConfig(kind="perturbed"),
        )
        eps, _ = generate_demos(spec, progress=False)
        assert eps["point_cloud"].shape[1:] == (64, 3)
        assert torch.isfinite(eps["point_cloud"]).all()

    def test_impossible_kind_gives_clear_error(self):
        # A demonstrator that stops at once cannot produce successful demos.
        never = DemonstratorConfig(kind="stopped", stop_range=(0, 0), hold_steps=3)
        spec = DemoSpec(
            "pick-place", "robot", 1, observation=STATE, demonstrator=never, max_attempts=2
        )
        with pytest.raises(RuntimeError, match="Only 0 of 1 robot episodes"):
            generate_demos(spec, progress=False)

    def test_bad_specs(self):
        with pytest.raises(ValueError, match="Unknown demo kind"):
            DemoSpec("reach", "video", 1)
        with pytest.raises(ValueError, match="Unknown Meta-World task"):
            DemoSpec("reachh", "robot", 1)
        with pytest.raises(ValueError, match="num_points"):
            ObservationConfig(num_points=0)
        with pytest.raises(ValueError, match="Unknown camera"):
            ObservationConfig(camera="corner9")
        with pytest.raises(ValueError, match="Unknown observation mode"):
            ObservationConfig(obs=("depth",))
        with pytest.raises(ValueError, match="max_episode_steps"):
            DemoSpec("reach", "robot", 1, max_episode_steps=501)


class TestDataset:
    def test_round_trip(self, tmp_path, reach_robot):
        path = generate_demo_dataset(
            DemoSpec("reach", "robot", 3, observation=STATE),
            tmp_path / "reach" / "robot",
            progress=False,
        )
        ds = DemoDataset(path, batch_size=16)
        episodes, _ = reach_robot
        assert len(ds) == episodes.shape[0]
        assert ds.kind == "robot" and ds.task == "reach-v3" and ds.num_episodes == 3
        assert ds.metadata["format_version"] == FORMAT_VERSION
        assert ds.metadata["observation"]["obs"] == ["state", "agent_pos"]
        assert torch.equal(ds.data["state"], episodes["state"])
        assert torch.equal(ds.episode(2)["state"], episodes[episodes["episode"] == 2]["state"])
        assert [e.shape[0] for e in ds.episodes()] == ds.metadata["episode_lengths"]
        assert ds.sample()["state"].shape == (16, 18)
        with pytest.raises(IndexError):
            ds.episode(3)
        with pytest.raises(RuntimeError):
            ds.extend(episodes[:2])  # datasets are read-only

    def test_slice_sampling_stays_within_episodes(self, tmp_path):
        path = generate_demo_dataset(
            DemoSpec("reach", "robot", 3, observation=STATE), tmp_path / "ds", progress=False
        )
        ds = DemoDataset(
            path, batch_size=4 * 8, sampler=SliceSampler(slice_len=8, traj_key="episode")
        )
        batch = ds.sample().reshape(4, 8)
        assert (batch["episode"] == batch["episode"][:, :1]).all()
        steps = batch["step_count"].squeeze(-1)
        assert (steps[:, 1:] - steps[:, :-1] == 1).all()

    def test_refuses_to_overwrite(self, tmp_path, reach_robot):
        episodes, _ = reach_robot
        path = write_demo_dataset(tmp_path / "ds", episodes, {"task": "reach-v3", "kind": "robot"})
        with pytest.raises(FileExistsError, match="overwrite"):
            write_demo_dataset(path, episodes, {"task": "reach-v3", "kind": "robot"})
        write_demo_dataset(
            path, episodes[:10], {"task": "reach-v3", "kind": "robot"}, overwrite=True
        )
        assert TensorDict.load_memmap(path / "data").shape[0] == 10
        other = tmp_path / "precious"
        other.mkdir()
        (other / "thesis.txt").write_text("do not delete")
        with pytest.raises(FileExistsError, match="not a torchrl_core demo dataset"):
            write_demo_dataset(other, episodes, {}, overwrite=True)
        assert (other / "thesis.txt").read_text() == "do not delete"
        assert sorted(os.listdir(tmp_path)) == ["ds", "precious"]  # no temporary left behind

    def test_interrupted_write_leaves_nothing(self, tmp_path, reach_robot, monkeypatch):
        episodes, _ = reach_robot
        path = write_demo_dataset(tmp_path / "ds", episodes, {"kind": "robot"})
        before = TensorDict.load_memmap(path / "data")["state"].clone()

        def boom(*args, **kwargs):
            raise KeyboardInterrupt

        monkeypatch.setattr(json, "dumps", boom)  # dies after the data, before the metadata
        with pytest.raises(KeyboardInterrupt):
            write_demo_dataset(path, episodes[:5], {"kind": "robot"}, overwrite=True)
        monkeypatch.undo()
        assert sorted(os.listdir(tmp_path)) == ["ds"]
        assert torch.equal(TensorDict.load_memmap(path / "data")["state"], before)
        with pytest.raises(KeyboardInterrupt):
            monkeypatch.setattr(json, "dumps", boom)
            write_demo_dataset(tmp_path / "new", episodes, {"kind": "robot"})
        assert sorted(os.listdir(tmp_path)) == ["ds"]

    def test_bad_paths(self, tmp_path, reach_robot):
        with pytest.raises(FileNotFoundError):
            DemoDataset(tmp_path / "missing")
        (tmp_path / "junk").mkdir()
        with pytest.raises(DatasetFormatError, match="not a torchrl_core demo dataset"):
            DemoDataset(tmp_path / "junk")
        path = write_demo_dataset(tmp_path / "old", reach_robot[0], {"kind": "robot"})
        meta = json.loads((path / "metadata.json").read_text())
        meta["format_version"] = 0
        (path / "metadata.json").write_text(json.dumps(meta))
        with pytest.raises(DatasetFormatError, match="format version 0"):
            read_metadata(path)
        meta["format"] = "lerobot"
        (path / "metadata.json").write_text(json.dumps(meta))
        with pytest.raises(DatasetFormatError, match="holds something else"):
            DemoDataset(path)


def test_task_datasets_refuse_before_working(tmp_path):
    counts = {"robot": 1, "action_free": 1, "failed": 0}
    paths = generate_task_datasets("reach", tmp_path, counts, observation=STATE, progress=False)
    assert set(paths) == {"robot", "action_free"}
    assert find_demo_datasets(tmp_path) == sorted(paths.values())
    with pytest.raises(FileExistsError, match="already exist"):
        generate_task_datasets("reach", tmp_path, counts, observation=STATE, progress=False)


def test_resume_keeps_complete_datasets(tmp_path):
    first = generate_task_datasets(
        "reach", tmp_path, {"robot": 1}, observation=STATE, progress=False
    )
    stamp = (first["robot"] / "metadata.json").stat().st_mtime_ns
    counts = {"robot": 1, "action_free": 1}
    paths = generate_task_datasets(
        "reach", tmp_path, counts, observation=STATE, resume=True, progress=False
    )
    assert (paths["robot"] / "metadata.json").stat().st_mtime_ns == stamp  # kept, not redone
    assert read_metadata(paths["action_free"])["kind"] == "action_free"
    with pytest.raises(FileExistsError, match="differs in: num_episodes"):
        generate_task_datasets(
            "reach", tmp_path, {"robot": 2}, observation=STATE, resume=True, progress=False
        )


def test_parallel_generation_matches_serial(tmp_path):
    spec = DemoSpec("reach", "robot", 4, observation=SMALL_PC)
    serial, s_info = generate_demos(spec, workers=1, progress=False)
    parallel, p_info = generate_demos(spec, workers=2, progress=False)
    assert s_info["seeds"] == p_info["seeds"]
    assert torch.equal(serial["point_cloud"], parallel["point_cloud"])
    assert torch.equal(serial["action"], parallel["action"])


class TestCLI:
    def test_generate_and_info(self, tmp_path, capsys):
        argv = [
            "generate",
            "--tasks",
            "reach",
            "--robot-demos",
            "2",
            "--action-free-demos",
            "2",
            "--failed-demos",
            "1",
            "--obs",
            "state",
            "--workers",
            "1",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
        assert cli_main(argv) == 0
        out = capsys.readouterr().out
        assert len(out.strip().splitlines()) == 3 and "reach-v3/action_free" in out
        kinds = {read_metadata(p)["kind"] for p in find_demo_datasets(tmp_path)}
        assert kinds == {"robot", "action_free", "failed"}
        assert cli_main(argv) == 2  # exists: refuses without --overwrite
        assert "--overwrite" in capsys.readouterr().err
        assert cli_main(["info", str(tmp_path)]) == 0
        info = capsys.readouterr().out
        assert "robot, 2 episodes" in info and "failed, 1 episodes" in info

    @pytest.mark.parametrize(
        "args, message",
        [
            (["--tasks", "open-the-fridge"], "Unknown Meta-World task"),
            (["--num-points", "0"], "num_points"),
            (["--camera", "corner9"], "Unknown camera"),
            (["--robot-demos", "-1"], "robot_demos must be an integer >= 0"),
            (["--max-episode-steps", "900"], "max_episode_steps"),
        ],
    )
    def test_generate_bad_input(self, tmp_path, capsys, args, message):
        assert cli_main(["generate", "--out", str(tmp_path), *args]) == 2
        assert message in capsys.readouterr().err
        assert os.listdir(tmp_path) == []

    def test_help_explains_subcommands(self, capsys):
        assert cli_main(["--help"]) == 0
        out = capsys.readouterr().out
        for cmd in ("generate", "info", "tasks"):
            assert cmd in out
        with pytest.raises(SystemExit):
            cli_main(["generate", "--help"])
        assert "--action-free-demos" in capsys.readouterr().out


def test_mixed_action_free_sources(tmp_path):
    """A mixed action-free set: the main source plus another demonstrator, on disjoint seeds,
    each in its own folder, both read by Stage I as action-free data."""
    from torchrl_core.data import SOURCE_SEED_STRIDE, ActionFreeSource
    from torchrl_core.pipeline.outcome_training import (
        OutcomeTrainingConfig,
        find_stage1_datasets,
    )

    extra = [
        ActionFreeSource(2, demonstrator=DemonstratorConfig("perturbed")),
        ActionFreeSource(0),  # an empty source writes nothing
    ]
    kw = {"observation": STATE, "extra_action_free": extra, "progress": False}
    paths = generate_task_datasets("reach", tmp_path, {"action_free": 2}, **kw)
    assert set(paths) == {"action_free", "action_free_2"}
    main, other = read_metadata(paths["action_free"]), read_metadata(paths["action_free_2"])
    assert main["kind"] == other["kind"] == "action_free"
    assert other["demonstrator"]["kind"] == "perturbed" and main["demonstrator"]["kind"] == "expert"
    assert other["seeds"][0] == SEED_OFFSETS["action_free"] + SOURCE_SEED_STRIDE
    assert not set(main["seeds"]) & set(other["seeds"])
    cfg = OutcomeTrainingConfig(data=[str(tmp_path)], out=str(tmp_path / "run"))
    assert sorted(ds.root for ds in find_stage1_datasets(cfg)) == sorted(paths.values())
    stamp = (paths["action_free_2"] / "metadata.json").stat().st_mtime_ns
    again = generate_task_datasets("reach", tmp_path, {"action_free": 2}, resume=True, **kw)
    assert again == paths and (paths["action_free_2"] / "metadata.json").stat().st_mtime_ns == stamp
    with pytest.raises(TypeError, match="ActionFreeSource items"):
        generate_task_datasets("reach", tmp_path / "x", {}, extra_action_free=[3], progress=False)
    with pytest.raises(ValueError, match="at most 9 extra"):
        many = [ActionFreeSource(1)] * 10
        generate_task_datasets("reach", tmp_path / "x", {}, extra_action_free=many, progress=False)
    with pytest.raises(ValueError, match="more than the 100000 between two sources"):
        big = [ActionFreeSource(40_000)]
        generate_task_datasets("reach", tmp_path / "x", {}, extra_action_free=big, progress=False)
    assert not (tmp_path / "x").exists()  # refused before anything was written
