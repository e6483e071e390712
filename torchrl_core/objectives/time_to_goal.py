"""Time-to-goal regression loss of CORE Stage I (paper Eq. 3, Smooth-L1)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn

from torchrl_core._validation import check_number
from torchrl_core.errors import InputError
from torchrl_core.objectives._base import _as_module, _check_reduction, _OutcomeLoss, _prefixed

__all__ = ["TimeToGoalLoss"]


def _like(value: torch.Tensor, ref: torch.Tensor, name: str) -> torch.Tensor:
    """Reshapes a ``[*B]`` or ``[*B, 1]`` target/mask to the prediction's ``[*B, 1]``."""
    if value.shape == ref.shape:
        return value
    if value.numel() != ref.numel():
        raise InputError(
            f"{name} of shape {tuple(value.shape)} does not match the prediction "
            f"{tuple(ref.shape)}."
        )
    return value.reshape(ref.shape)


class TimeToGoalLoss(_OutcomeLoss):
    r"""Time-to-goal regression of CORE Stage I.

    For an observation :math:`O_t` of a successful demonstration of length :math:`T`, the head
    regresses the normalised remaining time (paper Eq. 3)

    .. math::

        y^{ttg}_t = \frac{T - t}{T - 1} \in [0, 1], \qquad
        \mathcal{L}_{ttg} = \frac{1}{|V|} \sum_{i \in V}
            \mathrm{SmoothL1}_\beta\big(g_{ttg}(f_\phi(O_i)), y^{ttg}_i\big)

    where :math:`V` is the set of rows whose ``ttg_valid`` flag is true (the target is defined
    for successful demonstrations only). Invalid rows contribute neither to the loss nor to its
    gradient, even if their target is ``NaN``; a batch with no valid row gives a zero loss that
    is still attached to the graph.

    Args:
        encoder (nn.Module): observations ``[..., *obs_shape]`` -> embeddings ``[..., D]``.
        ttg_head (nn.Module or callable): embeddings ``[..., D]`` -> ``[..., 1]`` in ``[0, 1]``
            (it applies its own sigmoid), e.g. ``OutcomeHeads(...).time_to_goal``. A bound
            method of a module registers that module as a sub-module of the loss.

    Keyword Args:
        beta (float): Smooth-L1 threshold. Defaults to ``1.0`` (``torch``'s default).
        reduction (str): ``"mean"`` (over valid rows) | ``"sum"`` | ``"none"`` (the valid rows'
            losses). Defaults to ``"mean"``.

    The output holds ``loss_ttg`` and the detached ``ttg_mae`` (mean absolute error over the
    valid rows, ``0`` if there are none).

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from torchrl_core.objectives import TimeToGoalLoss
        >>> _ = torch.manual_seed(0)
        >>> encoder = nn.Sequential(nn.Flatten(-2), nn.Linear(16 * 3, 8))
        >>> ttg_head = nn.Sequential(nn.Linear(8, 1), nn.Sigmoid())
        >>> loss = TimeToGoalLoss(encoder, ttg_head)
        >>> batch = TensorDict(
        ...     {
        ...         "step": {"point_cloud": torch.randn(6, 16, 3)},
        ...         "time_to_goal": torch.rand(6, 1),
        ...         "ttg_valid": torch.tensor([[True], [True], [False], [True], [False], [True]]),
        ...     },
        ...     batch_size=[6],
        ... )
        >>> out = loss(batch)
        >>> sorted(out.keys())
        ['loss_ttg', 'ttg_mae']
        >>> out["loss_ttg"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (change them with :meth:`~.set_keys`).

        Attributes:
            observation (NestedKey): observations ``[B, *obs_shape]``.
                Defaults to ``("step", "point_cloud")``.
            embedding (NestedKey): optional precomputed ``[B, D]`` embedding of the
                observations, used instead of encoding them. Defaults to ``("step", "z")``.
            time_to_goal (NestedKey): ``[B, 1]`` float target. Defaults to ``"time_to_goal"``.
            mask (NestedKey): ``[B, 1]`` bool, true where the target is defined.
                Defaults to ``"ttg_valid"``.
        """

        observation: NestedKey = ("step", "point_cloud")
        embedding: NestedKey = ("step", "z")
        time_to_goal: NestedKey = "time_to_goal"
        mask: NestedKey = "ttg_valid"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        encoder: nn.Module,
        ttg_head: nn.Module | Callable[[torch.Tensor], torch.Tensor],
        *,
        beta: float = 1.0,
        reduction: Literal["mean", "sum", "none"] = "mean",
    ) -> None:
        check_number(beta, "beta", positive=True)
        super().__init__()
        self.encoder = encoder
        self.ttg_head = _as_module(ttg_head, "ttg_head")
        self.beta = float(beta)
        self.reduction = _check_reduction(reduction)
        self.out_keys = ["loss_ttg", "ttg_mae"]

    def _build_in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.observation, k.time_to_goal, k.mask]

    def set_observation_key(self, key: NestedKey) -> None:
        """Reads the observations at ``("step", key)``."""
        self.set_keys(observation=_prefixed("step", key))

    def reduction_size(self, tensordict: TensorDictBase) -> int:
        """The valid rows (``mask``): what ``reduction="mean"`` averages over."""
        return int(self._require(tensordict, "mask").bool().sum())

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes ``loss_ttg`` and ``ttg_mae`` over the rows with a valid target.

        Args:
            tensordict (TensorDictBase): the batch (see the class docstring).

        Returns:
            A ``TensorDict(batch_size=[])`` with ``loss_ttg`` and ``ttg_mae``.
        """
        target = self._require(tensordict, "time_to_goal")
        valid = self._require(tensordict, "mask")
        z = self._embed(self.encoder, tensordict, "observation", "embedding")
        pred = self.ttg_head(z)
        target = _like(target, pred, "time_to_goal").to(pred.dtype)
        valid = _like(valid, pred, "mask").bool()
        # Undefined targets (NaN for failed demos, say) are replaced before the loss so that
        # neither the value nor the gradient of the invalid rows can be non-finite.
        target = torch.where(valid, target, pred.detach())
        loss = F.smooth_l1_loss(pred, target, reduction="none", beta=self.beta)
        err = (pred.detach() - target).abs()
        mae = torch.where(valid, err, 0.0).sum() / valid.sum().clamp_min(1)
        return TensorDict(
            {"loss_ttg": self._reduce_loss(loss, tensordict, mask=valid), "ttg_mae": mae},
            batch_size=[],
        )
