"""Terminal classification loss of CORE Stage I (binary cross-entropy on the terminal head)."""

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
from torchrl_core.objectives.time_to_goal import _like

__all__ = ["TerminalClassificationLoss"]


class TerminalClassificationLoss(_OutcomeLoss):
    r"""Terminal classification of CORE Stage I.

    The head classifies whether an observation lies in the terminal window of a successful
    demonstration (paper Eq. 3), trained with binary cross-entropy on its logit:

    .. math::

        y^{term}_t = \mathbb{I}[s = 1 \land t \geq T - w + 1], \qquad
        \mathcal{L}_{term} = \frac{1}{B} \sum_i \mathrm{BCE}\big(\sigma(g_{term}(f_\phi(O_i))),
            y^{term}_i\big)

    Args:
        encoder (nn.Module): observations ``[..., *obs_shape]`` -> embeddings ``[..., D]``.
        terminal_head (nn.Module or callable): embeddings ``[..., D]`` -> logits ``[..., 1]``,
            e.g. ``OutcomeHeads(...).terminal_logit``.

    Keyword Args:
        pos_weight (float, optional): weight of the positive class, as in
            :func:`torch.nn.functional.binary_cross_entropy_with_logits` (terminal windows are
            a small fraction of all steps: ``#negatives / #positives`` balances them).
            Defaults to ``None`` (unweighted).
        reduction (str): ``"mean"`` | ``"sum"`` | ``"none"``. Defaults to ``"mean"``.

    The output holds ``loss_terminal`` and the detached ``terminal_accuracy`` (logit > 0 vs the
    target > 0.5).

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from torchrl_core.objectives import TerminalClassificationLoss
        >>> _ = torch.manual_seed(0)
        >>> loss = TerminalClassificationLoss(nn.Linear(4, 8), nn.Linear(8, 1), pos_weight=3.0)
        >>> loss.set_observation_key("state")
        >>> batch = TensorDict(
        ...     {"step": {"state": torch.randn(6, 4)}, "is_terminal": torch.rand(6, 1) > 0.7},
        ...     batch_size=[6],
        ... )
        >>> out = loss(batch)
        >>> sorted(out.keys())
        ['loss_terminal', 'terminal_accuracy']
        >>> out["loss_terminal"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (change them with :meth:`~.set_keys`).

        Attributes:
            observation (NestedKey): observations ``[B, *obs_shape]``.
                Defaults to ``("step", "point_cloud")``.
            embedding (NestedKey): optional precomputed ``[B, D]`` embedding of the
                observations, used instead of encoding them. Defaults to ``("step", "z")``.
            is_terminal (NestedKey): ``[B, 1]`` float or bool target.
                Defaults to ``"is_terminal"``.
        """

        observation: NestedKey = ("step", "point_cloud")
        embedding: NestedKey = ("step", "z")
        is_terminal: NestedKey = "is_terminal"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        encoder: nn.Module,
        terminal_head: nn.Module | Callable[[torch.Tensor], torch.Tensor],
        *,
        pos_weight: float | None = None,
        reduction: Literal["mean", "sum", "none"] = "mean",
    ) -> None:
        if pos_weight is not None:
            try:
                check_number(pos_weight, "pos_weight", positive=True)
            except ValueError as err:
                raise InputError(f"{err.args[0][:-1]} (or None).") from None
        super().__init__()
        self.encoder = encoder
        self.terminal_head = _as_module(terminal_head, "terminal_head")
        self.register_coeff_buffer("pos_weight", None if pos_weight is None else float(pos_weight))
        self.reduction = _check_reduction(reduction)
        self.out_keys = ["loss_terminal", "terminal_accuracy"]

    def _build_in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.observation, self.tensor_keys.is_terminal]

    def set_observation_key(self, key: NestedKey) -> None:
        """Reads the observations at ``("step", key)``."""
        self.set_keys(observation=_prefixed("step", key))

    def reduction_size(self, tensordict: TensorDictBase) -> int:
        """Every ``is_terminal`` entry (rows, and step frames where there are several)."""
        return int(self._require(tensordict, "is_terminal").numel())

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes ``loss_terminal`` and ``terminal_accuracy``.

        Args:
            tensordict (TensorDictBase): the batch (see the class docstring).

        Returns:
            A ``TensorDict(batch_size=[])`` with ``loss_terminal`` and ``terminal_accuracy``.
        """
        self._check_not_empty(tensordict)
        target = self._require(tensordict, "is_terminal")
        z = self._embed(self.encoder, tensordict, "observation", "embedding")
        logit = self.terminal_head(z)
        self._check_not_empty(tensordict, logit)
        target = _like(target, logit, "is_terminal").to(logit.dtype)
        pos_weight = None if self.pos_weight is None else self.pos_weight.to(logit.dtype)
        loss = F.binary_cross_entropy_with_logits(
            logit, target, reduction="none", pos_weight=pos_weight
        )
        accuracy = ((logit.detach() > 0) == (target > 0.5)).float().mean()
        return TensorDict(
            {"loss_terminal": self._reduce_loss(loss, tensordict), "terminal_accuracy": accuracy},
            batch_size=[],
        )
