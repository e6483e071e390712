"""Goal methods of the identifiable experiment (issue 20): +TEXT with z_t, the task one-hot of
multi-task training, the per-task random goal, and version-1 policy files."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_core.envs import ALL_TASKS, task_id
from torchrl_core.modules import GoalConditioning
from torchrl_core.pipeline import random_task_goals
from torchrl_core.policies import PolicyConfig, build_policy
from torchrl_core.transforms import GoalPrototypeTransform


def _state_batch(cfg: PolicyConfig, batch: int = 3, tasks: tuple[str, ...] = ("reach-v3",)):
    g = torch.Generator().manual_seed(0)
    ids = torch.tensor([task_id(tasks[i % len(tasks)]) for i in range(batch)])
    return TensorDict(
        {
            ("observation", "state"): torch.randn(
                batch, cfg.n_obs_steps, cfg.state_dim, generator=g
            ),
            ("observation", "z_t"): torch.randn(batch, cfg.n_obs_steps, cfg.goal_dim, generator=g),
            "z_goal": torch.randn(batch, cfg.z_goal_dim, generator=g),
            "task_id": ids,
        },
        batch_size=[batch],
    )


def test_text_condition_holds_z_t_beside_the_text_embedding():
    cfg = PolicyConfig(obs="state", goal="text")
    policy, _ = build_policy(cfg)
    td = _state_batch(cfg)
    cond = policy.condition(td)
    obs_dim = policy.goal.obs_dim
    assert cond.shape == (3, obs_dim + cfg.goal_dim + 384)
    # the paper's +TEXT: CORE's interface, z_goal replaced by the sentence embedding
    torch.testing.assert_close(cond[:, obs_dim : obs_dim + 64], td["observation", "z_t"][:, -1])
    torch.testing.assert_close(cond[:, obs_dim + 64 :], td["z_goal"])
    assert ("observation", "z_t") in policy.in_keys
    # text_only is the former [obs; e_text]: no z_t read, none in the condition
    only, _ = build_policy(PolicyConfig(obs="state", goal="text_only"))
    assert ("observation", "z_t") not in only.in_keys
    assert only.condition(td).shape == (3, obs_dim + 384)


@pytest.mark.parametrize("goal", ["none", "core", "text", "random_task_goal", "no_z_goal"])
def test_task_identity_reaches_every_method_only_when_asked(goal):
    tasks = ("reach-v3", "push-v3", "pick-place-v3")
    with_id = PolicyConfig(obs="state", goal=goal, task_identity=True)
    policy, _ = build_policy(with_id)
    td = _state_batch(with_id, batch=6, tasks=tasks)
    cond = policy.condition(td)
    one_hot = torch.nn.functional.one_hot(td["task_id"], len(ALL_TASKS)).float()
    torch.testing.assert_close(cond[:, -len(ALL_TASKS) :], one_hot)
    assert "task_id" in policy.in_keys
    # single-task policies (the default) read no identity: nothing of task_id in the condition
    plain, _ = build_policy(PolicyConfig(obs="state", goal=goal))
    assert "task_id" not in plain.in_keys
    assert plain.condition(td).shape[-1] == cond.shape[-1] - len(ALL_TASKS)
    other = td.clone()
    other["task_id"] = torch.full_like(td["task_id"], task_id("door-open"))
    torch.testing.assert_close(plain.condition(other), plain.condition(td))
    assert not torch.equal(policy.condition(other), cond)


def test_task_one_hot_bad_input():
    cond = GoalConditioning(8, 4, variant="none", num_tasks=5)
    obs = torch.randn(2, 8)
    with pytest.raises(ValueError, match="task_id is None"):
        cond(obs)
    with pytest.raises(ValueError, match=r"task ids must lie in \[0, 5\)"):
        cond(obs, task_id=torch.tensor([1, 5]))
    with pytest.raises(ValueError, match="one integer per row"):
        cond(obs, task_id=torch.tensor([1.0, 2.0]))
    with pytest.raises(ValueError, match="z_goal_dim .* must equal goal_dim"):
        GoalConditioning(8, 4, variant="gated_delta", z_goal_dim=6)


def test_random_task_goal_is_fixed_per_task_and_random_goal_is_not():
    tasks = ["reach-v3", "push-v3"]
    table = random_task_goals(tasks, 16, seed=3)
    assert not torch.allclose(table[task_id("reach-v3")], table[task_id("push-v3")])
    fixed = GoalPrototypeTransform(table, mode="prototype")
    per_episode = GoalPrototypeTransform(table, mode="random", seed=0, episode_key="episode")
    frames = TensorDict(
        {
            "task_id": torch.full((4,), task_id("push-v3")),
            "episode": torch.tensor([0, 0, 1, 2]),
        },
        batch_size=[4],
    )
    z_fixed = fixed(frames.clone())["z_goal"]
    z_random = per_episode(frames.clone())["z_goal"]
    # the identity control: one constant vector for every frame of the task, whatever the episode
    assert all(torch.equal(z_fixed[i], table[task_id("push-v3")]) for i in range(4))
    # the paper's random z_goal: a new vector per episode (same within one)
    torch.testing.assert_close(z_random[0], z_random[1])
    assert not torch.allclose(z_random[1], z_random[2])
    assert not torch.allclose(z_random[2], z_random[3])
    # another seed gives other vectors; the same seed the same ones
    assert not torch.allclose(
        random_task_goals(tasks, 16, seed=4)[task_id("reach-v3")], table[task_id("reach-v3")]
    )
    torch.testing.assert_close(
        random_task_goals(tasks, 16, seed=3)[task_id("reach-v3")], table[task_id("reach-v3")]
    )
