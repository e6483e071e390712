"""The Meta-World and dm_control TorchRL environments and the task metadata."""

from __future__ import annotations

import contextlib
import functools
import signal

import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import EnvCreator, ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

import torchrl_core  # noqa: F401  (chooses the MuJoCo GL backend)
from torchrl_core.envs import (
    ALL_TASKS,
    DEFAULT_CROP_BOX,
    MAX_EPISODE_STEPS,
    OBS_MODES,
    TASK_GROUPS,
    TASK_INSTRUCTIONS,
    make_dmcontrol_env,
    make_metaworld_env,
    resolve_task_name,
    task_group,
    task_id,
)

SMALL = {"num_points": 64, "image_size": 64}


def _mw(env):
    """The Meta-World env inside a :func:`make_metaworld_env` TorchRL env."""
    return env.base_env._env._mw


@contextlib.contextmanager
def _closing(env):
    try:
        yield env
    finally:
        env.close()


@contextlib.contextmanager
def _deadline(seconds: int):
    """Fails (instead of hanging the session) when the block outlives ``seconds``."""

    def _raise(signum, frame):
        raise TimeoutError(f"block did not finish within {seconds} s")

    previous = signal.signal(signal.SIGALRM, _raise)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _expert_policy(task: str, *, retreat_after_success: bool = False):
    """Meta-World's scripted expert reading ``"full_state"``, as a TorchRL policy.

    With ``retreat_after_success`` the hand flees the goal once the episode has succeeded, so that
    Meta-World's own (unlatched) success flag falls back to false.
    """
    from metaworld.policies import ENV_POLICY_MAP

    expert = ENV_POLICY_MAP[resolve_task_name(task)]()

    def policy(td):
        obs = td["full_state"].numpy()
        if retreat_after_success and bool(td["success"]):
            action = np.zeros(4, dtype=np.float32)
            action[:3] = np.sign(obs[:3] - obs[36:39])
        else:
            action = expert.get_action(obs)
        td["action"] = torch.as_tensor(action, dtype=torch.float32)
        return td

    return policy


# --------------------------------------------------------------------------------------------
# Specs, shapes and dtypes


@pytest.mark.parametrize("task", ["reach", "drawer-open", "pick-place"])
@pytest.mark.parametrize(
    "obs",
    [*OBS_MODES, ("point_cloud", "agent_pos", "state")],
    ids=lambda o: o if isinstance(o, str) else "+".join(o),
)
def test_check_env_specs(task, obs):
    with _closing(make_metaworld_env(task, obs=obs, **SMALL)) as env:
        check_env_specs(env, seed=0)
        td = env.reset()
        for mode in (obs,) if isinstance(obs, str) else obs:
            assert mode in td.keys()


@pytest.fixture(scope="module")
def all_modes_rollout():
    env = make_metaworld_env("pick-place", obs=OBS_MODES, **SMALL)
    with _closing(env):
        yield env, env.rollout(4)


def test_keys_shapes_and_dtypes(all_modes_rollout):
    env, td = all_modes_rollout
    expected = {
        "point_cloud": ((64, 3), torch.float32),
        "agent_pos": ((9,), torch.float32),
        "state": ((18,), torch.float32),
        "pixels": ((64, 64, 3), torch.uint8),
        "full_state": ((39,), torch.float32),
        "success": ((), torch.bool),
        "step_count": ((1,), torch.int64),
    }
    for key, (shape, dtype) in expected.items():
        for value in (td[key], td["next", key]):
            assert value.shape == (4, *shape), key
            assert value.dtype == dtype, key
    assert td["action"].shape == (4, 4) and td["action"].dtype == torch.float32
    assert td["next", "reward"].shape == (4, 1) and td["next", "reward"].dtype == torch.float32
    assert torch.equal(env.action_spec.space.low, -torch.ones(4))
    assert torch.equal(env.action_spec.space.high, torch.ones(4))
    assert td["next", "step_count"].squeeze(-1).tolist() == [1, 2, 3, 4]


def test_observation_contents(all_modes_rollout):
    env, td = all_modes_rollout
    full = td["next", "full_state"]
    # "state" is the first 18 entries of Meta-World's vector: no goal.
    assert torch.equal(td["next", "state"], full[:, :18])
    # "agent_pos": the end-effector (hand body, Meta-World's own hand entry) first, the two
    # fingertips after, all near the hand.
    agent = td["next", "agent_pos"].reshape(4, 3, 3)
    assert torch.allclose(agent[:, 0], full[:, :3])
    assert (torch.linalg.norm(agent - full[:, None, :3], dim=-1) < 0.1).all()
    assert (torch.linalg.norm(agent[:, 1] - agent[:, 2], dim=-1) > 1e-3).all()  # two fingers
    # The image is a real render, not a constant frame; the cloud lies in the crop box.
    assert td["next", "pixels"].float().std() > 10
    cloud = td["next", "point_cloud"]
    lo = torch.tensor([b[0] for b in DEFAULT_CROP_BOX]) - 1e-6
    hi = torch.tensor([b[1] for b in DEFAULT_CROP_BOX]) + 1e-6
    assert ((cloud >= lo) & (cloud <= hi)).all()
    # Steps move the robot: consecutive full states differ.
    assert not torch.equal(td["full_state"], td["next", "full_state"])


