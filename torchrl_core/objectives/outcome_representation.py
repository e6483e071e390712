"""The complete CORE Stage-I objective (paper Eq. 4): NCE + time-to-goal + terminal losses."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn

from torchrl_core._validation import check_number
from torchrl_core.errors import InputError, InputTypeError, RunError
from torchrl_core.objectives._base import _as_module, _OutcomeLoss, _prefixed
from torchrl_core.objectives.terminal_classification import TerminalClassificationLoss
from torchrl_core.objectives.terminal_nce import TerminalNCELoss
from torchrl_core.objectives.time_to_goal import TimeToGoalLoss

__all__ = ["OutcomeRepresentationLoss"]

# combined-loss key name -> sub-loss key name
_NCE_KEYS = {
    name: name
    for name in (
        "anchor",
        "positive",
        "negatives",
        "task_id",
        "anchor_embedding",
        "positive_embedding",
        "negatives_embedding",
    )
}
_TTG_KEYS = {
    "step_observation": "observation",
    "step_embedding": "embedding",
    "time_to_goal": "time_to_goal",
    "ttg_mask": "mask",
}
_TERM_KEYS = {
    "step_observation": "observation",
    "step_embedding": "embedding",
    "is_terminal": "is_terminal",
}


class OutcomeRepresentationLoss(_OutcomeLoss):
    r"""The CORE Stage-I objective: terminal InfoNCE plus the two auxiliary heads' losses.

    Paper Eq. 4:

    .. math::

        \mathcal{L}_{aux} = \lambda_{NCE}\,\mathcal{L}_{NCE} + \lambda_{ttg}\,\mathcal{L}_{ttg}
            + \lambda_{term}\,\mathcal{L}_{term}

    with :math:`\mathcal{L}_{NCE}` the symmetric terminal InfoNCE (:class:`TerminalNCELoss`,
    Eq. 1-2), :math:`\mathcal{L}_{ttg}` the masked Smooth-L1 time-to-goal regression
    (:class:`TimeToGoalLoss`) and :math:`\mathcal{L}_{term}` the terminal BCE
    (:class:`TerminalClassificationLoss`). The output holds the *weighted* ``loss_nce``,
    ``loss_ttg`` and ``loss_terminal`` (a trainer sums the ``loss_*`` entries) and the
    sub-losses' detached metrics. A weight of ``0`` switches its term off: it is not computed
    and its ``loss_*`` entry is absent (Table 3 ablations "w/o L_ttg", "w/o L_term"). The weights
    are attributes and can be changed (scheduled) between calls.

    The ``("step", obs)`` observations are encoded once, written (in a shallow copy of the
    input) under the ``step_embedding`` key, and shared by the two auxiliary losses. Precomputed
    embeddings found in the input (``("anchor", "z")``, ``("step", "z")``, ...) are used instead
    of encoding.

    Args:
        encoder (nn.Module): observations ``[..., *obs_shape]`` -> L2-normalised embeddings
            ``[..., D]``.
        heads_or_ttg_head: either an object with ``.time_to_goal(z)`` and ``.terminal_logit(z)``
            methods (e.g. :class:`~torchrl_core.modules.OutcomeHeads`), when ``terminal_head``
            is ``None``; or the time-to-goal head (``[..., D] -> [..., 1]`` in ``[0, 1]``).
        terminal_head (nn.Module or callable, optional): the terminal head
            (``[..., D] -> [..., 1]`` logits) when the heads are passed separately.

    Keyword Args:
        lambda_nce (float): weight of :math:`\mathcal{L}_{NCE}`. Defaults to ``1.0``.
        lambda_ttg (float): weight of :math:`\mathcal{L}_{ttg}`. Defaults to ``1.0``.
        lambda_term (float): weight of :math:`\mathcal{L}_{term}`. Defaults to ``1.0``.
        temperature (float): :math:`\tau_c`. Defaults to ``0.1``.
        in_batch_negatives (bool): see :class:`TerminalNCELoss`. Defaults to ``False``.
        symmetric (bool): see :class:`TerminalNCELoss`. Defaults to ``True``.
        pos_weight (float, optional): see :class:`TerminalClassificationLoss`.
            Defaults to ``None``.

    Configure keys on this loss (:meth:`set_keys`, :meth:`set_observation_key`), not on the
    sub-losses: it forwards them.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from torchrl_core.objectives import OutcomeRepresentationLoss
        >>> _ = torch.manual_seed(0)
        >>> B, M, D = 4, 3, 8
        >>> encoder = nn.Linear(5, D)
        >>> ttg_head = nn.Sequential(nn.Linear(D, 1), nn.Sigmoid())
        >>> loss = OutcomeRepresentationLoss(encoder, ttg_head, nn.Linear(D, 1), lambda_ttg=0.5)
        >>> loss.set_observation_key("state")
        >>> batch = TensorDict(
        ...     {
        ...         "anchor": {"state": torch.randn(B, 5)},
        ...         "positive": {"state": torch.randn(B, 5)},
        ...         "negatives": {"state": torch.randn(B, M, 5)},
        ...         "task_id": torch.zeros(B, dtype=torch.long),
        ...         "step": {"state": torch.randn(B, 5)},
        ...         "time_to_goal": torch.rand(B, 1),
        ...         "ttg_valid": torch.ones(B, 1, dtype=torch.bool),
        ...         "is_terminal": torch.rand(B, 1) > 0.5,
        ...     },
        ...     batch_size=[B],
        ... )
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_nce', 'loss_terminal', 'loss_ttg']
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()

        The "w/o L_ttg" ablation:

        >>> loss.lambda_ttg = 0.0
        >>> sorted(k for k in loss(batch).keys() if k.startswith("loss_"))
        ['loss_nce', 'loss_terminal']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (change them with :meth:`~.set_keys`).

        Attributes:
            anchor, positive, negatives, task_id, anchor_embedding, positive_embedding,
            negatives_embedding (NestedKey): as in :class:`TerminalNCELoss`.
            step_observation (NestedKey): observations of the auxiliary heads
                ``[B, *obs_shape]``. Defaults to ``("step", "point_cloud")``.
            step_embedding (NestedKey): where their embedding is read if present, else
                written. Defaults to ``("step", "z")``.
            time_to_goal (NestedKey): ``[B, 1]`` target. Defaults to ``"time_to_goal"``.
            ttg_mask (NestedKey): ``[B, 1]`` bool validity of the target.
                Defaults to ``"ttg_valid"``.
            is_terminal (NestedKey): ``[B, 1]`` target. Defaults to ``"is_terminal"``.
        """

        anchor: NestedKey = ("anchor", "point_cloud")
        positive: NestedKey = ("positive", "point_cloud")
        negatives: NestedKey = ("negatives", "point_cloud")
        task_id: NestedKey = "task_id"
        anchor_embedding: NestedKey = ("anchor", "z")
        positive_embedding: NestedKey = ("positive", "z")
        negatives_embedding: NestedKey = ("negatives", "z")
        step_observation: NestedKey = ("step", "point_cloud")
        step_embedding: NestedKey = ("step", "z")
        time_to_goal: NestedKey = "time_to_goal"
        ttg_mask: NestedKey = "ttg_valid"
        is_terminal: NestedKey = "is_terminal"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        encoder: nn.Module,
        heads_or_ttg_head: Any,
        terminal_head: nn.Module | Callable[[torch.Tensor], torch.Tensor] | None = None,
        *,
        lambda_nce: float = 1.0,
        lambda_ttg: float = 1.0,
        lambda_term: float = 1.0,
        temperature: float = 0.1,
        in_batch_negatives: bool = False,
        symmetric: bool = True,
        pos_weight: float | None = None,
    ) -> None:
        weights = {
            "lambda_nce": check_number(lambda_nce, "lambda_nce", minimum=0.0),
            "lambda_ttg": check_number(lambda_ttg, "lambda_ttg", minimum=0.0),
            "lambda_term": check_number(lambda_term, "lambda_term", minimum=0.0),
        }
        if not any(weights.values()):
            raise InputError("At least one of lambda_nce, lambda_ttg and lambda_term must be > 0.")
        if terminal_head is None:
            heads = heads_or_ttg_head
            if not (
                callable(getattr(heads, "time_to_goal", None))
                and callable(getattr(heads, "terminal_logit", None))
            ):
                raise InputTypeError(
                    "Pass either an object with .time_to_goal(z) and .terminal_logit(z) methods "
                    "(e.g. OutcomeHeads) or two heads: OutcomeRepresentationLoss(encoder, "
                    f"ttg_head, terminal_head). Got {type(heads).__name__} and no terminal_head."
                )
            ttg_head, terminal_head = heads.time_to_goal, heads.terminal_logit
        else:
            ttg_head = heads_or_ttg_head
        super().__init__()
        self.encoder = encoder
        self.nce_loss = TerminalNCELoss(
            encoder,
            temperature=temperature,
            in_batch_negatives=in_batch_negatives,
            symmetric=symmetric,
        )
        self.ttg_loss = TimeToGoalLoss(encoder, _as_module(ttg_head, "ttg_head"))
        self.terminal_loss = TerminalClassificationLoss(
            encoder, _as_module(terminal_head, "terminal_head"), pos_weight=pos_weight
        )
        self._lambda_nce = weights["lambda_nce"]
        self._lambda_ttg = weights["lambda_ttg"]
        self._lambda_term = weights["lambda_term"]
        self._refresh_keys()

    # weights --------------------------------------------------------------------------------
    @property
    def lambda_nce(self) -> float:
        """Weight of the terminal InfoNCE term (``0`` switches it off)."""
        return self._lambda_nce

    @lambda_nce.setter
    def lambda_nce(self, value: float) -> None:
        self._lambda_nce = check_number(value, "lambda_nce", minimum=0.0)
        self._refresh_keys()

    @property
    def lambda_ttg(self) -> float:
        """Weight of the time-to-goal term (``0`` switches it off)."""
        return self._lambda_ttg

    @lambda_ttg.setter
    def lambda_ttg(self, value: float) -> None:
        self._lambda_ttg = check_number(value, "lambda_ttg", minimum=0.0)
        self._refresh_keys()

    @property
    def lambda_term(self) -> float:
        """Weight of the terminal classification term (``0`` switches it off)."""
        return self._lambda_term

    @lambda_term.setter
    def lambda_term(self, value: float) -> None:
        self._lambda_term = check_number(value, "lambda_term", minimum=0.0)
        self._refresh_keys()

    @property
    def temperature(self) -> float:
        """:math:`\\tau_c` of the NCE term."""
        return self.nce_loss.temperature

    def _active(self) -> list[tuple[str, _OutcomeLoss, float]]:
        terms = [
            ("loss_nce", self.nce_loss, self._lambda_nce),
            ("loss_ttg", self.ttg_loss, self._lambda_ttg),
            ("loss_terminal", self.terminal_loss, self._lambda_term),
        ]
        return [term for term in terms if term[2] > 0]

    def _refresh_keys(self) -> None:
        self._in_keys = None
        out_keys: list[NestedKey] = []
        for _, sub, _ in self._active():
            out_keys += sub.out_keys_source
        self.out_keys = out_keys

    # keys -----------------------------------------------------------------------------------
    def _build_in_keys(self) -> list[NestedKey]:
        keys: list[NestedKey] = []
        for _, sub, _ in self._active():
            keys += sub.in_keys
        return keys

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        for sub, mapping in (
            (self.nce_loss, _NCE_KEYS),
            (self.ttg_loss, _TTG_KEYS),
            (self.terminal_loss, _TERM_KEYS),
        ):
            sub_kwargs = {mapping[k]: getattr(self.tensor_keys, k) for k in kwargs if k in mapping}
            if sub_kwargs:
                sub.set_keys(**sub_kwargs)
        self._in_keys = None

    def set_observation_key(self, key: NestedKey) -> None:
        """Reads the observations at ``("anchor", key)``, ``("positive", key)``,
        ``("negatives", key)`` and ``("step", key)`` (e.g. ``"state"``)."""
        self.set_keys(
            anchor=_prefixed("anchor", key),
            positive=_prefixed("positive", key),
            negatives=_prefixed("negatives", key),
            step_observation=_prefixed("step", key),
        )

    # loss -----------------------------------------------------------------------------------
    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the weighted Stage-I losses (Eq. 4) and the sub-losses' metrics.

        Args:
            tensordict (TensorDictBase): the Stage-I batch (see the class docstring).

        Returns:
            A ``TensorDict(batch_size=[])`` with the weighted ``loss_*`` of the active terms and
            their metrics.
        """
        active = self._active()
        if not active:
            raise RunError("All of lambda_nce, lambda_ttg and lambda_term are 0.")
        tensordict = tensordict.copy()  # the shared step embedding is written in the copy only
        if any(sub is not self.nce_loss for _, sub, _ in active):
            key = self.tensor_keys.step_embedding
            if tensordict.get(key, default=None) is None:
                z = self._embed(self.encoder, tensordict, "step_observation", "step_embedding")
                tensordict.set(key, z)
        out: dict[str, torch.Tensor] = {}
        for name, sub, weight in active:
            result = sub(tensordict)
            for key, value in result.items():
                out[key] = value * weight if key == name else value
        return TensorDict(out, batch_size=[])
