"""Stage-III training windows: an observation history and the action chunk that follows it.

Diffusion Policy, DP3 and MP1 train on windows of ``horizon`` consecutive steps of a robot demo:
the first ``n_obs_steps`` observations are the condition, and the ``horizon`` actions starting at
the first of them are the target chunk. Windows near an episode's start repeat its first step;
near its end they repeat the last one, and those padded actions are masked out of the loss.

TorchRL's :class:`~torchrl.data.replay_buffers.Sequence` sample unit does exactly this selection
(``burn_in = n_obs_steps - 1`` steps before the anchor, clamped at the episode start; ``pad`` at
the end, with a validity mask); :class:`ChunkWindowBuffer` wraps that replay buffer and reshapes
its flat sample into per-window entries.
"""

from __future__ import annotations

from collections.abc import Sequence as SequenceABC

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers import Sequence

from torchrl_core.data.dataset import DemoDataset
from torchrl_core.errors import InputError, UnknownKeyError

__all__ = ["ChunkWindowBuffer"]


class ChunkWindowBuffer:
    """Samples ``[B]`` Stage-III windows from robot demos.

    Each sample holds ``("observation", key)`` ``[B, n_obs_steps, ...]`` for every key of
    ``obs_keys`` (e.g. ``"point_cloud"``, ``"agent_pos"``, or a cached ``"z_t"``),
    ``"action_chunk"`` ``[B, horizon, A]``, ``"action_is_pad"`` ``[B, horizon]`` (true for steps
    repeated past an episode's start or end, to exclude from the loss), and the ``anchor_keys``
    (e.g. ``"task_id"``, ``"z_goal"``) at the current step, the last observation step.

    Args:
        data: robot-demo :class:`DemoDataset` s or TensorDicts in their layout (with ``"action"``).

    Keyword Args:
        obs_keys: observation entries of the history.
        horizon: ``H``, the chunk length (>= ``n_obs_steps``).
        n_obs_steps: ``T_o``, observations in the history.
        anchor_keys: entries taken at the current step (those absent are skipped).
        batch_size: windows per sample.
        seed: seed of the sampler.

    Examples:
        With robot demos on disk, ``ChunkWindowBuffer([DemoDataset(".../drawer-open-v3/robot")],
        obs_keys=("agent_pos",), horizon=16)``; here two in-memory episodes of 5 steps, the
        episode ends marked by ``("next", "done")``:

        >>> from tensordict import TensorDict
        >>> done = torch.zeros(10, 1, dtype=torch.bool)
        >>> done[[4, 9]] = True
        >>> steps = TensorDict({"agent_pos": torch.randn(10, 9), "action": torch.rand(10, 4),
        ...                     "task_id": torch.full((10,), 18), "next": {"done": done}},
        ...                    batch_size=[10])
        >>> buf = ChunkWindowBuffer([steps], obs_keys=("agent_pos",), horizon=4, batch_size=8)
        >>> batch = buf.sample()
        >>> batch["observation", "agent_pos"].shape, batch["action_chunk"].shape
        (torch.Size([8, 2, 9]), torch.Size([8, 4, 4]))
        >>> batch["action_is_pad"].shape, batch["task_id"].unique().tolist()
        (torch.Size([8, 4]), [18])

        Action-free demos cannot train a policy:

        >>> ChunkWindowBuffer([steps.exclude("action")], obs_keys=("agent_pos",))
        Traceback (most recent call last):
        ...
        torchrl_core.errors.UnknownKeyError: The datasets have no 'action': Stage III trains on robot demos (kind 'robot'), not on action-free ones.
    """

    def __init__(
        self,
        data: SequenceABC[DemoDataset | TensorDictBase],
        *,
        obs_keys: SequenceABC[NestedKey] = ("point_cloud", "agent_pos"),
        horizon: int = 16,
        n_obs_steps: int = 2,
        anchor_keys: SequenceABC[NestedKey] = ("task_id", "z_goal"),
        batch_size: int = 64,
        seed: int = 0,
    ) -> None:
        if not isinstance(n_obs_steps, int) or n_obs_steps < 1:
            raise InputError(f"n_obs_steps must be a positive integer, got {n_obs_steps!r}.")
        if not isinstance(horizon, int) or horizon < n_obs_steps:
            raise InputError(
                f"horizon must be an integer >= n_obs_steps ({n_obs_steps}), got {horizon!r}."
            )
        if not data:
            raise InputError("ChunkWindowBuffer needs at least one robot-demo dataset.")
        tds = [d.data if isinstance(d, DemoDataset) else d for d in data]
        storage = torch.cat([td.to_tensordict() for td in tds])
        keys = set(storage.keys(True))
        if "action" not in keys:
            raise UnknownKeyError(
                "The datasets have no 'action': Stage III trains on robot demos "
                "(kind 'robot'), not on action-free ones."
            )
        missing = [k for k in obs_keys if k not in keys]
        if missing:
            raise UnknownKeyError(
                f"Observation key(s) {missing} are not in the data (it has "
                f"{sorted(map(str, storage.keys()))})."
            )
        # Episode boundaries come from ("next", "done"), so concatenated datasets stay apart.
        self.obs_keys = tuple(obs_keys)
        self.anchor_keys = tuple(k for k in anchor_keys if k in keys)
        self.horizon, self.n_obs_steps = horizon, n_obs_steps
        generator = torch.Generator().manual_seed(seed)
        self._generator = generator
        self._buffer = TensorDictReplayBuffer(
            storage=TensorStorage(storage),
            sampler=RandomSampler(),
            sample_unit=Sequence(
                length=horizon - (n_obs_steps - 1), burn_in=n_obs_steps - 1, episode_boundary="pad"
            ),
            batch_size=batch_size,
            generator=generator,
        )

    def __len__(self) -> int:
        return len(self._buffer)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The sampler's random state (to resume a training run exactly)."""
        return {"generator": self._generator.get_state()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self._generator.set_state(state["generator"])

    def sample(self, batch_size: int | None = None) -> TensorDict:
        """``[B]`` windows (see the class doc)."""
        flat = self._buffer.sample(batch_size)
        windows = flat.reshape(-1, self.horizon)
        to = self.n_obs_steps
        out = TensorDict(
            {
                "action_chunk": windows.get("action"),
                "action_is_pad": ~windows.get("validity_mask").bool(),
            },
            batch_size=windows.shape[:1],
        )
        for key in self.obs_keys:
            out.set(
                ("observation", *((key,) if isinstance(key, str) else key)),
                windows.get(key)[:, :to],
            )
        current = windows[:, to - 1]
        for key in self.anchor_keys:
            out.set(key, current.get(key))
        return out
