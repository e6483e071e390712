"""Tests of the CORE Stage-I losses (torchrl_core.objectives, paper Eq. 1-4)."""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from torchrl_core.objectives import (
    OutcomeRepresentationLoss,
    TerminalClassificationLoss,
    TerminalNCELoss,
    TimeToGoalLoss,
)

# ------------------------------------------------------------------------------------------------
# helpers


def unit(x: torch.Tensor) -> torch.Tensor:
    return F.normalize(x, dim=-1)


def nce_batch(h, p, n, task_id=None, key="point_cloud") -> TensorDict:
    b = h.shape[0]
    data = {"anchor": {key: h}, "positive": {key: p}, "negatives": {key: n}}
    data["task_id"] = torch.zeros(b, dtype=torch.long) if task_id is None else task_id
    return TensorDict(data, batch_size=[b])


def ell(u, v, negs, tau) -> float:
    """Paper Eq. 1 with Python floats: -log(exp(u.v/tau) / (exp(u.v/tau) + sum exp(u.z/tau)))."""

    def dot(a, b):
        return sum(x * y for x, y in zip(a.tolist(), b.tolist(), strict=True))

    num = math.exp(dot(u, v) / tau)
    return -math.log(num / (num + sum(math.exp(dot(u, z) / tau) for z in negs)))


def hand_nce(h, p, n, tau, task=None, symmetric=True) -> float:
    """Eq. 2 averaged over rows; with ``task`` the other tasks' rows join the negatives."""
    rows = []
    for i in range(h.shape[0]):
        negs_a, negs_p = list(n[i]), list(n[i])
        if task is not None:
            others = [j for j in range(h.shape[0]) if task[j] != task[i]]
            negs_a += [p[j] for j in others]
            negs_p += [h[j] for j in others]
        forward = ell(h[i], p[i], negs_a, tau)
        rows.append(0.5 * (forward + ell(p[i], h[i], negs_p, tau)) if symmetric else forward)
    return sum(rows) / len(rows)


def random_nce(b=4, m=3, d=5, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    h = unit(torch.randn(b, d, generator=g, dtype=dtype))
    p = unit(torch.randn(b, d, generator=g, dtype=dtype))
    n = unit(torch.randn(b, m, d, generator=g, dtype=dtype))
    return h, p, n


class CountingEncoder(nn.Module):
    """Wraps an encoder and counts its calls."""

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.calls = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.encoder(x)


class MLPEncoder(nn.Module):
    """Small trainable encoder [..., in_dim] -> unit vectors [..., dim]."""

    def __init__(self, in_dim: int = 6, dim: int = 8) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, 16), nn.Tanh(), nn.Linear(16, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return unit(self.net(x))


class PointEncoder(nn.Module):
    """Max-pooled per-point MLP: [..., N, 3] -> unit vectors [..., dim]."""

    def __init__(self, dim: int = 8) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return unit(self.net(x).amax(-2))


class Heads(nn.Module):
    """Stands in for OutcomeHeads: .time_to_goal (sigmoid) and .terminal_logit."""

    def __init__(self, dim: int = 8) -> None:
        super().__init__()
        self.ttg = nn.Linear(dim, 1)
        self.term = nn.Linear(dim, 1)

    def time_to_goal(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.ttg(z))

    def terminal_logit(self, z: torch.Tensor) -> torch.Tensor:
        return self.term(z)


def stage1_batch(b=6, m=4, in_dim=6, key="state", seed=0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "anchor": {key: torch.randn(b, in_dim, generator=g)},
            "positive": {key: torch.randn(b, in_dim, generator=g)},
            "negatives": {key: torch.randn(b, m, in_dim, generator=g)},
            "task_id": torch.tensor([0, 0, 1, 1, 2, 3])[:b],
            "step": {key: torch.randn(b, in_dim, generator=g)},
            "time_to_goal": torch.rand(b, 1, generator=g),
            "ttg_valid": torch.tensor([[True], [False], [True], [True], [False], [True]])[:b],
            "is_terminal": torch.tensor([[1.0], [0.0], [0.0], [1.0], [0.0], [0.0]])[:b],
        },
        batch_size=[b],
    )


