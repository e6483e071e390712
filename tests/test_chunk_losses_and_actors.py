"""Stage-III action-chunk policies: DiffusionChunkLoss / MeanFlowLoss and their actors."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_core.modules import DiffusionChunkActor, MeanFlowChunkActor
from torchrl_core.objectives import DiffusionChunkLoss, DiffusionScheduleConfig, MeanFlowLoss

H, A, C = 4, 2, 4


class TinyNet(nn.Module):
    """Flattens the chunk; timestep [N] (diffusion, scaled by t_scale) or [N, 2] = (r, t)."""

    def __init__(self, h: int, a: int, c: int, hidden: int = 128, t_scale: float = 1.0) -> None:
        super().__init__()
        self.t_scale = t_scale
        self.register_buffer("freqs", torch.arange(1, 5).float() * torch.pi)
        self.mlp = nn.Sequential(
            nn.Linear(h * a + 2 * 8 + c, hidden),
            nn.SiLU(),
            nn.Linear(hidden, hidden),
            nn.SiLU(),
            nn.Linear(hidden, h * a),
        )

    def forward(self, sample, timestep, global_cond):
        t = timestep.to(sample.dtype).reshape(sample.shape[0], -1) / self.t_scale
        if t.shape[1] == 1:
            t = torch.cat([t, t], dim=1)
        ang = t.unsqueeze(-1) * self.freqs.to(sample.dtype)
        emb = torch.cat([ang.sin(), ang.cos()], dim=-1).flatten(1)
        return self.mlp(torch.cat([sample.flatten(1), emb, global_cond], dim=-1)).view_as(sample)


@pytest.fixture(autouse=True)
def _one_thread():
    # Tiny nets: intra-op threading only adds contention on small CI machines.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _batch(n: int = 6, *, pad: bool = False, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            "condition": torch.randn(n, C, generator=g),
            "action_chunk": torch.rand(n, H, A, generator=g) * 2 - 1,
        },
        batch_size=[n],
    )
    if pad:
        is_pad = torch.zeros(n, H, dtype=torch.bool)
        is_pad[0, -2:] = True
        is_pad[1, -1:] = True
        is_pad[2, :1] = True  # a leading pad too
        td["action_is_pad"] = is_pad
    return td


def _diffusion_loss(**kw) -> DiffusionChunkLoss:
    return DiffusionChunkLoss(TinyNet(H, A, C, t_scale=100.0), H, A, **kw)


def _meanflow_loss(**kw) -> MeanFlowLoss:
    return MeanFlowLoss(TinyNet(H, A, C), H, A, **kw)


# ----------------------------------------------------------------------------- keys and shapes


@pytest.mark.parametrize("make", [_diffusion_loss, _meanflow_loss])
def test_loss_keys_and_shapes(make):
    torch.manual_seed(0)
    loss = make()
    assert loss.in_keys == ["action_chunk", "condition", "action_is_pad"]
    out = loss(_batch(pad=True))
    name = "loss_diffusion" if isinstance(loss, DiffusionChunkLoss) else "loss_meanflow"
    assert name in out.keys() and out[name].shape == ()
    out[name].backward()
    assert all(p.grad is not None for p in loss.net.parameters())

    loss.set_keys(action=("vla", "chunk"), condition="cond", pad_mask="pad")
    assert loss.in_keys == [("vla", "chunk"), "cond", "pad"]
    td = _batch()
    td2 = TensorDict({"vla": {"chunk": td["action_chunk"]}, "cond": td["condition"]}, [6])
    assert torch.isfinite(loss(td2)[name])


@pytest.mark.parametrize("make", [_diffusion_loss, _meanflow_loss])
def test_loss_batch_dims_and_reduction(make):
    torch.manual_seed(0)
    td = _batch(6).reshape(2, 3)
    out = make(reduction="none")(td)
    name = [k for k in out.keys() if k.startswith("loss_")][0]
    assert out[name].shape == (2, 3)
    assert make(reduction="sum")(td)[name].shape == ()


def test_actor_contract_and_shapes():
    for actor in (
        DiffusionChunkActor(TinyNet(H, A, C, t_scale=100.0), H, A),
        MeanFlowChunkActor(TinyNet(H, A, C), H, A),
        MeanFlowChunkActor(TinyNet(H, A, C), H, A, num_steps=3),
    ):
        assert isinstance(actor, TensorDictModuleBase)
        assert actor.in_keys == ["condition"] and actor.out_keys == ["action_chunk"]
        out = actor(TensorDict({"condition": torch.randn(2, 3, C)}, [2, 3]))
        assert out["action_chunk"].shape == (2, 3, H, A)
        single = actor(TensorDict({"condition": torch.randn(C)}, []))
        assert single["action_chunk"].shape == (H, A)
        assert not out["action_chunk"].requires_grad  # sampled under no_grad by default

    custom = MeanFlowChunkActor(
        TinyNet(H, A, C), H, A, in_keys=[("obs", "cond")], out_keys=[("vla", "chunk")]
    )
    out = custom(TensorDict({"obs": {"cond": torch.randn(5, C)}}, [5]))
    assert out["vla", "chunk"].shape == (5, H, A)


def test_actor_from_loss_shares_net_and_schedule():
    loss = _diffusion_loss(prediction_type="epsilon")
    actor = DiffusionChunkActor.from_loss(loss, num_inference_steps=5)
    assert actor.net is loss.net and actor.schedule == loss.schedule
    assert actor.noise_scheduler.config.prediction_type == "epsilon"
    assert len(actor.noise_scheduler.timesteps) == 5
    assert loss.noise_scheduler.config.beta_schedule == "squaredcos_cap_v2"
    assert actor.noise_scheduler.config.clip_sample
    assert actor(TensorDict({"condition": torch.randn(3, C)}, [3]))["action_chunk"].shape == (
        3,
        H,
        A,
    )
    mf = MeanFlowChunkActor.from_loss(_meanflow_loss())
    assert (mf.horizon, mf.action_dim) == (H, A)


def test_epsilon_prediction_regresses_the_noise():
    """With prediction_type="epsilon" an oracle returning the noise has zero loss."""
    schedule = DiffusionScheduleConfig(prediction_type="epsilon")
    holder = {}

    class Oracle(nn.Module):
        def forward(self, sample, timestep, global_cond):
            return holder["noise"]

    loss = DiffusionChunkLoss(Oracle(), H, A, schedule=schedule)
    td = _batch()
    torch.manual_seed(3)
    holder["noise"] = torch.randn(6, H, A)
    torch.manual_seed(3)
    assert loss(td)["loss_diffusion"].item() == pytest.approx(0.0, abs=1e-12)


# ----------------------------------------------------------------------------- MeanFlow target


def _f64_setup(seed: int = 0):
    torch.manual_seed(seed)
    loss = MeanFlowLoss(TinyNet(H, A, C, hidden=32).double(), H, A)
    n = 5
    x = torch.rand(n, H, A, dtype=torch.float64) * 2 - 1
    eps = torch.randn(n, H, A, dtype=torch.float64)
    t = torch.tensor([0.9, 0.7, 0.5, 0.35, 0.8], dtype=torch.float64)
    r = torch.tensor([0.1, 0.2, 0.5, 0.0, 0.3], dtype=torch.float64)
    cond = torch.randn(n, C, dtype=torch.float64)
    return loss, x, eps, r, t, cond


@pytest.mark.parametrize("jvp", ["func", "autograd"])
def test_meanflow_jvp_target_matches_finite_difference(jvp):
    loss, x, eps, r, t, cond = _f64_setup()
    loss.jvp = jvp
    u, u_tgt = loss.meanflow_target(x, eps, r, t, cond)
    assert not u_tgt.requires_grad and u.requires_grad

    def u_of(tt):  # u(z_t(tt), r, tt): the total derivative in t along the path
        z = (1 - tt).view(-1, 1, 1) * x + tt.view(-1, 1, 1) * eps
        return loss.net(z, torch.stack([r, tt], -1), cond)

    h = 1e-5
    with torch.no_grad():
        dudt_fd = (u_of(t + h) - u_of(t - h)) / (2 * h)
        expected = (eps - x) - (t - r).view(-1, 1, 1) * dudt_fd
        torch.testing.assert_close(u, u_of(t), rtol=0, atol=1e-12)
    torch.testing.assert_close(u_tgt, expected, rtol=0, atol=1e-4)
    # a meaningful check: the (t - r) term is not negligible here
    assert (u_tgt - (eps - x)).abs().max() > 1e-2


def test_meanflow_target_reduces_to_flow_matching_when_r_equals_t():
    loss, x, eps, _, t, cond = _f64_setup()
    _, u_tgt = loss.meanflow_target(x, eps, t.clone(), t, cond)
    torch.testing.assert_close(u_tgt, eps - x, rtol=0, atol=1e-12)


def test_meanflow_time_sampling():
    torch.manual_seed(0)
    for dist in ("logit_normal", "uniform"):
        loss = _meanflow_loss(time_distribution=dist, flow_ratio=0.75)
        r, t = loss.sample_times(20000)
        assert ((0 <= r) & (r <= t) & (t <= 1)).all()
        assert (r == t).float().mean().item() == pytest.approx(0.75, abs=0.02)
    r, t = _meanflow_loss(flow_ratio=0.0).sample_times(1000)
    assert (r < t).all()


def test_meanflow_gradient_reaches_the_condition():
    """The condition (e.g. from a jointly trained encoder) gets gradients through the JVP."""
    torch.manual_seed(0)
    td = _batch()
    cond = td["condition"].clone().requires_grad_(True)
    td["condition"] = cond
    _meanflow_loss()(td)["loss_meanflow"].backward()
    assert cond.grad is not None and cond.grad.abs().sum() > 0


def test_meanflow_adaptive_weight():
    """p = 0 is the plain mean squared error; p = 1 gives sg(w) * d2 = d2 / (d2 + c) per row."""
    td = _batch()
    plain = _meanflow_loss(adaptive_p=0.0, reduction="none")
    torch.manual_seed(1)
    rows = plain(td)["loss_meanflow"]
    weighted = _meanflow_loss(adaptive_p=1.0, adaptive_c=1e-3, reduction="none")
    weighted.net.load_state_dict(plain.net.state_dict())
    torch.manual_seed(1)
    rows_w = weighted(td)["loss_meanflow"]
    torch.testing.assert_close(rows_w, rows / (rows.detach() + 1e-3))


# ----------------------------------------------------------------------------- pad mask


@pytest.mark.parametrize("make", [_diffusion_loss, _meanflow_loss])
def test_pad_mask_excludes_padded_steps(make):
    torch.manual_seed(0)
    loss = make()
    name = "loss_diffusion" if isinstance(loss, DiffusionChunkLoss) else "loss_meanflow"
    td = _batch(pad=True)
    changed = td.clone()
    junk = torch.full_like(changed["action_chunk"], 50.0)
    changed["action_chunk"] = torch.where(
        changed["action_is_pad"].unsqueeze(-1), junk, changed["action_chunk"]
    )
    torch.manual_seed(5)
    ref = loss(td)[name]
    torch.manual_seed(5)
    same = loss(changed)[name]
    torch.testing.assert_close(same, ref, rtol=0, atol=0)
    # without the mask the padded junk does matter
    del changed["action_is_pad"]
    # (meanflow_mse: the adaptively weighted MeanFlow loss saturates near 1 for large errors)
    metric = "loss_diffusion" if name == "loss_diffusion" else "meanflow_mse"
    torch.manual_seed(5)
    ref_metric = loss(td)[metric]
    torch.manual_seed(5)
    assert loss(changed)[metric] > 10 * ref_metric
    # an all-padded batch gives a finite (zero-weight) loss
    allpad = td.clone()
    allpad["action_is_pad"] = torch.ones(6, H, dtype=torch.bool)
    assert torch.isfinite(loss(allpad)[name])


# ----------------------------------------------------------------------------- exploration


@pytest.mark.parametrize("actor_cls,net", [(DiffusionChunkActor, 100.0), (MeanFlowChunkActor, 1.0)])
def test_exploration_type(actor_cls, net):
    torch.manual_seed(0)
    actor = actor_cls(TinyNet(H, A, C, t_scale=net), H, A)
    td = TensorDict({"condition": torch.randn(3, C)}, [3])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a1 = actor(td.clone())["action_chunk"]
        a2 = actor(td.clone())["action_chunk"]
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    with set_exploration_type(ExplorationType.RANDOM):
        r1 = actor(td.clone())["action_chunk"]
        r2 = actor(td.clone())["action_chunk"]
    assert not torch.allclose(r1, r2)
    assert not torch.allclose(r1, a1)
    # a seeded generator makes random sampling reproducible
    actor.generator = torch.Generator().manual_seed(7)
    with set_exploration_type(ExplorationType.RANDOM):
        g1 = actor(td.clone())["action_chunk"]
    actor.generator = torch.Generator().manual_seed(7)
    with set_exploration_type(ExplorationType.RANDOM):
        g2 = actor(td.clone())["action_chunk"]
    torch.testing.assert_close(g1, g2, rtol=0, atol=0)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("make", [_diffusion_loss, _meanflow_loss])
def test_loss_bad_input(make):
    loss = make()
    td = _batch()
    with pytest.raises(ValueError, match="horizon=4, action_dim=2"):
        loss(TensorDict({"condition": td["condition"], "action_chunk": torch.zeros(6, 5, 2)}, [6]))
    with pytest.raises(ValueError, match="expected"):
        loss(TensorDict({"condition": td["condition"][:5], "action_chunk": td["action_chunk"]}, []))
    with pytest.raises(KeyError, match="condition"):
        loss(TensorDict({"action_chunk": td["action_chunk"]}, [6]))
    with pytest.raises(KeyError, match="action_chunk"):
        loss(TensorDict({"condition": td["condition"]}, [6]))
    bad_mask = td.clone()
    bad_mask["action_is_pad"] = torch.zeros(6, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="pad mask"):
        loss(bad_mask)


def test_bad_config_and_actor_input():
    with pytest.raises(ValueError, match="prediction_type"):
        _diffusion_loss(prediction_type="v")
    with pytest.raises(ValueError, match="num_inference_steps"):
        DiffusionChunkActor(TinyNet(H, A, C), H, A, num_inference_steps=0)
    with pytest.raises(ValueError, match="flow_ratio"):
        _meanflow_loss(flow_ratio=1.5)
    with pytest.raises(ValueError, match="jvp"):
        _meanflow_loss(jvp="fd")
    actor = MeanFlowChunkActor(TinyNet(H, A, C), H, A)
    with pytest.raises(KeyError, match="no condition entry 'condition'"):
        actor(TensorDict({"observation": torch.randn(2, C)}, [2]))
    wrong = MeanFlowChunkActor(TinyNet(H, A, C), H + 1, A)  # net built for another horizon
    with pytest.raises(RuntimeError):
        wrong(TensorDict({"condition": torch.randn(2, C)}, [2]))


# ----------------------------------------------------------------------------- overfitting


def _overfit_data():
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(8, C, generator=g)
    chunk = torch.rand(8, H, A, generator=g) * 1.6 - 0.8
    train = TensorDict(
        {"condition": cond.repeat(8, 1), "action_chunk": chunk.repeat(8, 1, 1)}, [64]
    )
    return cond, chunk, train


def _train(loss, train, steps, lr, *, decay=False):
    opt = torch.optim.Adam(loss.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1 - i / steps if decay else 1.0)
    name = loss.out_keys[0]
    for _ in range(steps):
        value = loss(train)[name]
        opt.zero_grad()
        value.backward()
        opt.step()
        sched.step()


def _sample_errors(actor, cond, chunk):
    query = TensorDict({"condition": cond}, [8])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = (actor(query.clone())["action_chunk"] - chunk).abs().mean().item()
    with set_exploration_type(ExplorationType.RANDOM):
        rnd = max(
            (actor(query.clone())["action_chunk"] - chunk).abs().mean().item() for _ in range(3)
        )
    return det, rnd


def test_ddim_actor_overfits_tiny_dataset():
    torch.manual_seed(0)
    cond, chunk, train = _overfit_data()
    baseline = (chunk - chunk.mean(0)).abs().mean().item()  # ~0.4: ignoring the condition
    loss = _diffusion_loss()
    _train(loss, train, steps=400, lr=2e-3)
    actor = DiffusionChunkActor.from_loss(loss, generator=torch.Generator().manual_seed(1))
    det, rnd = _sample_errors(actor, cond, chunk)
    assert baseline > 0.3
    assert det < 0.05 and rnd < 0.05, (det, rnd)


def test_meanflow_actor_overfits_tiny_dataset_in_one_step():
    torch.manual_seed(0)
    cond, chunk, train = _overfit_data()
    baseline = (chunk - chunk.mean(0)).abs().mean().item()  # ~0.4: ignoring the condition
    # More r != t pairs than the paper's default (the one-step map u(eps, 0, 1) is what is
    # sampled) and MP1's p = 0.5. Over seeds 0-3 this reaches MAE ~0.08 (zero latent) and
    # <= 0.135 (worst of 3 random latents); one-step sampling is less exact than 10 DDIM steps.
    loss = _meanflow_loss(flow_ratio=0.25, adaptive_p=0.5)
    _train(loss, train, steps=1200, lr=3e-3, decay=True)
    actor = MeanFlowChunkActor.from_loss(loss, generator=torch.Generator().manual_seed(1))
    det, rnd = _sample_errors(actor, cond, chunk)
    assert det < 0.15 and rnd < 0.2, (det, rnd)
    assert rnd < baseline / 2


# ----------------------------------------------------------------------------- rollout


@pytest.mark.parametrize("kind", ["diffusion", "meanflow"])
def test_actor_runs_in_a_receding_horizon_rollout(kind):
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.envs import GymEnv, InitTracker, SerialEnv, TransformedEnv
    from torchrl.modules import MultiStepActorWrapper

    torch.manual_seed(0)
    if kind == "diffusion":
        actor = DiffusionChunkActor(TinyNet(H, 1, 8, t_scale=100.0), H, 1)
    else:
        actor = MeanFlowChunkActor(TinyNet(H, 1, 8), H, 1)
    policy = TensorDictSequential(
        TensorDictModule(nn.Linear(3, 8), ["observation"], ["condition"]), actor
    )
    policy = MultiStepActorWrapper(
        policy, n_steps=H, chunk_keys=["action_chunk"], action_keys=["action"], replan_interval=2
    )
    env = TransformedEnv(SerialEnv(2, lambda: GymEnv("Pendulum-v1")), InitTracker())
    try:
        with torch.no_grad():
            td = env.rollout(6, policy, break_when_any_done=False)
    finally:
        env.close()
    assert td["action"].shape == (2, 6, 1)
    assert td["action_chunk"].shape == (2, 6, H, 1)


# ----------------------------------------------------------------------------- dispersive term


def test_dispersive_loss_values():
    from torchrl_core.objectives.meanflow import dispersive_loss

    assert float(dispersive_loss(torch.ones(5, 3))) == pytest.approx(0.0, abs=1e-6)
    h = torch.tensor([[0.0], [1.0]])
    # log((2 * exp(0) + 2 * exp(-1 / 0.5)) / 4)
    expected = torch.log((2 + 2 * torch.exp(torch.tensor(-2.0))) / 4)
    assert float(dispersive_loss(h, 0.5)) == pytest.approx(float(expected), rel=1e-5)


@pytest.mark.parametrize("jvp", ["func", "autograd"])
def test_meanflow_dispersive_term_reads_the_unet_features(jvp):
    from torchrl_core.modules import ConditionalUnet1D

    torch.manual_seed(0)
    net = ConditionalUnet1D(A, C, down_dims=(16, 32), num_time_inputs=2)
    plain = MeanFlowLoss(net, H, A, jvp=jvp)
    disp = MeanFlowLoss(net, H, A, jvp=jvp, dispersive_weight=0.5)
    td = _batch()
    torch.manual_seed(1)
    a = plain(td)
    torch.manual_seed(1)
    b = disp(td)
    # same MeanFlow term (the hook changes nothing), plus a finite dispersive term
    assert torch.allclose(a["loss_meanflow"], b["loss_meanflow"], atol=1e-6)
    assert torch.isfinite(b["loss_dispersive"]) and b["loss_dispersive"] <= 0
    b["loss_dispersive"].backward()
    grads = [p.grad for p in net.down.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)
    with pytest.raises(ValueError, match="not a submodule"):
        MeanFlowLoss(net, H, A, dispersive_weight=0.5, dispersive_layer="nope")
