"""Checks shared by the Stage-III action-chunk losses and actors (conditions, chunks, padding).

Kept outside :mod:`torchrl_core.modules` and :mod:`torchrl_core.objectives` so that both can
import it without importing each other.
"""

from __future__ import annotations

import torch

from torchrl_core.errors import InputError, InputTypeError


def check_condition(owner: str, condition: torch.Tensor, key) -> torch.Size:
    """Validates a ``[*B, C]`` condition and returns its batch shape ``*B``."""
    if not isinstance(condition, torch.Tensor) or condition.ndim < 1:
        raise InputError(
            f"{owner}: the condition {key!r} must be a tensor [*B, C], got "
            f"{getattr(condition, 'shape', type(condition).__name__)}."
        )
    if not condition.is_floating_point():
        raise InputTypeError(
            f"{owner}: the condition {key!r} must be floating point, got {condition.dtype}."
        )
    return condition.shape[:-1]


def check_chunk(
    owner: str, chunk: torch.Tensor, key, batch: torch.Size, horizon: int, action_dim: int
) -> None:
    """Validates a ``[*B, H, A]`` action chunk against the configured ``H``, ``A`` and ``*B``."""
    expected = (*batch, horizon, action_dim)
    if tuple(chunk.shape) != expected:
        raise InputError(
            f"{owner}: the action chunk {key!r} has shape {tuple(chunk.shape)}, expected "
            f"{expected} ([*B, horizon={horizon}, action_dim={action_dim}], *B from the condition)."
        )


def check_pad_mask(
    owner: str, mask: torch.Tensor, key, batch: torch.Size, horizon: int
) -> torch.Tensor:
    """Validates a ``[*B, H]`` (or ``[*B, H, 1]``) pad mask; returns it as ``[*B, H]`` bool."""
    if mask.shape == (*batch, horizon, 1):
        mask = mask.squeeze(-1)
    if tuple(mask.shape) != (*batch, horizon):
        raise InputError(
            f"{owner}: the pad mask {key!r} has shape {tuple(mask.shape)}, expected "
            f"{(*batch, horizon)} (true on padded steps)."
        )
    return mask.bool()


def fill_padded(chunk: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
    """Replaces padded steps of ``chunk [N, H, A]`` by the nearest earlier valid step.

    Leading padded steps take the first valid step; rows with no valid step become zeros. The
    content of the padded steps thus never reaches the network, so the loss does not depend on
    it (only on which steps are padded).
    """
    n, h, _ = chunk.shape
    valid = ~is_pad
    steps = torch.arange(h, device=chunk.device).expand(n, h)
    last_valid = torch.where(valid, steps, torch.full_like(steps, -1)).cummax(dim=-1).values
    first_valid = valid.int().argmax(dim=-1, keepdim=True).expand(n, h)
    index = torch.where(last_valid >= 0, last_valid, first_valid)
    filled = chunk.gather(1, index.unsqueeze(-1).expand_as(chunk))
    any_valid = valid.any(dim=-1).view(n, 1, 1)
    return torch.where(any_valid, filled, torch.zeros_like(filled))


def masked_mean_per_row(sq: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """``sq [N, H, A]`` -> ``[N]``: the mean over each row's valid steps (0 for empty rows)."""
    if valid is None:
        return sq.mean(dim=(1, 2))
    w = valid.to(sq.dtype).unsqueeze(-1).expand_as(sq)
    return (sq * w).sum(dim=(1, 2)) / w.sum(dim=(1, 2)).clamp_min(1.0)
