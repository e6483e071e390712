"""Tests of the Stage-III policy building blocks: UNet, observation encoder, goal conditioning,
normalisers."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_core.modules import (
    GOAL_VARIANTS,
    UNET_PRESETS,
    ChunkObservationEncoder,
    ConditionalUnet1D,
    GoalConditioning,
    ObsActionNormalizer,
    RangeNormalizer,
)
from torchrl_core.modules.unet1d import _SameConv1d

SMALL = (16, 32, 64)


def _unet(num_time_inputs: int = 1, cond: int = 12, **kwargs) -> ConditionalUnet1D:
    kwargs.setdefault("down_dims", SMALL)
    kwargs.setdefault("time_embed_dim", 16)
    return ConditionalUnet1D(4, cond, num_time_inputs=num_time_inputs, **kwargs)


def _times(k: int, batch: int) -> torch.Tensor:
    return torch.rand(batch) * 100 if k == 1 else torch.rand(batch, k)


# ---------------------------------------------------------------- UNet


@pytest.mark.parametrize("horizon", [1, 3, 4, 5, 8, 16])
@pytest.mark.parametrize("k", [1, 2])
def test_unet_shapes(horizon: int, k: int) -> None:
    torch.manual_seed(0)
    net = _unet(k)
    out = net(torch.randn(3, horizon, 4), _times(k, 3), torch.randn(3, 12))
    assert out.shape == (3, horizon, 4)
    assert torch.isfinite(out).all()


def test_unet_presets_and_default() -> None:
    assert UNET_PRESETS == {"cpu": (64, 128, 256), "paper": (512, 1024, 2048)}
    net = ConditionalUnet1D(4, 8)
    assert net.down_dims == UNET_PRESETS["cpu"]
    assert net(torch.randn(2, 16, 4), torch.tensor([1, 2]), torch.randn(2, 8)).shape == (2, 16, 4)


@pytest.mark.parametrize("k", [1, 2])
def test_unet_gradients_reach_all_params(k: int) -> None:
    torch.manual_seed(0)
    net = _unet(k)
    net(torch.randn(4, 8, 4), _times(k, 4), torch.randn(4, 12)).square().mean().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing


def test_unet_condition_and_time_change_output() -> None:
    torch.manual_seed(0)
    net = _unet(2)
    x, t, c = torch.randn(2, 8, 4), torch.rand(2, 2), torch.randn(2, 12)
    base = net(x, t, c)
    assert not torch.allclose(base, net(x, t, torch.randn(2, 12)))
    assert not torch.allclose(base, net(x, t[:, [1, 0]], c))  # r and t are not symmetric
    assert not torch.allclose(base, net(x, torch.rand(2, 2), c))


def test_unet_int_and_float_timesteps() -> None:
    torch.manual_seed(0)
    net = _unet(1)
    x, c = torch.randn(2, 4, 4), torch.randn(2, 12)
    ints = torch.tensor([5, 17])
    torch.testing.assert_close(net(x, ints, c), net(x, ints.float(), c))
    torch.testing.assert_close(net(x, 5, c), net(x, torch.tensor([5.0, 5.0]), c))
    torch.testing.assert_close(net(x, ints[:, None], c), net(x, ints, c))


def test_unet_bad_inputs() -> None:
    net = _unet(2)
    with pytest.raises(ValueError, match=r"\[B, 2\]"):
        net(torch.randn(2, 4, 4), torch.rand(2), torch.randn(2, 12))
    with pytest.raises(ValueError, match="global_cond"):
        net(torch.randn(2, 4, 4), torch.rand(2, 2), torch.randn(2, 11))
    with pytest.raises(ValueError, match="sample"):
        net(torch.randn(2, 4, 3), torch.rand(2, 2), torch.randn(2, 12))
    with pytest.raises(ValueError, match="n_groups"):
        ConditionalUnet1D(4, 8, down_dims=(12, 24))


def test_unet_without_global_cond() -> None:
    net = _unet(1, cond=0)
    assert net(torch.randn(2, 8, 4), torch.tensor([1, 2])).shape == (2, 8, 4)


def test_unet_overfits_fixed_chunk() -> None:
    torch.manual_seed(0)
    net = ConditionalUnet1D(4, 8, down_dims=(16, 32), time_embed_dim=16)
    x, t, c = torch.randn(2, 16, 4), torch.randint(0, 100, (2,)), torch.randn(2, 8)
    target = torch.linspace(-1, 1, 16 * 4).reshape(1, 16, 4).expand(2, -1, -1)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):  # the loss typically falls ~1000x within 50 steps
        loss = (net(x, t, c) - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 10


# ---------------------------------------------------------------- observation encoder


def test_encoder_point_cloud_and_agent_pos() -> None:
    enc = ChunkObservationEncoder(pc_hidden=(16, 32), pc_out=8, agent_hidden=8, n_obs_steps=2)
    assert enc.out_dim == 2 * (8 + 8)
    obs = {"point_cloud": torch.randn(5, 2, 32, 6), "agent_pos": torch.randn(5, 2, 9)}
    out = enc(obs)
    assert out.shape == (5, enc.out_dim)
    # xyz only: extra channels are ignored; steps are flattened in order
    obs_rgb = dict(
        obs,
        point_cloud=torch.cat([obs["point_cloud"][..., :3], obs["point_cloud"][..., 3:] * 0], -1),
    )
    torch.testing.assert_close(enc(obs_rgb), out)
    first_only = dict(obs, agent_pos=obs["agent_pos"].clone())
    first_only["agent_pos"][:, 1] += 1.0
    changed = enc(first_only) != out
    assert not changed[:, :16].any() and changed[:, 16:].any()
    td = TensorDict(obs, batch_size=[5])
    torch.testing.assert_close(enc(td), out)


def test_encoder_dp3_sizes() -> None:
    enc = ChunkObservationEncoder()
    assert enc.out_dim == 256  # 2 obs steps x (64 PointNet + 64 agent_pos)
    obs = {"point_cloud": torch.randn(2, 2, 16, 3), "agent_pos": torch.randn(2, 2, 9)}
    assert enc(obs).shape == (2, 256)


def test_encoder_state_only() -> None:
    enc = ChunkObservationEncoder(
        point_cloud_key=None,
        agent_pos_key=None,
        state_key="obs",
        state_dim=7,
        state_out=16,
        state_hidden=(32,),
        n_obs_steps=3,
    )
    assert enc.out_dim == 48
    assert enc({"obs": torch.randn(4, 3, 7)}).shape == (4, 48)


def test_encoder_errors() -> None:
    enc = ChunkObservationEncoder(pc_hidden=(16,), pc_out=8, agent_hidden=8)
    with pytest.raises(ValueError, match="n_obs_steps=2"):
        enc({"point_cloud": torch.randn(2, 3, 16, 3), "agent_pos": torch.randn(2, 3, 9)})
    with pytest.raises(ValueError, match="'agent_pos' is missing"):
        enc({"point_cloud": torch.randn(2, 2, 16, 3)})
    with pytest.raises(ValueError, match="9 features"):
        enc({"point_cloud": torch.randn(2, 2, 16, 3), "agent_pos": torch.randn(2, 2, 4)})
    with pytest.raises(ValueError, match="at least one"):
        ChunkObservationEncoder(point_cloud_key=None, agent_pos_key=None)
    with pytest.raises(ValueError, match="state_dim"):
        ChunkObservationEncoder(state_key="obs")


# ---------------------------------------------------------------- goal conditioning


@pytest.mark.parametrize(
    "variant,out_dim",
    [("core", 20 + 16), ("none", 20), ("no_z_t", 28), ("no_z_goal", 28), ("gated_delta", 44)],
)
def test_goal_variant_out_dims(variant: str, out_dim: int) -> None:
    cond = GoalConditioning(20, 8, variant=variant)
    assert cond.out_dim == out_dim
    out = cond(torch.randn(3, 20), torch.randn(3, 8), torch.randn(3, 8))
    assert out.shape == (3, out_dim)


def test_goal_variants_tuple() -> None:
    assert set(GOAL_VARIANTS) == {"core", "none", "no_z_t", "no_z_goal", "gated_delta"}
    with pytest.raises(ValueError, match="unknown goal variant"):
        GoalConditioning(4, 4, variant="random")  # type: ignore[arg-type]


def test_goal_none_ignores_goal_core_uses_it() -> None:
    obs, z_t = torch.randn(3, 20), torch.randn(3, 8)
    g1, g2 = torch.randn(3, 8), torch.randn(3, 8)
    none = GoalConditioning(20, 8, variant="none")
    torch.testing.assert_close(none(obs, z_t, g1), none(obs, z_t, g2))
    torch.testing.assert_close(none(obs), obs)
    core = GoalConditioning(20, 8, variant="core")
    assert not torch.allclose(core(obs, z_t, g1), core(obs, z_t, g2))
    torch.testing.assert_close(core(obs, z_t, g1), torch.cat([obs, z_t, g1], -1))
    no_z_t = GoalConditioning(20, 8, variant="no_z_t")
    torch.testing.assert_close(no_z_t(obs, None, g1), torch.cat([obs, g1], -1))
    no_z_goal = GoalConditioning(20, 8, variant="no_z_goal")
    torch.testing.assert_close(no_z_goal(obs, z_t, None), torch.cat([obs, z_t], -1))


def test_gated_delta_starts_at_core() -> None:
    obs, z_t, g = torch.randn(3, 20), torch.randn(3, 8), torch.randn(3, 8)
    gated = GoalConditioning(20, 8, variant="gated_delta")
    core = GoalConditioning(20, 8, variant="core")
    out = gated(obs, z_t, g)
    torch.testing.assert_close(out, torch.cat([core(obs, z_t, g), torch.zeros(3, 8)], -1))
    out.sum().backward()
    assert gated.gate.grad is not None and gated.gate.grad.abs() > 0
    with torch.no_grad():
        gated.gate.fill_(0.5)
    torch.testing.assert_close(gated(obs, z_t, g)[:, 36:], 0.5 * (g - z_t))


def test_goal_text_dim_and_errors() -> None:
    text = GoalConditioning(10, 384, variant="no_z_t")
    assert text(torch.randn(2, 10), None, torch.randn(2, 384)).shape == (2, 394)
    core = GoalConditioning(10, 8)
    with pytest.raises(ValueError, match=r"variant='core'.*needs z_t and z_goal.*z_goal is None"):
        core(torch.randn(2, 10), torch.randn(2, 8), None)
    with pytest.raises(ValueError, match=r"z_t must have shape \[2, 8\]"):
        core(torch.randn(2, 10), torch.randn(2, 7), torch.randn(2, 8))
    with pytest.raises(ValueError, match="obs_feature"):
        core(torch.randn(2, 11), torch.randn(2, 8), torch.randn(2, 8))
    with pytest.raises(ValueError, match="no_z_goal.*needs z_t"):
        GoalConditioning(10, 8, variant="no_z_goal")(torch.randn(2, 10), None, torch.randn(2, 8))
    assert GoalConditioning(10, 8, variant="no_z_t").needs == {
        "z_t": False,
        "z_goal": True,
        "task_id": False,
    }


# ---------------------------------------------------------------- normalisation


def test_range_normalizer_round_trip_and_range() -> None:
    torch.manual_seed(0)
    data = torch.randn(200, 5) * torch.tensor([1.0, 10.0, 0.1, 3.0, 50.0]) + 4.0
    norm = RangeNormalizer().fit(data)
    out = norm.normalize(data)
    torch.testing.assert_close(out.amin(0), -torch.ones(5), atol=1e-6, rtol=0)
    torch.testing.assert_close(out.amax(0), torch.ones(5), atol=1e-6, rtol=0)
    for shape in [(5,), (7, 5), (2, 3, 4, 5)]:
        x = torch.randn(shape) * 3
        assert (norm.unnormalize(norm.normalize(x)) - x).abs().max() < 1e-6 * max(1, x.abs().max())
        torch.testing.assert_close(norm.normalize(norm.unnormalize(x)), x, atol=1e-5, rtol=0)


def test_range_normalizer_leading_dims_fit() -> None:
    data = torch.rand(10, 4, 3)
    a, b = RangeNormalizer().fit(data), RangeNormalizer(3).fit(data.reshape(-1, 3))
    torch.testing.assert_close(a.scale, b.scale)
    torch.testing.assert_close(a.offset, b.offset)


def test_range_normalizer_constant_dims() -> None:
    data = torch.stack([torch.linspace(0, 1, 50), torch.full((50,), 3.0)], -1)
    data[:, 1] += torch.linspace(0, 5e-5, 50)  # range below 1e-4: constant
    norm = RangeNormalizer().fit(data)
    assert norm.scale[1] == 1.0
    assert norm.normalize(data)[:, 1].abs().max() < 1e-4
    torch.testing.assert_close(norm.unnormalize(norm.normalize(data)), data)


def test_range_normalizer_state_dict_without_refit() -> None:
    norm = RangeNormalizer().fit(torch.rand(30, 4) * 7)
    sd = norm.state_dict()
    assert set(sd) == {"offset", "scale", "fitted"}
    fresh = RangeNormalizer()
    fresh.load_state_dict(sd)
    assert bool(fresh.fitted) and fresh.dim == 4
    x = torch.randn(6, 4)
    torch.testing.assert_close(fresh.normalize(x), norm.normalize(x))
    sized = RangeNormalizer(4)
    sized.load_state_dict(sd)
    torch.testing.assert_close(sized.unnormalize(x), norm.unnormalize(x))
    with pytest.raises(RuntimeError):
        RangeNormalizer(3).load_state_dict(sd)


def test_range_normalizer_errors() -> None:
    with pytest.raises(RuntimeError, match="not fitted"):
        RangeNormalizer(3).normalize(torch.randn(2, 3))
    with pytest.raises(RuntimeError, match="not fitted"):
        RangeNormalizer().unnormalize(torch.randn(2, 3))
    norm = RangeNormalizer().fit(torch.randn(10, 3))
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        norm.normalize(torch.randn(2, 4))
    with pytest.raises(ValueError, match="NaN"):
        RangeNormalizer().fit(torch.tensor([[float("nan")]]))


def test_obs_action_normalizer() -> None:
    torch.manual_seed(0)
    td = TensorDict(
        {
            "agent_pos": torch.randn(40, 2, 9) * 5,
            "action": torch.rand(40, 16, 4) * 2 - 0.5,
            "point_cloud": torch.randn(40, 2, 8, 3),
            ("next", "agent_pos"): torch.randn(40, 2, 9),
        },
        batch_size=[40],
    )
    norm = ObsActionNormalizer().fit(td, ["agent_pos", "action", ("next", "agent_pos")])
    assert norm.fitted_keys == ["agent_pos", "action", ("next", "agent_pos")]
    out = norm.normalize(td)
    assert out["action"].abs().max() <= 1 + 1e-6
    torch.testing.assert_close(out["point_cloud"], td["point_cloud"])  # not fitted: unchanged
    assert not torch.equal(td["agent_pos"], out["agent_pos"])  # input left untouched
    back = norm.unnormalize(out)
    for key in ["agent_pos", "action", ("next", "agent_pos")]:
        torch.testing.assert_close(back[key], td[key], atol=1e-5, rtol=0)
    torch.testing.assert_close(
        norm.unnormalize_action(out["action"]), td["action"], atol=1e-5, rtol=0
    )
    torch.testing.assert_close(norm.normalize_action(td["action"]), out["action"])
    fresh = ObsActionNormalizer()
    fresh.load_state_dict(norm.state_dict())
    assert fresh.fitted_keys == norm.fitted_keys
    torch.testing.assert_close(fresh.normalize(td)["agent_pos"], out["agent_pos"])
    with pytest.raises(KeyError, match="no normaliser"):
        fresh["point_cloud"]


@pytest.mark.parametrize("kernel_size", [1, 3, 5])
@pytest.mark.parametrize("length", [1, 2, 3, 4, 6])
def test_same_conv1d_matches_conv1d(kernel_size, length):
    # the UNet's matmul path for short CPU inputs is the same convolution as nn.Conv1d: values,
    # input/weight gradients and the forward-mode JVP that MeanFlow takes through the net
    torch.manual_seed(0)
    conv = _SameConv1d(6, 5, kernel_size)
    ref = torch.nn.Conv1d(6, 5, kernel_size, padding=kernel_size // 2)
    ref.load_state_dict(conv.state_dict())
    x = torch.randn(3, 6, length, requires_grad=True)
    out, expected = conv(x), ref(x)
    assert out.shape == expected.shape
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)
    grads = torch.autograd.grad(out.square().sum(), [x, conv.weight, conv.bias])
    ref_grads = torch.autograd.grad(expected.square().sum(), [x, ref.weight, ref.bias])
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r, atol=1e-4, rtol=1e-4)
    v = torch.randn_like(x)
    _, tangent = torch.func.jvp(conv, (x.detach(),), (v,))
    _, ref_tangent = torch.func.jvp(ref, (x.detach(),), (v,))
    torch.testing.assert_close(tangent, ref_tangent, atol=1e-5, rtol=1e-5)


def test_same_conv1d_refuses_even_kernel():
    with pytest.raises(ValueError, match="odd"):
        _SameConv1d(4, 4, 4)