def assert_all_grads(module: nn.Module) -> None:
    for name, param in module.named_parameters():
        assert param.grad is not None, f"no gradient reached {name}"
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, f"zero gradient at {name}"


# ------------------------------------------------------------------------------------------------
# TerminalNCELoss


@pytest.mark.parametrize("tau", [0.1, 0.5])
def test_nce_matches_hand_computation(tau):
    h, p, n = random_nce(b=3, m=2, d=4)
    out = TerminalNCELoss(nn.Identity(), temperature=tau)(nce_batch(h, p, n))
    assert abs(out["loss_nce"].item() - hand_nce(h, p, n, tau)) < 1e-6
    # metrics: positive / negative cosine similarities and top-1 retrieval, by hand
    assert abs(out["nce_pos_sim"].item() - (h * p).sum(-1).mean().item()) < 1e-6
    neg = torch.cat([torch.einsum("bd,bmd->bm", h, n), torch.einsum("bd,bmd->bm", p, n)])
    assert abs(out["nce_neg_sim"].item() - neg.mean().item()) < 1e-6
    pos = (h * p).sum(-1).repeat(2)
    assert out["nce_accuracy"].item() == pytest.approx((pos > neg.amax(-1)).double().mean().item())
    assert not out["nce_accuracy"].requires_grad and not out["nce_pos_sim"].requires_grad


def test_nce_hand_computation_fixed_vectors():
    # fully hand-made unit vectors in 2-D: anchor e1, positive at 60 degrees, negatives e2, -e1
    s = math.sqrt(3) / 2
    h = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    p = torch.tensor([[0.5, s]], dtype=torch.float64)
    n = torch.tensor([[[0.0, 1.0], [-1.0, 0.0]]], dtype=torch.float64)
    tau = 0.1
    fwd = -math.log(math.exp(5.0) / (math.exp(5.0) + math.exp(0.0) + math.exp(-10.0)))
    bwd = -math.log(math.exp(5.0) / (math.exp(5.0) + math.exp(s / tau) + math.exp(-5.0)))
    loss = TerminalNCELoss(nn.Identity(), temperature=tau)(nce_batch(h, p, n))["loss_nce"]
    assert abs(loss.item() - 0.5 * (fwd + bwd)) < 1e-6
    loss = TerminalNCELoss(nn.Identity(), temperature=tau, symmetric=False)(nce_batch(h, p, n))
    assert abs(loss["loss_nce"].item() - fwd) < 1e-6


def test_nce_symmetry():
    h, p, n = random_nce(b=5, m=3, seed=1)
    sym = TerminalNCELoss(nn.Identity())
    one_way = TerminalNCELoss(nn.Identity(), symmetric=False)
    a, b = sym(nce_batch(h, p, n))["loss_nce"], sym(nce_batch(p, h, n))["loss_nce"]
    assert torch.allclose(a, b, atol=1e-12)
    a, b = one_way(nce_batch(h, p, n))["loss_nce"], one_way(nce_batch(p, h, n))["loss_nce"]
    assert abs(a.item() - b.item()) > 1e-3
    assert (
        abs(one_way(nce_batch(h, p, n))["loss_nce"].item() - hand_nce(h, p, n, 0.1, None, False))
        < 1e-6
    )
    # in-batch negatives keep the symmetry too
    task = torch.tensor([0, 1, 1, 2, 0])
    ib = TerminalNCELoss(nn.Identity(), in_batch_negatives=True)
    a = ib(nce_batch(h, p, n, task))["loss_nce"]
    b = ib(nce_batch(p, h, n, task))["loss_nce"]
    assert torch.allclose(a, b, atol=1e-12)


