"""CORE's Stage-III policy: an action-chunk backbone conditioned on ``[obs feature; z_t; z_goal]``.

Paper, equation 6: ``z_t = f_phi(O_t)``, ``C(z_t, z_goal) = [z_t; z_goal]``, concatenated with the
policy's own encoding of the observation history. The backbone (DP3-style diffusion or MP1-style
MeanFlow) is unchanged: only its condition grows.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_core.errors import UnknownKeyError
from torchrl_core.modules.goal_conditioning import GoalConditioning
from torchrl_core.modules.normalization import ObsActionNormalizer
from torchrl_core.modules.policy_encoder import ChunkObservationEncoder

__all__ = ["GoalConditionedChunkPolicy"]


class GoalConditionedChunkPolicy(TensorDictModuleBase):
    """Observation history + goal -> action chunk, in the environment's action range.

    Reads ``(history_key, k)`` ``[B, T_o, ...]`` for each observation of the encoder, the current
    outcome embedding (the last step of ``(history_key, z_t_key)``, or ``z_t_key`` itself) and
    ``z_goal_key`` when the goal variant needs them; writes ``out_key`` ``[B, H, A]``.

    Args:
        obs_encoder: per-step observation encoder (DP3-style).
        goal: the goal-conditioning module (variant ``core``, ``none``, ``no_z_t``, ...).
        actor: a chunk actor reading ``"condition"`` and writing ``"action_chunk"`` in
            normalised action space (``DiffusionChunkActor`` or ``MeanFlowChunkActor``).
        normalizer: fitted action (and low-dimensional observation) normaliser, saved with the
            policy's state_dict.

    Keyword Args:
        obs_keys: the observation entries of the history to normalise and encode.
        history_key: the sub-tensordict holding the histories.
        z_t_key, z_goal_key, task_id_key, out_key: entry names (``task_id_key`` is read when
            the goal module appends the task one-hot, in multi-task training).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_core.modules import (ChunkObservationEncoder, ConditionalUnet1D,
        ...     GoalConditioning, MeanFlowChunkActor, ObsActionNormalizer)
        >>> enc = ChunkObservationEncoder(point_cloud_key=None, agent_pos_key=None,
        ...                               state_key="state", state_dim=18, n_obs_steps=2)
        >>> goal = GoalConditioning(enc.out_dim, 64, variant="core")
        >>> actor = MeanFlowChunkActor(ConditionalUnet1D(4, goal.out_dim, num_time_inputs=2), 8, 4)
        >>> norm = ObsActionNormalizer().fit(TensorDict(action=torch.rand(100, 4) * 2 - 1), ["action"])
        >>> policy = GoalConditionedChunkPolicy(enc, goal, actor, norm, obs_keys=["state"])
        >>> td = TensorDict({("observation", "state"): torch.randn(3, 2, 18),
        ...                  ("observation", "z_t"): torch.randn(3, 2, 64), "z_goal": torch.randn(3, 64)},
        ...                 batch_size=[3])
        >>> policy(td)["action_chunk"].shape
        torch.Size([3, 8, 4])
    """

    def __init__(
        self,
        obs_encoder: ChunkObservationEncoder,
        goal: GoalConditioning,
        actor: TensorDictModuleBase,
        normalizer: ObsActionNormalizer,
        *,
        obs_keys: Sequence[str],
        history_key: str = "observation",
        z_t_key: str = "z_t",
        z_goal_key: NestedKey = "z_goal",
        task_id_key: NestedKey = "task_id",
        out_key: NestedKey = "action_chunk",
    ) -> None:
        super().__init__()
        self.obs_encoder, self.goal, self.actor, self.normalizer = (
            obs_encoder,
            goal,
            actor,
            normalizer,
        )
        self.obs_keys = list(obs_keys)
        self.history_key, self.z_t_key, self.z_goal_key = history_key, z_t_key, z_goal_key
        self.task_id_key = task_id_key
        needs = goal.needs
        self.in_keys = [(history_key, k) for k in self.obs_keys]
        if needs["z_t"]:
            self.in_keys.append((history_key, z_t_key))
        if needs["z_goal"]:
            self.in_keys.append(z_goal_key)
        if needs.get("task_id"):
            self.in_keys.append(task_id_key)
        self.out_keys = [out_key]

    def _required(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise UnknownKeyError(
                f"GoalConditionedChunkPolicy (goal variant {self.goal.variant!r}) needs {key!r}; "
                f"the tensordict has {sorted(map(str, tensordict.keys(True, True)))}. z_t comes "
                "from OutcomeEmbeddingTransform, z_goal from GoalPrototypeTransform, task_id from "
                "the Meta-World env or the demos; add what is missing or change the variant."
            )
        return value

    def condition(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The backbone's condition ``[B, C]`` (differentiable: training uses it too)."""
        history = TensorDict(
            {k: self._required(tensordict, (self.history_key, k)) for k in self.obs_keys},
            batch_size=tensordict.batch_size,
        )
        history = self.normalizer.normalize(history)
        needs = self.goal.needs
        z_t = (
            self._required(tensordict, (self.history_key, self.z_t_key))[:, -1]
            if needs["z_t"]
            else None
        )
        z_goal = self._required(tensordict, self.z_goal_key) if needs["z_goal"] else None
        task = self._required(tensordict, self.task_id_key) if needs.get("task_id") else None
        return self.goal(self.obs_encoder(history), z_t, z_goal, task)

    def loss_inputs(self, tensordict: TensorDictBase) -> TensorDict:
        """What a backbone loss reads: ``"condition"``, the normalised ``"action_chunk"`` and
        ``"action_is_pad"`` (from a :class:`~torchrl_core.data.ChunkWindowBuffer` sample)."""
        out = TensorDict(
            {
                "condition": self.condition(tensordict),
                "action_chunk": self.normalizer.normalize_action(tensordict.get("action_chunk")),
            },
            batch_size=tensordict.batch_size,
        )
        pad = tensordict.get("action_is_pad", None)
        if pad is not None:
            out.set("action_is_pad", pad)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            cond = self.condition(tensordict)
            sample = self.actor(TensorDict({"condition": cond}, batch_size=tensordict.batch_size))
            chunk = self.normalizer.unnormalize_action(sample.get("action_chunk"))
        tensordict.set(self.out_keys[0], chunk)
        return tensordict

    def extra_repr(self) -> str:
        return f"obs_keys={self.obs_keys}, variant={self.goal.variant!r}"
