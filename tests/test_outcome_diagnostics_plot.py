"""The Stage-I embedding plot leaves the caller's matplotlib backend alone (notebooks keep
showing their figures inline after a call to ``train_outcome_encoder``)."""

from __future__ import annotations

import matplotlib
import torch
from tensordict import TensorDict

from torchrl_core.pipeline import plot_outcome_embeddings


def test_plot_outcome_embeddings_keeps_the_backend(tmp_path):
    n = 12
    frames = TensorDict(
        {
            "episode_success": torch.arange(n) < 8,
            "is_terminal": (torch.arange(n) % 4 == 3).float().unsqueeze(-1),
            "category": torch.where(torch.arange(n) % 4 == 3, 0, 1),
            "time_to_goal": torch.rand(n, 1),
        },
        batch_size=[n],
    )
    z = torch.nn.functional.normalize(torch.randn(n, 8), dim=-1)
    before = matplotlib.get_backend()
    matplotlib.use("svg")  # stands for a notebook's inline backend: anything but Agg
    try:
        path = plot_outcome_embeddings(z, frames, tmp_path / "embeddings.png")
        assert path.read_bytes()[:4] == b"\x89PNG"
        assert matplotlib.get_backend() == "svg"
    finally:
        matplotlib.use(before)