def test_in_batch_negatives_mask_same_task():
    h, p, n = random_nce(b=4, m=2, seed=2)
    plain = TerminalNCELoss(nn.Identity())(nce_batch(h, p, n))["loss_nce"]
    ib = TerminalNCELoss(nn.Identity(), in_batch_negatives=True)
    # all rows of one task: every in-batch candidate is a positive of the query's task -> masked
    same = ib(nce_batch(h, p, n, torch.zeros(4, dtype=torch.long)))["loss_nce"]
    assert torch.allclose(same, plain, atol=1e-12)
    # all tasks different: every other row joins the negatives, which raises the loss
    diff_task = torch.arange(4)
    diff = ib(nce_batch(h, p, n, diff_task))["loss_nce"]
    assert diff.item() > plain.item() + 1e-3
    assert abs(diff.item() - hand_nce(h, p, n, 0.1, diff_task.tolist())) < 1e-6
    # mixed tasks: only the other task's rows are negatives
    mixed = torch.tensor([0, 0, 1, 1])
    out = ib(nce_batch(h, p, n, mixed))["loss_nce"]
    assert abs(out.item() - hand_nce(h, p, n, 0.1, mixed.tolist())) < 1e-6
    assert abs(out.item() - hand_nce(h, p, n, 0.1, [0, 1, 2, 3])) > 1e-3


def test_nce_gather_hook_gives_the_whole_batch_loss():
    """A process that holds half the batch and gathers the other half's rows computes the
    single-process loss: the hook a data-parallel run passes (``DistributedContext.all_gather``)."""
    h, p, n = random_nce(b=4, m=2, seed=4)
    task = torch.tensor([0, 1, 0, 1])
    whole = TerminalNCELoss(nn.Identity(), in_batch_negatives=True)(nce_batch(h, p, n, task))
    # the other process's rows, in the order the loss gathers: anchors, positives, negatives, ids
    others = iter([h[2:], p[2:], n[2:], task[2:]])
    half = TerminalNCELoss(
        nn.Identity(), in_batch_negatives=True, gather=lambda t: torch.cat([t, next(others)])
    )(nce_batch(h[:2], p[:2], n[:2], task[:2]))
    for key in ("loss_nce", "nce_accuracy", "nce_pos_sim", "nce_neg_sim"):
        assert torch.allclose(half[key], whole[key], atol=1e-6), key
    with pytest.raises(TypeError, match="gather must be a callable"):
        TerminalNCELoss(nn.Identity(), gather=3)


def test_reduction_size_counts_what_the_mean_runs_over():
    td = TensorDict(
        {"ttg_valid": torch.tensor([[True], [False], [True]]), "is_terminal": torch.zeros(3, 1)},
        batch_size=[3],
    )
    assert TimeToGoalLoss(nn.Identity(), nn.Identity()).reduction_size(td) == 2  # valid rows
    assert TerminalClassificationLoss(nn.Identity(), nn.Identity()).reduction_size(td) == 3
    assert TerminalNCELoss(nn.Identity()).reduction_size(td) == 3  # rows


def test_in_batch_negatives_without_explicit_negatives():
    h, p, n = random_nce(b=4, m=2, seed=3)
    td = nce_batch(h, p, n, torch.arange(4))
    del td["negatives"]
    out = TerminalNCELoss(nn.Identity(), in_batch_negatives=True)(td)["loss_nce"]
    assert abs(out.item() - hand_nce(h, p, torch.zeros(4, 0, 5), 0.1, [0, 1, 2, 3])) < 1e-6
    with pytest.raises(KeyError, match="negatives"):
        TerminalNCELoss(nn.Identity())(td)