def test_include_goal_appends_the_goal_position():
    with _closing(make_metaworld_env("reach", obs=("state", "full_state"))) as plain:
        assert plain.observation_spec["state"].shape == (18,)
    env = make_metaworld_env("reach", obs=("state", "full_state"), include_goal=True)
    with _closing(env):
        check_env_specs(env)
        assert env.observation_spec["state"].shape == (21,)
        td = env.rollout(3)
        for step in (td, td["next"]):
            assert step["state"].shape == (3, 21)
            assert torch.equal(step["state"][:, 18:], step["full_state"][:, 36:39])
            assert torch.equal(step["state"][:, :18], step["full_state"][:, :18])
        goal = td["state"][0, 18:].numpy()
        np.testing.assert_allclose(goal, _mw(env)._target_pos, atol=1e-6)


def test_remove_robot_zeroes_the_robot_entries_of_the_state():
    # the state-mode embodiment-free view: hand xyz and gripper zeroed, the objects kept
    env = make_metaworld_env("pick-place", obs=("state", "full_state"), remove_robot=True)
    with _closing(env):
        check_env_specs(env)
        td = env.rollout(4)
    for step in (td, td["next"]):
        assert torch.all(step["state"][:, :4] == 0)
        assert torch.equal(step["state"][:, 4:], step["full_state"][:, 4:18])
    # the robot moved, so the zeroed entries did carry something
    assert not torch.equal(td["full_state"][:, :4], td["next", "full_state"][:, :4])


# --------------------------------------------------------------------------------------------
# Seeding and the reset distribution


def test_seed_reproduces_the_first_reset():
    first = []
    for seed in (0, 0, 1):
        with _closing(make_metaworld_env("pick-place", obs="state", seed=seed)) as env:
            first.append(env.reset()["state"])
    assert torch.equal(first[0], first[1])
    assert not torch.equal(first[0], first[2])


@pytest.fixture(scope="module")
def pick_place_state_env():
    env = make_metaworld_env("pick-place", obs="state", seed=0)
    with _closing(env):
        yield env


def test_reset_seed_is_honoured(pick_place_state_env):
    env = pick_place_state_env
    a = env.reset(seed=3)["state"]
    env.rand_step(env.reset())  # unrelated episodes in between change nothing
    b = env.reset(seed=3)["state"]
    c = env.reset(seed=4)["state"]
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    # The seed moves the object (state[4:7] is the puck's position), not only the robot.
    assert not torch.allclose(a[4:7], c[4:7], atol=1e-3)


def test_reset_distribution_is_not_mt1s_fifty_states(pick_place_state_env):
    env = pick_place_state_env
    env.set_seed(0)
    states = {tuple(env.reset()["state"].tolist()) for _ in range(60)}
    assert len(states) == 60
    objects = {tuple(round(v, 5) for v in s[4:7]) for s in states}
    assert len(objects) == 60


# --------------------------------------------------------------------------------------------
# Success, termination and truncation


@pytest.fixture(scope="module")
def expert_reach_run():
    """The expert on reach for 150 steps (it first succeeds after ~50), then fleeing the goal."""
    env = make_metaworld_env("reach", obs="full_state", seed=0)
    with _closing(env):
        yield env.rollout(150, _expert_policy("reach", retreat_after_success=True))


def test_success_is_latched(expert_reach_run):
    td = expert_reach_run
    success = td["next", "success"]
    assert success.dtype == torch.bool and success.shape == (150,)
    assert success.any()
    first = int(success.nonzero()[0])
    assert 0 < first < 140
    assert success[first:].all()
    assert not success[:first].any()
    assert not td["next", "done"].any()  # success alone does not end the episode
    # The hand then fled the goal: Meta-World's own, recomputed flag would read false by now.
    final = td["next", "full_state"][-1]
    assert torch.linalg.norm(final[:3] - final[36:39]) > 0.1


