"""Composition of the Stage-III policy condition ``[obs feature; z_t; z_goal]`` and its ablations."""

from __future__ import annotations

from typing import Literal, get_args

import torch
from torch import nn

from torchrl_core.errors import InputError

__all__ = ["GOAL_VARIANTS", "GoalConditioning", "GoalVariant"]

GoalVariant = Literal["core", "none", "no_z_t", "no_z_goal", "gated_delta"]

#: The supported conditioning variants, see :class:`GoalConditioning`.
GOAL_VARIANTS: tuple[str, ...] = get_args(GoalVariant)

_NEEDS: dict[str, tuple[bool, bool]] = {
    "core": (True, True),
    "none": (False, False),
    "no_z_t": (False, True),
    "no_z_goal": (True, False),
    "gated_delta": (True, True),
}


class GoalConditioning(nn.Module):
    """Builds the global condition of a chunked policy from an observation feature and CORE latents.

    The module is backbone-agnostic: its output feeds any denoiser's ``global_cond``.

    * ``"core"``: ``cat[obs_feature, z_t, z_goal]`` (CORE);
    * ``"none"``: ``obs_feature`` only (the plain backbone; ``z_t`` / ``z_goal`` are ignored);
    * ``"no_z_t"``: ``cat[obs_feature, z_goal]`` (paper ablation "w/o z_t");
    * ``"no_z_goal"``: ``cat[obs_feature, z_t]`` (paper ablation "w/o z_goal");
    * ``"gated_delta"``: ``cat[obs_feature, z_t, z_goal, g * (z_goal - z_t)]`` with a learnable
      scalar gate ``g`` initialised to zero, so training starts from the ``"core"`` condition with
      a zero block appended. It is after the authors' release, not the same: the release conditions
      on ``[z_t; z_goal; z_goal - z_t]``, plainly concatenated in its MP1 variant, and in its DP3
      variant as a zero-initialised gate times a LayerNorm of that whole goal feature; here only
      the difference is gated, and there is no LayerNorm.

    Random or text goals are produced upstream; they only change what ``z_goal`` holds (set
    ``z_goal_dim`` accordingly, e.g. 384 for a sentence embedding next to a 64-d ``z_t``: the
    paper's +TEXT keeps CORE's interface ``[obs; z_t; e_text]``).

    With ``num_tasks > 0`` the one-hot of the task id is appended as well (``needs["task_id"]``):
    in multi-task training it gives every method the task's identity, so that a comparison
    between goal methods measures what the goal input adds beyond knowing the task.

    Args:
        obs_dim: size of the observation feature.
        goal_dim: size of ``z_t`` (and of ``z_goal`` unless ``z_goal_dim`` is given).
        variant: one of :data:`GOAL_VARIANTS`.
        z_goal_dim: size of ``z_goal``; defaults to ``goal_dim`` (``gated_delta`` needs both equal).
        num_tasks: size of the task one-hot; ``0`` (the default) appends none.

    Examples:
        >>> import torch
        >>> cond = GoalConditioning(obs_dim=256, goal_dim=64)
        >>> obs, z_t, z_goal = torch.randn(8, 256), torch.randn(8, 64), torch.randn(8, 64)
        >>> cond(obs, z_t, z_goal).shape, cond.out_dim
        (torch.Size([8, 384]), 384)
        >>> plain = GoalConditioning(256, 64, variant="none")
        >>> plain.needs
        {'z_t': False, 'z_goal': False, 'task_id': False}
        >>> plain(obs, None, None).shape
        torch.Size([8, 256])
        >>> GoalConditioning(256, 64, variant="gated_delta").out_dim
        448

        +TEXT with CORE's interface, and the task one-hot of multi-task training:

        >>> text = GoalConditioning(256, 64, z_goal_dim=384, num_tasks=50)
        >>> task_id = torch.tensor([18] * 8)
        >>> text(obs, z_t, torch.randn(8, 384), task_id).shape, text.needs["task_id"]
        (torch.Size([8, 754]), True)
    """

    def __init__(
        self,
        obs_dim: int,
        goal_dim: int = 64,
        *,
        variant: GoalVariant = "core",
        z_goal_dim: int | None = None,
        num_tasks: int = 0,
    ) -> None:
        super().__init__()
        if variant not in GOAL_VARIANTS:
            raise InputError(f"unknown goal variant {variant!r}; expected one of {GOAL_VARIANTS}.")
        z_goal_dim = goal_dim if z_goal_dim is None else z_goal_dim
        if obs_dim <= 0 or goal_dim <= 0 or z_goal_dim <= 0 or num_tasks < 0:
            raise InputError(
                f"obs_dim, goal_dim and z_goal_dim must be positive and num_tasks >= 0, got "
                f"{obs_dim}, {goal_dim}, {z_goal_dim}, {num_tasks}."
            )
        if variant == "gated_delta" and z_goal_dim != goal_dim:
            raise InputError(
                f"variant 'gated_delta' subtracts z_t from z_goal: z_goal_dim ({z_goal_dim}) must "
                f"equal goal_dim ({goal_dim})."
            )
        self.obs_dim = int(obs_dim)
        self.goal_dim = int(goal_dim)
        self.z_goal_dim = int(z_goal_dim)
        self.num_tasks = int(num_tasks)
        self.variant: str = variant
        need_z_t, need_z_goal = _NEEDS[variant]
        self.needs = {"z_t": need_z_t, "z_goal": need_z_goal, "task_id": self.num_tasks > 0}
        self.out_dim = (
            self.obs_dim
            + need_z_t * self.goal_dim
            + need_z_goal * self.z_goal_dim
            + (variant == "gated_delta") * self.goal_dim
            + self.num_tasks
        )
        if variant == "gated_delta":
            self.gate = nn.Parameter(torch.zeros(()))
        else:
            self.register_parameter("gate", None)

    def _check(self, name: str, x: torch.Tensor | None, dim: int, batch: int) -> torch.Tensor:
        if x is None:
            needed = [k for k, v in self.needs.items() if v]
            raise InputError(
                f"GoalConditioning(variant={self.variant!r}) needs {' and '.join(needed)}, "
                f"but {name} is None."
            )
        if x.dim() != 2 or x.shape != (batch, dim):
            raise InputError(
                f"GoalConditioning(variant={self.variant!r}): {name} must have shape "
                f"[{batch}, {dim}], got {tuple(x.shape)}."
            )
        return x

    def forward(
        self,
        obs_feature: torch.Tensor,
        z_t: torch.Tensor | None = None,
        z_goal: torch.Tensor | None = None,
        task_id: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Returns the condition ``[B, out_dim]`` from ``obs_feature [B, obs_dim]`` and, as the
        variant needs, ``z_t [B, goal_dim]``, ``z_goal [B, z_goal_dim]`` and ``task_id [B]``."""
        if obs_feature.dim() != 2 or obs_feature.shape[-1] != self.obs_dim:
            raise InputError(
                f"GoalConditioning(variant={self.variant!r}): obs_feature must have shape "
                f"[B, {self.obs_dim}], got {tuple(obs_feature.shape)}."
            )
        batch = obs_feature.shape[0]
        parts = [obs_feature]
        if self.needs["z_t"]:
            parts.append(self._check("z_t", z_t, self.goal_dim, batch))
        if self.needs["z_goal"]:
            parts.append(self._check("z_goal", z_goal, self.z_goal_dim, batch))
        if self.gate is not None:
            parts.append(self.gate * (parts[2] - parts[1]))
        if self.num_tasks:
            parts.append(self._one_hot(task_id, batch).to(obs_feature.dtype))
        return torch.cat(parts, dim=-1)

    def _one_hot(self, task_id: torch.Tensor | None, batch: int) -> torch.Tensor:
        if task_id is None:
            raise InputError(
                f"GoalConditioning(num_tasks={self.num_tasks}) appends the task one-hot, but "
                "task_id is None."
            )
        if task_id.numel() != batch or task_id.is_floating_point():
            raise InputError(
                f"GoalConditioning: task_id must hold one integer per row ({batch}), got dtype "
                f"{task_id.dtype} and shape {tuple(task_id.shape)}."
            )
        ids = task_id.reshape(batch).long()
        if ids.min() < 0 or ids.max() >= self.num_tasks:
            raise InputError(
                f"GoalConditioning: task ids must lie in [0, {self.num_tasks}), got "
                f"{ids.min().item()}..{ids.max().item()}."
            )
        return torch.nn.functional.one_hot(ids, self.num_tasks)

    def extra_repr(self) -> str:
        extra = f", z_goal_dim={self.z_goal_dim}" if self.z_goal_dim != self.goal_dim else ""
        extra += f", num_tasks={self.num_tasks}" if self.num_tasks else ""
        return f"obs_dim={self.obs_dim}, goal_dim={self.goal_dim}, variant={self.variant!r}{extra}"