def test_nce_separated_random_and_temperature():
    b, m = 4, 3
    eye = torch.eye(8, dtype=torch.float64)
    h = p = eye[:b]
    n = -eye[:b].unsqueeze(1).expand(b, m, 8)  # antipodal negatives
    loss = TerminalNCELoss(nn.Identity(), temperature=0.1)
    out = loss(nce_batch(h, p, n))
    assert out["loss_nce"].item() < 1e-6
    assert out["nce_accuracy"].item() == 1.0
    assert out["nce_pos_sim"].item() == pytest.approx(1.0)
    assert out["nce_neg_sim"].item() == pytest.approx(-1.0)
    # a lower temperature sharpens the separation -> lower loss
    n2 = unit(eye[:b].unsqueeze(1) + torch.randn(b, m, 8, dtype=torch.float64))
    losses = [
        TerminalNCELoss(nn.Identity(), temperature=t)(nce_batch(h, p, n2))["loss_nce"].item()
        for t in (0.05, 0.2, 1.0)
    ]
    assert losses[0] < losses[1] < losses[2]
    # random embeddings: retrieval is far from perfect
    hr, pr, nr = random_nce(b=64, m=16, d=8, seed=4)
    out = loss(nce_batch(hr, pr, nr))
    assert out["nce_accuracy"].item() < 0.5
    assert out["loss_nce"].item() > 1.0


def test_nce_normalizes_and_uses_leading_dims():
    h, p, n = random_nce(b=6, m=2, seed=5)
    loss = TerminalNCELoss(nn.Identity())
    ref = loss(nce_batch(h, p, n))["loss_nce"]
    scaled = loss(nce_batch(3 * h, 0.5 * p, 2 * n))["loss_nce"]  # normalize=True
    assert torch.allclose(ref, scaled, atol=1e-12)
    td = TensorDict(
        {
            "anchor": {"point_cloud": h.reshape(2, 3, -1)},
            "positive": {"point_cloud": p.reshape(2, 3, -1)},
            "negatives": {"point_cloud": n.reshape(2, 3, 2, -1)},
        },
        batch_size=[2, 3],
    )
    assert torch.allclose(loss(td)["loss_nce"], ref, atol=1e-12)
    per_row = TerminalNCELoss(nn.Identity(), reduction="none")(nce_batch(h, p, n))["loss_nce"]
    assert per_row.shape == (6,) and torch.allclose(per_row.mean(), ref)


@pytest.mark.parametrize("in_batch", [False, True])
def test_nce_gradients_reach_encoder(in_batch):
    torch.manual_seed(0)
    encoder = PointEncoder()
    loss = TerminalNCELoss(encoder, in_batch_negatives=in_batch)
    td = TensorDict(
        {
            "anchor": {"point_cloud": torch.randn(4, 10, 3)},
            "positive": {"point_cloud": torch.randn(4, 10, 3)},
            "negatives": {"point_cloud": torch.randn(4, 3, 10, 3)},
            "task_id": torch.tensor([0, 0, 1, 2]),
        },
        [4],
    )
    out = loss(td)
    out["loss_nce"].backward()
    assert_all_grads(encoder)
    assert set(out.keys()) == {"loss_nce", "nce_accuracy", "nce_pos_sim", "nce_neg_sim"}
    assert out.batch_size == torch.Size([])


def test_nce_precomputed_embeddings_used():
    h, p, n = random_nce(b=3, m=2, seed=6)
    enc = CountingEncoder(nn.Identity())
    loss = TerminalNCELoss(enc)
    td = nce_batch(h, p, n)
    ref = loss(td)["loss_nce"]
    assert enc.calls == 3
    # precomputed embeddings replace the observations (which are garbage here)
    garbage = torch.randn(3, 3, 5, dtype=torch.float64)
    td = nce_batch(garbage[0], garbage[1], garbage.reshape(3, 3, 5)[:, :2])
    td["anchor", "z"], td["positive", "z"], td["negatives", "z"] = h, p, n
    enc.calls = 0
    assert torch.allclose(loss(td)["loss_nce"], ref, atol=1e-12)
    assert enc.calls == 0
    del td["anchor", "z"]  # only the missing one is encoded
    loss(td)
    assert enc.calls == 1