def test_terminate_on_success_ends_at_the_first_success(expert_reach_run):
    first = int(expert_reach_run["next", "success"].nonzero()[0])
    env = make_metaworld_env("reach", obs="full_state", seed=0, terminate_on_success=True)
    with _closing(env):
        td = env.rollout(300, _expert_policy("reach"), break_when_any_done=True)
    assert td.shape == (first + 1,)  # same seed, same expert: same first success
    assert td["next", "terminated"][-1].item() and td["next", "success"][-1].item()
    assert not td["next", "truncated"].any()
    assert not td["next", "done"][:-1].any()
    assert not td["next", "success"][:-1].any()


def test_random_actions_do_not_solve_a_hard_task():
    assert "pick-place-v3" in TASK_GROUPS["hard"]
    with _closing(make_metaworld_env("pick-place", obs="state", seed=0)) as env:
        td = env.rollout(20)
    assert td.shape == (20,)
    assert not td["next", "success"].any()
    assert not td["next", "done"].any()


def test_max_episode_steps_truncates():
    env = make_metaworld_env("reach", obs="state", max_episode_steps=7)
    with _closing(env):
        td = env.rollout(20, break_when_any_done=True)
        assert td.shape == (7,)
        truncated = td["next", "truncated"].squeeze(-1)
        assert truncated[-1] and not truncated[:-1].any()
        assert td["next", "done"][-1].item() and not td["next", "terminated"].any()
        assert td["next", "step_count"][-1].item() == 7
        # A new episode starts cleanly after truncation.
        again = env.rollout(20, break_when_any_done=True)
        assert again.shape == (7,) and again["step_count"][0].item() == 0


# --------------------------------------------------------------------------------------------
# Batched envs and collectors


def test_serial_and_parallel_envs():
    make = functools.partial(make_metaworld_env, "reach", obs=("state", "point_cloud"), **SMALL)
    with _deadline(120):
        serial = SerialEnv(2, make)
        with _closing(serial):
            serial.set_seed(0)
            ref = serial.rollout(5)
        parallel = ParallelEnv(2, EnvCreator(make), mp_start_method="fork")
        with _closing(parallel):
            parallel.set_seed(0)
            td = parallel.rollout(5)
    for out in (ref, td):
        assert out.shape == (2, 5)
        assert out["next", "point_cloud"].shape == (2, 5, 64, 3)
        assert out["next", "state"].shape == (2, 5, 18)
        # Workers get different seeds: different initial states.
        assert not torch.equal(out["state"][0, 0], out["state"][1, 0])
    # Same seeds, same initial states, whether the workers are serial or parallel.
    assert torch.equal(ref["state"][:, 0], td["state"][:, 0])


def test_collector():
    make = functools.partial(make_metaworld_env, "reach", obs=("state", "agent_pos"))
    collector = Collector(make, policy=None, frames_per_batch=20, total_frames=40)
    batches = []
    try:
        for batch in collector:
            batches.append(batch)
    finally:
        collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch.numel() == 20
        assert batch["next", "state"].shape[-1] == 18
        assert batch["next", "agent_pos"].shape[-1] == 9
        assert batch["action"].abs().max() <= 1
    # The second batch continues the first episode.
    assert batches[1]["next", "step_count"].max().item() == 40


# --------------------------------------------------------------------------------------------
# Tasks


def test_task_groups():
    sizes = {group: len(tasks) for group, tasks in TASK_GROUPS.items()}
    assert sizes == {"easy": 28, "medium": 11, "hard": 6, "very_hard": 5}
    union = [t for tasks in TASK_GROUPS.values() for t in tasks]
    assert len(union) == len(set(union)) == 50  # disjoint
    assert set(union) == set(ALL_TASKS)
    assert list(ALL_TASKS) == sorted(ALL_TASKS)
    for group, tasks in TASK_GROUPS.items():
        for task in tasks:
            assert task_group(task) == group


def test_task_instructions_and_ids():
    assert set(TASK_INSTRUCTIONS) == set(ALL_TASKS)
    for task in ALL_TASKS:
        assert isinstance(TASK_INSTRUCTIONS[task], str) and TASK_INSTRUCTIONS[task].strip()
    assert len(set(TASK_INSTRUCTIONS.values())) == 50
    assert [task_id(t) for t in ALL_TASKS] == list(range(50))
    assert task_id("reach") == task_id("reach-v3")


def test_all_tasks_exist_in_metaworld():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert set(ALL_TASKS) == set(ALL_V3_ENVIRONMENTS)


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("drawer-open", "drawer-open-v3"),
        ("drawer-open-v3", "drawer-open-v3"),
        ("Drawer_Open", "drawer-open-v3"),
        (" reach ", "reach-v3"),
    ],
)
def test_resolve_task_name(name, expected):
    assert resolve_task_name(name) == expected


