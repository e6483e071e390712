"""Exponential moving average of a policy's weights, with Diffusion Policy / DP3's warm-up.

The averaging itself is PyTorch's :class:`torch.optim.swa_utils.AveragedModel`; only the decay
schedule is ours: ``decay(k) = clamp(1 - (1 + k / inv_gamma) ** -power, min_decay, max_decay)``
after ``k`` updates (DP3: ``power = 0.75``, ``max_decay = 0.9999``), so the average follows the
weights closely early in training and slowly later.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel

from torchrl_core.errors import InputError

__all__ = ["ema_decay", "make_ema"]


def ema_decay(
    num_updates: int,
    *,
    power: float = 0.75,
    inv_gamma: float = 1.0,
    min_decay: float = 0.0,
    max_decay: float = 0.9999,
) -> float:
    """The decay applied at update ``num_updates`` (0-based: the first update copies).

    Examples:
        >>> round(ema_decay(0), 4), round(ema_decay(99), 4), ema_decay(10**9)
        (0.0, 0.9684, 0.9999)
    """
    value = 1.0 - (1.0 + num_updates / inv_gamma) ** -power
    return float(min(max(value, min_decay), max_decay))


def make_ema(
    module: nn.Module,
    *,
    power: float = 0.75,
    inv_gamma: float = 1.0,
    min_decay: float = 0.0,
    max_decay: float = 0.9999,
) -> AveragedModel:
    """An EMA copy of ``module``; call ``ema.update_parameters(module)`` after each step.

    Buffers (e.g. fitted normalisers) are copied once, not averaged: they do not change during
    training. The averaged network is ``ema.module``.

    Args:
        module: the trained module.
        power, inv_gamma, min_decay, max_decay: the decay schedule (see :func:`ema_decay`).

    Examples:
        >>> import torch
        >>> net = torch.nn.Linear(2, 1)
        >>> ema = make_ema(net)
        >>> ema.update_parameters(net)  # the first update copies the weights
        >>> old = net.weight.detach().clone()
        >>> with torch.no_grad():
        ...     _ = net.weight.add_(1.0)
        >>> ema.update_parameters(net)  # decay(1) = 1 - 2 ** -0.75 = 0.405
        >>> moved = (ema.module.weight - old).mean().item()  # 1 - decay of the way
        >>> round(moved, 3)
        0.595
    """
    if not power > 0 or not inv_gamma > 0 or not 0.0 <= min_decay <= max_decay < 1.0:
        raise InputError(
            "EMA needs power > 0, inv_gamma > 0 and 0 <= min_decay <= max_decay < 1, got "
            f"power={power}, inv_gamma={inv_gamma}, min_decay={min_decay}, max_decay={max_decay}."
        )

    @torch.no_grad()
    def update(averaged: list[torch.Tensor], current: list[torch.Tensor], n: torch.Tensor) -> None:
        # AveragedModel copies on its first update and calls this from the second (n >= 1).
        decay = ema_decay(
            int(n), power=power, inv_gamma=inv_gamma, min_decay=min_decay, max_decay=max_decay
        )
        torch._foreach_lerp_(averaged, current, 1.0 - decay)

    ema = AveragedModel(module, multi_avg_fn=update, use_buffers=False)
    ema.requires_grad_(False)
    return ema