def test_nce_set_keys_state_and_in_keys():
    h, p, n = random_nce(b=3, m=2, seed=7)
    loss = TerminalNCELoss(nn.Identity(), in_batch_negatives=True)
    assert loss.in_keys[0] == ("anchor", "point_cloud")
    loss.set_observation_key("state")
    assert loss.in_keys == [
        ("anchor", "state"),
        ("positive", "state"),
        ("negatives", "state"),
        "task_id",
    ]
    out = loss(nce_batch(h, p, n, torch.arange(3), key="state"))
    assert abs(out["loss_nce"].item() - hand_nce(h, p, n, 0.1, [0, 1, 2])) < 1e-6
    loss.set_keys(task_id=("meta", "task"))
    assert loss.in_keys[-1] == ("meta", "task")
    loss.set_keys(task_id=None)  # back to the default
    assert loss.tensor_keys.task_id == "task_id" and loss.in_keys[-1] == "task_id"
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(anchr="x")
    assert TerminalNCELoss.default_keys is TerminalNCELoss._AcceptedKeys


def test_nce_dispatch_and_select_out_keys():
    h, p, n = random_nce(b=3, m=2, seed=8)
    loss = TerminalNCELoss(nn.Identity())
    ref = loss(nce_batch(h, p, n))["loss_nce"]
    loss.set_observation_key("state")
    outs = loss(anchor_state=h, positive_state=p, negatives_state=n)
    assert len(outs) == 4 and torch.allclose(outs[0], ref)
    loss.select_out_keys("loss_nce")
    value = loss(anchor_state=h, positive_state=p, negatives_state=n)
    assert torch.allclose(value, ref)


def test_nce_bad_input():
    for tau in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="temperature"):
            TerminalNCELoss(nn.Identity(), temperature=tau)
    h, p, n = random_nce(b=3, m=2)
    td = nce_batch(h, p, n)
    del td["positive"]
    with pytest.raises(KeyError, match=r"\('positive', 'point_cloud'\).*set_keys\(positive="):
        TerminalNCELoss(nn.Identity())(td)
    td = nce_batch(h, p, n)
    del td["task_id"]
    with pytest.raises(KeyError, match="task_id"):
        TerminalNCELoss(nn.Identity(), in_batch_negatives=True)(td)
    with pytest.raises(ValueError, match="negatives"):
        TerminalNCELoss(nn.Identity())(nce_batch(h, p, n[:, :, :3]))


# ------------------------------------------------------------------------------------------------
# TimeToGoalLoss


def ttg_batch(seed=0, key="point_cloud", b=6):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "step": {key: torch.randn(b, 10, 3, generator=g)},
            "time_to_goal": torch.rand(b, 1, generator=g),
            "ttg_valid": torch.tensor([[True], [False], [True], [True], [False], [True]])[:b],
        },
        [b],
    )


def test_ttg_masking_and_value():
    torch.manual_seed(0)
    encoder, head = PointEncoder(), nn.Sequential(nn.Linear(8, 1), nn.Sigmoid())
    loss = TimeToGoalLoss(encoder, head)
    td = ttg_batch()
    out = loss(td)
    valid = td["ttg_valid"].squeeze(-1)
    pred = head(encoder(td["step", "point_cloud"]))
    ref = F.smooth_l1_loss(pred[valid], td["time_to_goal"][valid])
    assert torch.allclose(out["loss_ttg"], ref, atol=1e-7)
    mae = (pred[valid] - td["time_to_goal"][valid]).abs().mean()
    assert torch.allclose(out["ttg_mae"], mae, atol=1e-7) and not out["ttg_mae"].requires_grad
    # invalid rows' targets do not matter, even NaN (undefined for failed demos)
    td2 = td.clone()
    td2["time_to_goal"][~valid] = torch.tensor([[5.0], [float("nan")]])
    out2 = loss(td2)
    assert torch.allclose(out2["loss_ttg"], out["loss_ttg"])
    out2["loss_ttg"].backward()
    assert_all_grads(encoder)
    assert_all_grads(head)


