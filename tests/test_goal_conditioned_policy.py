"""The Stage-III policy: [obs feature; z_t; z_goal] -> action chunk (paper, equation 6)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_core.modules import (
    ChunkObservationEncoder,
    ConditionalUnet1D,
    DiffusionChunkActor,
    GoalConditionedChunkPolicy,
    GoalConditioning,
    MeanFlowChunkActor,
    ObsActionNormalizer,
)
from torchrl_core.objectives import DiffusionChunkLoss, MeanFlowLoss

H, A, TO, D = 8, 4, 2, 16


def make_policy(backbone="mp1", variant="core", seed=0):
    torch.manual_seed(seed)
    enc = ChunkObservationEncoder(
        point_cloud_key=None, agent_pos_key="agent_pos", n_obs_steps=TO, agent_pos_dim=9
    )
    goal = GoalConditioning(enc.out_dim, D, variant=variant)
    net = ConditionalUnet1D(
        A, goal.out_dim, down_dims=(16, 32), num_time_inputs=2 if backbone == "mp1" else 1
    )
    if backbone == "mp1":
        loss = MeanFlowLoss(net, H, A)
        actor = MeanFlowChunkActor.from_loss(loss)
    else:
        loss = DiffusionChunkLoss(net, H, A)
        actor = DiffusionChunkActor.from_loss(loss)
    data = TensorDict(
        {"action": torch.rand(200, A) * 4 - 2, "agent_pos": torch.randn(200, 9) * 3},
        batch_size=[200],
    )
    norm = ObsActionNormalizer().fit(data, ["action", "agent_pos"])
    return GoalConditionedChunkPolicy(enc, goal, actor, norm, obs_keys=["agent_pos"]), loss


def batch(b=5, z_goal=None):
    return TensorDict(
        {
            ("observation", "agent_pos"): torch.randn(b, TO, 9),
            ("observation", "z_t"): torch.nn.functional.normalize(torch.randn(b, TO, D), dim=-1),
            "z_goal": torch.nn.functional.normalize(torch.randn(b, D), dim=-1)
            if z_goal is None
            else z_goal,
            "action_chunk": torch.rand(b, H, A) * 4 - 2,
            "action_is_pad": torch.zeros(b, H, dtype=torch.bool),
        },
        batch_size=[b],
    )


@pytest.mark.parametrize("backbone", ["mp1", "dp3"])
def test_shapes_range_and_goal_is_used(backbone):
    policy, _ = make_policy(backbone)
    td = batch()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = policy(td.clone())["action_chunk"]
        other = td.clone()
        other["z_goal"] = -other["z_goal"]
        b = policy(other)["action_chunk"]
    assert a.shape == (5, H, A)
    # Unnormalised to the data's range ([-2, 2]), not the network's [-1, 1].
    assert a.abs().max() <= 2.0 + 1e-4
    assert not torch.allclose(a, b)  # the condition is really used


def test_variant_none_ignores_the_goal():
    policy, _ = make_policy(variant="none")
    td = batch()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = policy(td.clone())["action_chunk"]
        td["z_goal"] = -td["z_goal"]
        b = policy(td.exclude(("observation", "z_t")))["action_chunk"]
    assert torch.equal(a, b)


def test_training_step_through_the_policy():
    policy, loss = make_policy("mp1")
    params = list(policy.obs_encoder.parameters()) + list(loss.parameters())
    opt = torch.optim.Adam(params, lr=1e-3)
    td = batch(8)
    out = loss(policy.loss_inputs(td))
    out["loss_meanflow"].backward()
    grads = [p.grad for p in policy.obs_encoder.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    opt.step()
    inputs = policy.loss_inputs(td)
    # The loss sees normalised actions, which map back exactly to the data's.
    back = policy.normalizer.unnormalize_action(inputs["action_chunk"])
    assert torch.allclose(back, td["action_chunk"], atol=1e-5)
    assert inputs["action_chunk"].abs().max() <= 1.05


def test_checkpoint_round_trip_reproduces_actions():
    policy, _ = make_policy("dp3", seed=0)
    fresh, _ = make_policy("dp3", seed=1)
    fresh.load_state_dict(policy.state_dict())
    td = batch()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(policy(td.clone())["action_chunk"], fresh(td.clone())["action_chunk"])


def test_missing_goal_is_a_clear_error():
    policy, _ = make_policy(variant="core")
    with pytest.raises(KeyError, match="z_goal"):
        policy(batch().exclude("z_goal"))


def test_policy_runs_in_metaworld_through_the_core_transforms():
    """History (CatFrames), z_t and z_goal (CORE transforms), receding-horizon execution."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.collectors import Collector
    from torchrl.envs import (
        CatFrames,
        Compose,
        InitTracker,
        SerialEnv,
        TransformedEnv,
        UnsqueezeTransform,
    )
    from torchrl.envs.utils import check_env_specs
    from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

    from torchrl_core.envs import make_metaworld_env
    from torchrl_core.modules import encoder_preset
    from torchrl_core.transforms import GoalPrototypeTransform, OutcomeEmbeddingTransform

    f_phi = encoder_preset("state", in_dim=18, embed_dim=D).build_encoder()
    z_goal = torch.nn.functional.normalize(torch.randn(D), dim=0)
    history = [("observation", "agent_pos"), ("observation", "z_t")]

    def make_env():
        return TransformedEnv(
            SerialEnv(1, lambda: make_metaworld_env("reach", obs=("state", "agent_pos"))),
            Compose(
                InitTracker(),
                OutcomeEmbeddingTransform(f_phi, in_keys=["state"]),
                GoalPrototypeTransform(z_goal),
                UnsqueezeTransform(-2, in_keys=["agent_pos", "z_t"], out_keys=["ap1", "zt1"]),
                CatFrames(N=TO, dim=-2, in_keys=["ap1", "zt1"], out_keys=history),
            ),
        )

    policy, _ = make_policy("mp1")
    n_exec = 4  # execute actions T_o - 1 .. T_o + 2 of each chunk, then replan
    execute = TensorDictModule(
        lambda c: c[..., TO - 1 : TO - 1 + n_exec, :], in_keys=["action_chunk"], out_keys=["exec"]
    )
    actor = MultiStepActorWrapper(
        TensorDictSequential(policy, execute),
        n_steps=n_exec,
        chunk_keys=["exec"],
        action_keys=["action"],
    )
    env = make_env()
    check_env_specs(env)
    with set_exploration_type(ExplorationType.RANDOM):
        td = env.rollout(10, actor)
    assert td["action"].shape == (1, 10, 4)
    assert td["observation", "agent_pos"].shape == (1, 10, TO, 9)
    assert torch.equal(td["z_goal"][0, 0], z_goal)
    env.close()
    collector = Collector(make_env, actor, frames_per_batch=8, total_frames=16)
    frames = sum(batch.numel() for batch in collector)
    collector.shutdown()
    assert frames == 16