def test_unknown_task_names_the_accepted_ones():
    with pytest.raises(ValueError, match="Unknown Meta-World task") as err:
        resolve_task_name("drawer-opn")
    assert "drawer-open-v3" in str(err.value)  # the close match
    assert "window-close" in str(err.value)  # the full list
    with pytest.raises(ValueError, match="reach"):
        make_metaworld_env("reach-v2")
    with pytest.raises(TypeError):
        resolve_task_name(3)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"obs": "depth"}, "observation mode.*point_cloud"),
        ({"obs": ("state", "rgb")}, "observation mode.*rgb"),
        ({"obs": ()}, "at least one observation mode"),
        ({"camera": "nope"}, "Unknown camera 'nope'.*corner4"),
        ({"num_points": 0}, "num_points"),
        ({"num_points": -4}, "num_points"),
        ({"max_episode_steps": MAX_EPISODE_STEPS + 1}, "max_episode_steps.*500"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"image_size": 0}, "image_size"),
        ({"fps_backend": "cuda"}, "FPS backend"),
    ],
)
def test_bad_arguments_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_metaworld_env("reach", **kwargs)


@pytest.mark.parametrize("task", ALL_TASKS)
def test_every_task_builds_and_steps(task):
    with _closing(make_metaworld_env(task, obs="state", seed=0)) as env:
        td = env.rand_step(env.reset())
    state = td["next", "state"]
    assert state.shape == (18,) and torch.isfinite(state).all()
    assert td["next", "step_count"].item() == 1
    assert not td["next", "done"].item()


# --------------------------------------------------------------------------------------------
# dm_control


@pytest.mark.parametrize(
    ("domain", "task", "state_dim"), [("cheetah", "run", 17), ("reacher", "easy", 6)]
)
@pytest.mark.parametrize("obs", ["state", "pixels", ("state", "pixels")], ids=str)
def test_dmcontrol_specs(domain, task, state_dim, obs):
    with _closing(make_dmcontrol_env(domain, task, obs=obs, image_size=48)) as env:
        check_env_specs(env, seed=0)
        td = env.rollout(3)
    modes = (obs,) if isinstance(obs, str) else obs
    if "state" in modes:
        assert td["next", "state"].shape == (3, state_dim)
        assert td["next", "state"].dtype == torch.float32
    else:
        assert "state" not in td["next"].keys()
    if "pixels" in modes:
        assert td["next", "pixels"].shape == (3, 48, 48, 3)
        assert td["next", "pixels"].dtype == torch.uint8
        assert td["next", "pixels"].float().std() > 1
    else:
        assert "pixels" not in td["next"].keys()
    # Only the requested keys: dm_control's individual entries are folded into "state".
    assert {"position", "velocity", "to_target"}.isdisjoint(td["next"].keys())
    assert td["action"].dtype == td["next", "reward"].dtype == torch.float32
    assert td["next", "step_count"][-1].item() == 3


def test_dmcontrol_flattens_matrix_and_scalar_entries():
    # manipulator has an [8, 2] entry, walker a scalar one.
    for domain, task, dim in (("manipulator", "bring_ball", 44), ("walker", "walk", 24)):
        with _closing(make_dmcontrol_env(domain, task)) as env:
            check_env_specs(env)
            assert env.rollout(2)["next", "state"].shape == (2, dim)


def test_dmcontrol_seed_and_frame_skip():
    states = []
    for seed in (5, 5, 6):
        with _closing(make_dmcontrol_env("reacher", "easy", seed=seed)) as env:
            states.append(env.reset()["state"])
    assert torch.equal(states[0], states[1])
    assert not torch.equal(states[0], states[2])
    with _closing(make_dmcontrol_env("cartpole", "balance", frame_skip=100)) as env:
        td = env.rollout(50)  # dm_control's 1000-step limit in 10 actions
    assert td.shape == (10,) and td["next", "truncated"][-1].item()


@pytest.mark.parametrize(
    ("args", "kwargs", "message"),
    [
        (("chetah", "run"), {}, "Unknown dm_control domain 'chetah'.*cheetah"),
        (("cheetah", "walk"), {}, "Unknown task 'walk'.*run"),
        (("cheetah", "run"), {"obs": "point_cloud"}, "observation mode.*state, pixels"),
        (("cheetah", "run"), {"obs": "pixels", "camera_id": 9}, "Unknown camera 9"),
        (("cheetah", "run"), {"obs": "pixels", "camera_id": "top"}, "Unknown camera 'top'.*side"),
        (("cheetah", "run"), {"obs": "pixels", "image_size": 0}, "image_size"),
        (("cheetah", "run"), {"frame_skip": 0}, "frame_skip"),
    ],
)
def test_dmcontrol_bad_arguments_raise(args, kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_dmcontrol_env(*args, **kwargs)