def test_ttg_all_invalid_is_zero_with_graph():
    loss = TimeToGoalLoss(PointEncoder(), nn.Sequential(nn.Linear(8, 1), nn.Sigmoid()))
    td = ttg_batch()
    td["ttg_valid"] = torch.zeros(6, 1, dtype=torch.bool)
    td["time_to_goal"] = torch.full((6, 1), float("nan"))
    out = loss(td)
    assert out["loss_ttg"].item() == 0.0 and out["ttg_mae"].item() == 0.0
    assert out["loss_ttg"].requires_grad
    out["loss_ttg"].backward()
    for param in loss.parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all()


def test_ttg_flat_targets_and_precomputed_embedding():
    head = nn.Sequential(nn.Linear(8, 1), nn.Sigmoid())
    enc = CountingEncoder(PointEncoder())
    loss = TimeToGoalLoss(enc, head)
    td = ttg_batch()
    ref = loss(td)["loss_ttg"]
    flat = td.clone()
    flat["time_to_goal"], flat["ttg_valid"] = td["time_to_goal"][:, 0], td["ttg_valid"][:, 0]
    assert torch.allclose(loss(flat)["loss_ttg"], ref)
    enc.calls = 0
    td["step", "z"] = enc.encoder(td["step", "point_cloud"])
    assert torch.allclose(loss(td)["loss_ttg"], ref) and enc.calls == 0


def test_ttg_missing_keys():
    loss = TimeToGoalLoss(PointEncoder(), nn.Linear(8, 1))
    td = ttg_batch()
    del td["ttg_valid"]
    with pytest.raises(KeyError, match="ttg_valid.*set_keys"):
        loss(td)
    td = ttg_batch()
    del td["step"]
    with pytest.raises(KeyError, match=r"\('step', 'point_cloud'\).*\('step', 'z'\)"):
        loss(td)


# ------------------------------------------------------------------------------------------------
# TerminalClassificationLoss


@pytest.mark.parametrize("pos_weight", [None, 3.0])
def test_terminal_matches_bce(pos_weight):
    torch.manual_seed(0)
    encoder, head = MLPEncoder(), nn.Linear(8, 1)
    loss = TerminalClassificationLoss(encoder, head, pos_weight=pos_weight)
    loss.set_observation_key("state")
    x = torch.randn(7, 6)
    target = torch.tensor([1, 0, 0, 1, 0, 0, 1], dtype=torch.bool).unsqueeze(-1)
    out = loss(TensorDict({"step": {"state": x}, "is_terminal": target}, [7]))
    logit = head(encoder(x))
    pw = None if pos_weight is None else torch.tensor([pos_weight])
    ref = F.binary_cross_entropy_with_logits(logit, target.float(), pos_weight=pw)
    assert torch.allclose(out["loss_terminal"], ref, atol=1e-7)
    acc = ((logit > 0) == target).float().mean()
    assert out["terminal_accuracy"].item() == pytest.approx(acc.item())
    out["loss_terminal"].backward()
    assert_all_grads(encoder)
    assert_all_grads(head)


def test_terminal_bad_input():
    with pytest.raises(ValueError, match="pos_weight"):
        TerminalClassificationLoss(MLPEncoder(), nn.Linear(8, 1), pos_weight=0.0)
    loss = TerminalClassificationLoss(MLPEncoder(), nn.Linear(8, 1))
    td = TensorDict({"step": {"point_cloud": torch.randn(3, 6)}}, [3])
    with pytest.raises(KeyError, match="is_terminal.*set_keys"):
        loss(td)


