"""Composition of the Stage-III policy condition ``[obs feature; z_t; z_goal]`` and its ablations."""

from __future__ import annotations

from typing import Literal, get_args

import torch
from torch import nn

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
_N_GOAL_BLOCKS = {"core": 2, "none": 0, "no_z_t": 1, "no_z_goal": 1, "gated_delta": 3}


class GoalConditioning(nn.Module):
    """Builds the global condition of a chunked policy from an observation feature and CORE latents.

    The module is backbone-agnostic: its output feeds any denoiser's ``global_cond``.

    * ``"core"``: ``cat[obs_feature, z_t, z_goal]`` (CORE);
    * ``"none"``: ``obs_feature`` only (the plain backbone; ``z_t`` / ``z_goal`` are ignored);
    * ``"no_z_t"``: ``cat[obs_feature, z_goal]`` (paper ablation "w/o z_t");
    * ``"no_z_goal"``: ``cat[obs_feature, z_t]`` (paper ablation "w/o z_goal");
    * ``"gated_delta"``: ``cat[obs_feature, z_t, z_goal, g * (z_goal - z_t)]`` with a learnable
      scalar gate ``g`` initialised to zero (the variant of the authors' release), so training
      starts from the ``"core"`` condition with a zero block appended.

    Random or text goals are produced upstream; they only change what ``z_goal`` holds (set
    ``goal_dim`` accordingly, e.g. 384 for a sentence embedding). ``z_t`` and ``z_goal`` must have
    the same size ``goal_dim``.

    Args:
        obs_dim: size of the observation feature.
        goal_dim: size of ``z_t`` and ``z_goal``.
        variant: one of :data:`GOAL_VARIANTS`.

    Examples:
        >>> import torch
        >>> cond = GoalConditioning(obs_dim=256, goal_dim=64)
        >>> obs, z_t, z_goal = torch.randn(8, 256), torch.randn(8, 64), torch.randn(8, 64)
        >>> cond(obs, z_t, z_goal).shape, cond.out_dim
        (torch.Size([8, 384]), 384)
        >>> plain = GoalConditioning(256, 64, variant="none")
        >>> plain.needs
        {'z_t': False, 'z_goal': False}
        >>> plain(obs, None, None).shape
        torch.Size([8, 256])
        >>> GoalConditioning(256, 64, variant="gated_delta").out_dim
        448
    """

    def __init__(self, obs_dim: int, goal_dim: int = 64, *, variant: GoalVariant = "core") -> None:
        super().__init__()
        if variant not in GOAL_VARIANTS:
            raise ValueError(f"unknown goal variant {variant!r}; expected one of {GOAL_VARIANTS}.")
        if obs_dim <= 0 or goal_dim <= 0:
            raise ValueError(f"obs_dim and goal_dim must be positive, got {obs_dim}, {goal_dim}.")
        self.obs_dim = int(obs_dim)
        self.goal_dim = int(goal_dim)
        self.variant: str = variant
        need_z_t, need_z_goal = _NEEDS[variant]
        self.needs = {"z_t": need_z_t, "z_goal": need_z_goal}
        self.out_dim = self.obs_dim + _N_GOAL_BLOCKS[variant] * self.goal_dim
        if variant == "gated_delta":
            self.gate = nn.Parameter(torch.zeros(()))
        else:
            self.register_parameter("gate", None)

    def _check(self, name: str, x: torch.Tensor | None, dim: int, batch: int) -> torch.Tensor:
        if x is None:
            needed = [k for k, v in self.needs.items() if v]
            raise ValueError(
                f"GoalConditioning(variant={self.variant!r}) needs {' and '.join(needed)}, "
                f"but {name} is None."
            )
        if x.dim() != 2 or x.shape != (batch, dim):
            raise ValueError(
                f"GoalConditioning(variant={self.variant!r}): {name} must have shape "
                f"[{batch}, {dim}], got {tuple(x.shape)}."
            )
        return x

    def forward(
        self,
        obs_feature: torch.Tensor,
        z_t: torch.Tensor | None = None,
        z_goal: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Returns the condition ``[B, out_dim]`` from ``obs_feature [B, obs_dim]`` and, as the
        variant needs, ``z_t [B, goal_dim]`` and ``z_goal [B, goal_dim]``."""
        if obs_feature.dim() != 2 or obs_feature.shape[-1] != self.obs_dim:
            raise ValueError(
                f"GoalConditioning(variant={self.variant!r}): obs_feature must have shape "
                f"[B, {self.obs_dim}], got {tuple(obs_feature.shape)}."
            )
        batch = obs_feature.shape[0]
        parts = [obs_feature]
        if self.needs["z_t"]:
            parts.append(self._check("z_t", z_t, self.goal_dim, batch))
        if self.needs["z_goal"]:
            parts.append(self._check("z_goal", z_goal, self.goal_dim, batch))
        if self.gate is not None:
            parts.append(self.gate * (parts[2] - parts[1]))
        return torch.cat(parts, dim=-1)

    def extra_repr(self) -> str:
        return f"obs_dim={self.obs_dim}, goal_dim={self.goal_dim}, variant={self.variant!r}"
