"""Stage-III windows: observation history + action chunk, padded and masked at episode ends."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_core.data.chunk_windows import ChunkWindowBuffer


def robot_demo(lengths, *, task=0):
    eps = []
    for e, n in enumerate(lengths):
        t = torch.arange(n, dtype=torch.float32)
        done = torch.zeros(n, 1, dtype=torch.bool)
        done[-1] = True
        eps.append(
            TensorDict(
                {
                    "agent_pos": torch.stack([t, torch.full_like(t, e)], -1),
                    "action": torch.stack([t, torch.full_like(t, e)], -1),
                    ("next", "done"): done,
                    "task_id": torch.full((n,), task),
                    "episode": torch.full((n,), e),
                },
                batch_size=[n],
            )
        )
    return torch.cat(eps)


def test_window_layout_and_padding():
    buf = ChunkWindowBuffer(
        [robot_demo([6, 9])],
        obs_keys=("agent_pos",),
        horizon=4,
        n_obs_steps=2,
        batch_size=256,
        seed=0,
    )
    batch = buf.sample()
    obs, act, pad = batch["observation", "agent_pos"], batch["action_chunk"], batch["action_is_pad"]
    assert obs.shape == (256, 2, 2) and act.shape == (256, 4, 2) and pad.shape == (256, 4)
    # One episode per window, consecutive steps where valid.
    assert (act[..., 1] == act[:, :1, 1]).all()
    steps = act[..., 0]
    valid = ~pad
    diffs = steps[:, 1:] - steps[:, :-1]
    assert ((diffs == 1) | ~(valid[:, 1:] & valid[:, :-1])).all()
    # The history ends at the current step, which is the chunk's second step (n_obs_steps=2).
    assert torch.equal(obs[:, -1, 0], steps[:, 1])
    # Padding happens, at the end (repeated last step) and at the start (repeated first step).
    last = torch.where(act[:, 0, 1] == 0, 5.0, 8.0)
    assert pad.any()
    assert (steps[pad[:, -1], -1] == last[pad[:, -1]]).all()
    assert ((obs[:, 0, 0] == 0) & (obs[:, 1, 0] == 0)).any()
    assert batch["task_id"].shape == (256,)


def test_seeded():
    data = [robot_demo([7, 7])]
    a = ChunkWindowBuffer(data, obs_keys=("agent_pos",), horizon=4, seed=3).sample()
    b = ChunkWindowBuffer(data, obs_keys=("agent_pos",), horizon=4, seed=3).sample()
    assert torch.equal(a["action_chunk"], b["action_chunk"])
    c = ChunkWindowBuffer(data, obs_keys=("agent_pos",), horizon=4, seed=4).sample()
    assert not torch.equal(a["action_chunk"], c["action_chunk"])


def test_bad_input():
    with pytest.raises(KeyError, match="no 'action'"):
        ChunkWindowBuffer([robot_demo([5]).exclude("action")], obs_keys=("agent_pos",))
    with pytest.raises(KeyError, match="point_cloud"):
        ChunkWindowBuffer([robot_demo([5])], obs_keys=("point_cloud",))
    with pytest.raises(ValueError, match="horizon"):
        ChunkWindowBuffer([robot_demo([5])], obs_keys=("agent_pos",), horizon=1, n_obs_steps=2)