# ------------------------------------------------------------------------------------------------
# OutcomeRepresentationLoss


def make_stage1(heads_object=True, **kwargs):
    torch.manual_seed(0)
    encoder, heads = MLPEncoder(), Heads()
    if heads_object:
        loss = OutcomeRepresentationLoss(encoder, heads, **kwargs)
    else:
        ttg = nn.Sequential(nn.Linear(8, 1), nn.Sigmoid())
        loss = OutcomeRepresentationLoss(encoder, ttg, nn.Linear(8, 1), **kwargs)
    loss.set_observation_key("state")
    return loss, encoder, heads


def test_stage1_weighted_sum_of_sub_losses():
    weights = {"lambda_nce": 1.0, "lambda_ttg": 0.5, "lambda_term": 0.25}
    loss, encoder, heads = make_stage1(**weights, in_batch_negatives=True, temperature=0.2)
    td = stage1_batch()
    out = loss(td)
    nce = TerminalNCELoss(encoder, temperature=0.2, in_batch_negatives=True)
    nce.set_observation_key("state")
    ttg = TimeToGoalLoss(encoder, heads.time_to_goal)
    ttg.set_observation_key("state")
    term = TerminalClassificationLoss(encoder, heads.terminal_logit)
    term.set_observation_key("state")
    sub = {
        "loss_nce": nce(td)["loss_nce"],
        "loss_ttg": ttg(td)["loss_ttg"],
        "loss_terminal": term(td)["loss_terminal"],
    }
    for (name, value), w in zip(sub.items(), weights.values(), strict=True):
        assert torch.allclose(out[name], w * value), name
    assert set(out.keys()) == {
        "loss_nce",
        "loss_ttg",
        "loss_terminal",
        "nce_accuracy",
        "nce_pos_sim",
        "nce_neg_sim",
        "ttg_mae",
        "terminal_accuracy",
    }
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    total.backward()
    assert_all_grads(encoder)
    assert_all_grads(heads)
    # the loss trains the given modules' own parameters (shareable with a policy)
    assert {id(p) for p in loss.parameters()} == {
        id(p) for m in (encoder, heads) for p in m.parameters()
    }
    assert loss.get_stateful_net("encoder") is encoder


@pytest.mark.parametrize(
    "weights, absent",
    [
        ({"lambda_ttg": 0.0}, {"loss_ttg", "ttg_mae"}),
        ({"lambda_term": 0.0}, {"loss_terminal", "terminal_accuracy"}),
        ({"lambda_ttg": 0.0, "lambda_term": 0.0}, {"loss_ttg", "loss_terminal"}),
        ({"lambda_nce": 0.0}, {"loss_nce", "nce_accuracy"}),
    ],
)
def test_stage1_zero_weight_removes_term(weights, absent):
    loss, encoder, heads = make_stage1(**weights)
    td = stage1_batch()
    if "lambda_ttg" in weights and "lambda_term" in weights:
        del td["step"], td["time_to_goal"], td["ttg_valid"], td["is_terminal"]  # not needed
    if "lambda_nce" in weights:
        del td["anchor"], td["positive"], td["negatives"]
    out = loss(td)
    assert not absent & set(out.keys())
    assert not absent & set(loss.out_keys)
    full, _, _ = make_stage1()  # same seed, same initial weights
    full_out = full(stage1_batch())
    for key in out.keys():
        assert torch.allclose(out[key], full_out[key]), key


def test_stage1_weights_can_change():
    loss, _, _ = make_stage1()
    td = stage1_batch()
    before = loss(td)
    loss.lambda_term = 2.0
    assert torch.allclose(loss(td)["loss_terminal"], 2 * before["loss_terminal"])
    loss.lambda_ttg = 0.0
    assert "loss_ttg" not in loss(td).keys() and "time_to_goal" not in loss.in_keys
    with pytest.raises(ValueError, match="lambda_nce"):
        loss.lambda_nce = -1.0


