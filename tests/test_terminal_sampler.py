"""The Stage-I terminal contrastive sampler and its targets (paper, equations 1-3)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import TensorStorage

from torchrl_core.data.terminal_sampler import (
    NEGATIVE_SOURCES,
    TerminalContrastiveSampler,
    build_outcome_frames,
    make_terminal_contrastive_buffer,
)


def toy_dataset(lengths, *, task=0, success=True, first_episode=0, dim=4):
    """Episodes in the on-disk layout, observation ``state[s] = [task, episode, s, success]``."""
    eps = []
    for e, n in enumerate(lengths):
        ep = first_episode + e
        s = torch.arange(n + 1, dtype=torch.float32)
        obs = torch.stack(
            [
                torch.full_like(s, task),
                torch.full_like(s, ep),
                s,
                torch.full_like(s, float(success)),
            ],
            -1,
        )[:, :dim]
        eps.append(
            TensorDict(
                {
                    "state": obs[:-1],
                    ("next", "state"): obs[1:],
                    "episode": torch.full((n,), ep),
                    "task_id": torch.full((n,), task),
                    "episode_success": torch.full((n,), success),
                    "step_count": torch.arange(n).unsqueeze(-1),
                },
                batch_size=[n],
            )
        )
    return torch.cat(eps)


def test_targets_match_equation_3():
    # One successful episode of 4 rows = T = 5 observations, w = 2; one failed of 3 rows.
    frames = build_outcome_frames(
        [toy_dataset([4]), toy_dataset([3], success=False, first_episode=1)], "state", window=2
    )
    succ = frames[frames["episode_uid"] == 0]
    assert succ.shape[0] == 5  # the final "next" observation is included
    assert succ["state"][:, 2].tolist() == [0, 1, 2, 3, 4]
    t = torch.arange(1, 6, dtype=torch.float32)  # the paper's 1-based t
    assert torch.allclose(succ["time_to_goal"].squeeze(-1), (5 - t) / (5 - 1))
    assert succ["is_terminal"].squeeze(-1).tolist() == [0, 0, 0, 1, 1]  # t >= T - w + 1
    assert succ["ttg_valid"].all()
    failed = frames[frames["episode_uid"] == 1]
    assert not failed["is_terminal"].any() and not failed["ttg_valid"].any()
    assert failed["category"].tolist() == [1, 1, 2, 2]  # non-terminal, then failed terminal


def test_window_one_is_the_final_observation():
    frames = build_outcome_frames([toy_dataset([6])], "state", window=1)
    assert frames["is_terminal"].squeeze(-1).nonzero().squeeze(-1).tolist() == [6]


def _sampler(datasets, **kw):
    frames = build_outcome_frames(datasets, "state", window=kw.pop("window", 3))
    return frames, TerminalContrastiveSampler(frames, **kw)


def test_negatives_never_from_own_successful_terminal_window():
    datasets = [
        toy_dataset([10, 12, 9], task=0),
        toy_dataset([8, 8], task=0, success=False, first_episode=3),
        toy_dataset([7, 11], task=1, first_episode=5),
    ]
    frames, sampler = _sampler(datasets, num_negatives=12, seed=3)

    storage = TensorStorage(frames)
    rows, info = sampler.sample(storage, 256)
    anchor, positive, negatives = frames[rows[:, 0]], frames[rows[:, 1]], frames[rows[:, 2:-1]]
    assert (anchor["category"] == 0).all() and (positive["category"] == 0).all()
    assert (anchor["task_id"] == positive["task_id"]).all()
    # Positive from a different demo (every task here has >= 2 successful demos).
    assert (anchor["episode_uid"] != positive["episode_uid"]).all()
    own_terminal = (negatives["category"] == 0) & (
        negatives["task_id"] == anchor["task_id"][:, None]
    )
    assert not own_terminal.any()
    # All three sources are used; the record of sources is consistent with the frames.
    src = info["negative_source"]
    assert set(src.unique().tolist()) == {0, 1, 2}
    assert (negatives["category"][src == 0] == 1).all()
    assert (negatives["category"][src == 1] == 2).all()
    other = src == 2
    assert (negatives["task_id"][other] != anchor["task_id"][:, None].expand_as(src)[other]).all()
    report = sampler.mix_report()
    assert set(report) == set(NEGATIVE_SOURCES) and abs(sum(report.values()) - 1) < 1e-6


def test_without_failed_demos_only_the_other_two_sources():
    frames, sampler = _sampler(
        [toy_dataset([10, 10], task=0), toy_dataset([10, 10], task=1, first_episode=2)],
        num_negatives=8,
    )

    _, info = sampler.sample(TensorStorage(frames), 64)
    assert set(info["negative_source"].unique().tolist()) == {0, 2}


def test_single_task_single_demo_uses_what_exists():
    frames, sampler = _sampler([toy_dataset([10])], num_negatives=4)

    rows, info = sampler.sample(TensorStorage(frames), 16)
    assert (info["negative_source"] == 0).all()
    assert (frames[rows[:, 1]]["episode_uid"] == 0).all()  # only one demo: same-demo positive


def test_seeded_and_resumable():
    data = [toy_dataset([10, 10, 10]), toy_dataset([6, 6], success=False, first_episode=3)]
    rb1 = make_terminal_contrastive_buffer(
        data, obs_key="state", batch_size=8, num_negatives=4, seed=1
    )
    rb2 = make_terminal_contrastive_buffer(
        data, obs_key="state", batch_size=8, num_negatives=4, seed=1
    )
    a, b = rb1.sample(), rb2.sample()
    assert torch.equal(a["negatives", "state"], b["negatives", "state"])
    state = rb1.sampler.state_dict()
    nxt = rb1.sample()
    rb2.sampler.load_state_dict(state)
    assert torch.equal(rb2.sample()["anchor", "state"], nxt["anchor", "state"])
    rb3 = make_terminal_contrastive_buffer(
        data, obs_key="state", batch_size=8, num_negatives=4, seed=2
    )
    assert not torch.equal(rb3.sample()["negatives", "state"], a["negatives", "state"])


def test_buffer_batch_layout():
    data = [toy_dataset([10, 12]), toy_dataset([6], success=False, first_episode=2)]
    rb = make_terminal_contrastive_buffer(
        data, obs_key="state", batch_size=5, num_negatives=3, window=2
    )
    batch = rb.sample()
    assert batch["anchor", "state"].shape == (5, 4)
    assert batch["negatives", "state"].shape == (5, 3, 4)
    assert batch["step", "state"].shape == (5, 4)
    assert batch["time_to_goal"].shape == batch["is_terminal"].shape == (5, 1)
    # The anchor is in the last w=2 observations of a successful demo: s >= T - 2.
    s = batch["anchor", "state"][:, 2]
    assert ((s == 9) | (s == 10) | (s == 11) | (s == 12)).all()
    assert (batch["anchor", "state"][:, 3] == 1).all()


def test_bad_input():
    with pytest.raises(ValueError, match="No successful demo"):
        _sampler([toy_dataset([5], success=False)], num_negatives=2)
    with pytest.raises(ValueError, match="longer than an episode"):
        build_outcome_frames([toy_dataset([3])], "state", window=10)
    with pytest.raises(ValueError, match="larger than the"):
        _sampler([toy_dataset([5])], num_negatives=50)
    with pytest.raises(KeyError, match="point_cloud"):
        build_outcome_frames([toy_dataset([5])], "point_cloud")
    with pytest.raises(ValueError, match="Unknown negative source"):
        _sampler([toy_dataset([9])], num_negatives=2, negative_mix={"videos": 1.0})
    with pytest.raises(ValueError, match=r"window \(w\) must be an integer >= 1"):
        build_outcome_frames([toy_dataset([5])], "state", window=0)