def test_stage1_encodes_step_once_and_uses_precomputed():
    torch.manual_seed(0)
    enc = CountingEncoder(MLPEncoder())
    loss = OutcomeRepresentationLoss(enc, Heads())
    loss.set_observation_key("state")
    td = stage1_batch()
    ref = loss(td)
    assert enc.calls == 4  # anchor, positive, negatives, step (shared by both heads)
    assert ("step", "z") not in td.keys(True)  # the input is not modified
    with torch.no_grad():
        for part in ("anchor", "positive", "negatives", "step"):
            td[part, "z"] = enc.encoder(td[part, "state"])
    enc.calls = 0
    out = loss(td)
    assert enc.calls == 0
    for key in ref.keys():
        assert torch.allclose(out[key], ref[key], atol=1e-6), key


def test_stage1_two_heads_and_keys():
    loss, encoder, _ = make_stage1(heads_object=False, in_batch_negatives=True)
    out = loss(stage1_batch())
    assert {"loss_nce", "loss_ttg", "loss_terminal"} <= set(out.keys())
    assert loss.in_keys == [
        ("anchor", "state"),
        ("positive", "state"),
        ("negatives", "state"),
        "task_id",
        ("step", "state"),
        "time_to_goal",
        "ttg_valid",
        "is_terminal",
    ]
    assert loss.nce_loss.tensor_keys.anchor == ("anchor", "state")
    assert loss.ttg_loss.tensor_keys.observation == ("step", "state")
    assert loss.terminal_loss.tensor_keys.observation == ("step", "state")
    loss.set_keys(ttg_mask="valid", is_terminal=("labels", "terminal"))
    assert loss.ttg_loss.tensor_keys.mask == "valid"
    assert loss.terminal_loss.tensor_keys.is_terminal == ("labels", "terminal")
    assert "valid" in loss.in_keys and ("labels", "terminal") in loss.in_keys
    td = stage1_batch()
    td["valid"], td["labels", "terminal"] = td["ttg_valid"], td["is_terminal"]
    del td["ttg_valid"], td["is_terminal"]
    torch.testing.assert_close(loss(td)["loss_ttg"], out["loss_ttg"])
    # point clouds by default
    pc = OutcomeRepresentationLoss(PointEncoder(), Heads())
    assert pc.in_keys[0] == ("anchor", "point_cloud")


def test_stage1_deepcopy_keeps_heads_bound():
    loss, _, heads = make_stage1()
    clone = copy.deepcopy(loss)
    td = stage1_batch()
    a, b = loss(td), clone(td)
    assert torch.allclose(a["loss_ttg"], b["loss_ttg"])
    with torch.no_grad():
        heads.ttg.bias.add_(1.0)
    assert not torch.allclose(loss(td)["loss_ttg"], clone(td)["loss_ttg"])
    assert len(list(clone.parameters())) == len(list(loss.parameters()))


def test_stage1_bad_input():
    with pytest.raises(TypeError, match="time_to_goal"):
        OutcomeRepresentationLoss(MLPEncoder(), nn.Linear(8, 1))
    with pytest.raises(ValueError, match="At least one"):
        OutcomeRepresentationLoss(MLPEncoder(), Heads(), lambda_nce=0, lambda_ttg=0, lambda_term=0)
    with pytest.raises(ValueError, match="lambda_ttg"):
        OutcomeRepresentationLoss(MLPEncoder(), Heads(), lambda_ttg=-1.0)
    with pytest.raises(ValueError, match="temperature"):
        OutcomeRepresentationLoss(MLPEncoder(), Heads(), temperature=0.0)
    loss, _, _ = make_stage1()
    td = stage1_batch()
    del td["step"]
    with pytest.raises(KeyError, match=r"\('step', 'state'\).*set_keys\(step_observation="):
        loss(td)
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(observation="x")


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
