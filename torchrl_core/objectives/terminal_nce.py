"""Symmetric terminal InfoNCE of CORE Stage I (paper Eq. 1-2)."""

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

from torchrl_core._validation import check_number, integer_ids
from torchrl_core.errors import InputError, InputTypeError
from torchrl_core.objectives._base import _check_reduction, _OutcomeLoss, _prefixed

__all__ = ["TerminalNCELoss"]


class TerminalNCELoss(_OutcomeLoss):
    r"""Terminal contrastive loss of CORE Stage I (symmetric InfoNCE with explicit negatives).

    An anchor :math:`\hat h` and a positive :math:`z^+` are embeddings of two successful
    terminal observations of the same task; :math:`\{z_j^-\}_{j=1}^{M}` are the anchor's
    negatives (non-terminal, failed-terminal or other-task-terminal observations). For a query
    :math:`u` and its positive :math:`v` (paper Eq. 1):

    .. math::

        \ell_{NCE}(u, v) = -\log \frac{\exp(u^\top v / \tau_c)}
            {\exp(u^\top v / \tau_c) + \sum_{j=1}^{M} \exp(u^\top z_j^- / \tau_c)}

    and the loss is symmetric (paper Eq. 2), the anchor's negatives serving both directions:

    .. math::

        \mathcal{L}_{NCE} = \frac{1}{2}\left[\ell_{NCE}(\hat h, z^+) + \ell_{NCE}(z^+, \hat h)\right]

    averaged over the batch. With ``in_batch_negatives=True`` the other rows' positives (for the
    query :math:`\hat h_i`) and the other rows' anchors (for the query :math:`z^+_i`) are added to
    the negatives, except those whose ``task_id`` equals the query's: they are successful
    outcomes of the same task, i.e. positives, and are masked out.

    Reference: CORE, "Common Outcome Regularities from action-free demonstrations", Stage I.

    Args:
        encoder (nn.Module): maps observations ``[..., *obs_shape]`` to embeddings
            ``[..., D]`` (any leading batch dims). It is trained through this loss: the loss
            holds the module itself, not a functional copy, so it can be shared with a policy.

    Keyword Args:
        temperature (float): :math:`\tau_c > 0`. Defaults to ``0.1``.
        in_batch_negatives (bool): also use the other rows' positives/anchors of other tasks as
            negatives (needs ``task_id``). The explicit negatives then become optional.
            Defaults to ``False``.
        symmetric (bool): average both directions (Eq. 2). ``False`` keeps only
            :math:`\ell_{NCE}(\hat h, z^+)`. Defaults to ``True``.
        normalize (bool): L2-normalise the embeddings before the dot products (a no-op for an
            encoder that already outputs unit vectors, as CORE's does). Defaults to ``True``.
        reduction (str): ``"mean"`` | ``"sum"`` | ``"none"`` over the rows. Defaults to
            ``"mean"``.
        gather (callable, optional): ``[b, ...] -> [B, ...]``, this process's rows -> every
            process's, in a fixed order, with gradient (for example
            :meth:`~torchrl_core.pipeline.distributed.DistributedContext.all_gather`). Given,
            each process embeds its own slice of the batch and the InfoNCE is computed over the
            gathered embeddings (and ``task_id``): data-parallel training with the negatives of
            the whole batch, as in a single process. Also settable later (``loss.gather =``).
            Defaults to ``None`` (the batch is all there is).

    The input tensordict (batch ``[B]``) holds the entries named by :attr:`tensor_keys` (see
    :class:`TerminalNCELoss._AcceptedKeys`); where a precomputed embedding entry is present it
    is used instead of encoding the observation. The output holds ``loss_nce`` and the detached
    ``nce_accuracy`` (fraction of queries, both directions, whose positive scores higher than
    all their negatives: top-1 retrieval), ``nce_pos_sim`` and ``nce_neg_sim`` (mean cosine
    similarity of the positive pairs and of the query-negative pairs).

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from torchrl_core.objectives import TerminalNCELoss
        >>> _ = torch.manual_seed(0)
        >>> B, M, N = 4, 5, 16  # rows, negatives per row, points per cloud
        >>> encoder = nn.Sequential(nn.Flatten(-2), nn.Linear(N * 3, 8))  # [..., N, 3] -> [..., 8]
        >>> loss = TerminalNCELoss(encoder, temperature=0.1)
        >>> batch = TensorDict(
        ...     {
        ...         "anchor": {"point_cloud": torch.randn(B, N, 3)},
        ...         "positive": {"point_cloud": torch.randn(B, N, 3)},
        ...         "negatives": {"point_cloud": torch.randn(B, M, N, 3)},
        ...         "task_id": torch.tensor([0, 0, 1, 2]),
        ...     },
        ...     batch_size=[B],
        ... )
        >>> out = loss(batch)
        >>> sorted(out.keys())
        ['loss_nce', 'nce_accuracy', 'nce_neg_sim', 'nce_pos_sim']
        >>> out["loss_nce"].backward()
        >>> encoder[1].weight.grad is not None
        True

        State observations and in-batch negatives:

        >>> loss = TerminalNCELoss(nn.Linear(6, 8), in_batch_negatives=True)
        >>> loss.set_observation_key("state")
        >>> loss.in_keys
        [('anchor', 'state'), ('positive', 'state'), ('negatives', 'state'), 'task_id']
        >>> batch = TensorDict(
        ...     {
        ...         "anchor": {"state": torch.randn(B, 6)},
        ...         "positive": {"state": torch.randn(B, 6)},
        ...         "negatives": {"state": torch.randn(B, M, 6)},
        ...         "task_id": torch.tensor([0, 0, 1, 2]),
        ...     },
        ...     batch_size=[B],
        ... )
        >>> loss(batch)["loss_nce"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (change them with :meth:`~.set_keys`).

        Attributes:
            anchor (NestedKey): anchor observations ``[B, *obs_shape]``.
                Defaults to ``("anchor", "point_cloud")``.
            positive (NestedKey): positive observations ``[B, *obs_shape]``.
                Defaults to ``("positive", "point_cloud")``.
            negatives (NestedKey): the anchor's negatives ``[B, M, *obs_shape]``.
                Defaults to ``("negatives", "point_cloud")``.
            task_id (NestedKey): ``[B]`` integer task of the anchor/positive (read only with
                ``in_batch_negatives=True``). Defaults to ``"task_id"``.
            anchor_embedding (NestedKey): optional precomputed ``[B, D]`` anchor embedding.
                Defaults to ``("anchor", "z")``.
            positive_embedding (NestedKey): optional precomputed ``[B, D]`` positive embedding.
                Defaults to ``("positive", "z")``.
            negatives_embedding (NestedKey): optional precomputed ``[B, M, D]`` negatives
                embedding. Defaults to ``("negatives", "z")``.
        """

        anchor: NestedKey = ("anchor", "point_cloud")
        positive: NestedKey = ("positive", "point_cloud")
        negatives: NestedKey = ("negatives", "point_cloud")
        task_id: NestedKey = "task_id"
        anchor_embedding: NestedKey = ("anchor", "z")
        positive_embedding: NestedKey = ("positive", "z")
        negatives_embedding: NestedKey = ("negatives", "z")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        encoder: nn.Module,
        *,
        temperature: float = 0.1,
        in_batch_negatives: bool = False,
        symmetric: bool = True,
        normalize: bool = True,
        reduction: Literal["mean", "sum", "none"] = "mean",
        gather: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> None:
        if gather is not None and not callable(gather):
            raise InputTypeError(f"gather must be a callable or None, got {type(gather).__name__}.")
        temperature = check_number(temperature, "temperature", positive=True)
        super().__init__()
        self.encoder = encoder
        self.temperature = temperature
        self.in_batch_negatives = bool(in_batch_negatives)
        self.symmetric = bool(symmetric)
        self.normalize = bool(normalize)
        self.reduction = _check_reduction(reduction)
        self.gather = gather
        self.out_keys = ["loss_nce", "nce_accuracy", "nce_pos_sim", "nce_neg_sim"]

    def _build_in_keys(self) -> list[NestedKey]:
        keys = [self.tensor_keys.anchor, self.tensor_keys.positive, self.tensor_keys.negatives]
        if self.in_batch_negatives:
            keys.append(self.tensor_keys.task_id)
        return keys

    def set_observation_key(self, key: NestedKey) -> None:
        """Reads ``("anchor", key)``, ``("positive", key)`` and ``("negatives", key)``."""
        self.set_keys(
            anchor=_prefixed("anchor", key),
            positive=_prefixed("positive", key),
            negatives=_prefixed("negatives", key),
        )

    def _unit(self, z: torch.Tensor) -> torch.Tensor:
        return F.normalize(z, dim=-1) if self.normalize else z

    def _direction(
        self,
        query: torch.Tensor,
        key: torch.Tensor,
        negatives: torch.Tensor | None,
        others: torch.Tensor | None,
        others_valid: torch.Tensor | None,
    ) -> tuple[torch.Tensor, ...]:
        """Eq. 1 for one direction.

        Returns the per-row loss ``[B]``, the top-1 hits ``[B]``, the positive similarities
        ``[B]``, the negative similarities ``[B, K]`` (0 where masked) and their mask ``[B, K]``.
        """
        pos = (query * key).sum(-1)  # [B]
        neg, valid = [], []
        if negatives is not None:
            neg.append(torch.einsum("bd,bmd->bm", query, negatives))
            valid.append(torch.ones(neg[-1].shape, dtype=torch.bool, device=pos.device))
        if others is not None:
            neg.append(query @ others.transpose(0, 1))
            valid.append(others_valid)
        if neg:
            neg_sim, neg_valid = torch.cat(neg, -1), torch.cat(valid, -1)
        else:
            neg_sim = pos.new_zeros(pos.shape[0], 0)
            neg_valid = torch.zeros(neg_sim.shape, dtype=torch.bool, device=pos.device)
        logits = torch.cat([pos.unsqueeze(-1), neg_sim], -1) / self.temperature
        keep = torch.cat(
            [torch.ones(len(pos), 1, dtype=torch.bool, device=pos.device), neg_valid], -1
        )
        logits = logits.masked_fill(~keep, float("-inf"))
        row_loss = torch.logsumexp(logits, -1) - logits[:, 0]
        neg_best = torch.cat(
            [
                neg_sim.detach().masked_fill(~neg_valid, float("-inf")),
                pos.new_full((len(pos), 1), float("-inf")),
            ],
            -1,
        ).amax(-1)
        hit = pos.detach() > neg_best
        return row_loss, hit, pos.detach(), torch.where(neg_valid, neg_sim.detach(), 0.0), neg_valid

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes ``loss_nce`` (Eq. 2) and the retrieval metrics.

        Args:
            tensordict (TensorDictBase): the contrastive batch (see the class docstring).

        Returns:
            A ``TensorDict(batch_size=[])`` with ``loss_nce``, ``nce_accuracy``,
            ``nce_pos_sim`` and ``nce_neg_sim``.
        """
        self._check_not_empty(tensordict)
        h = self._embed(self.encoder, tensordict, "anchor", "anchor_embedding")
        self._check_not_empty(tensordict, h)
        p = self._embed(self.encoder, tensordict, "positive", "positive_embedding")
        n = self._embed(
            self.encoder,
            tensordict,
            "negatives",
            "negatives_embedding",
            required=not self.in_batch_negatives,
        )
        if h.shape != p.shape:
            raise InputError(
                f"anchor and positive embeddings differ in shape: {tuple(h.shape)} vs "
                f"{tuple(p.shape)}."
            )
        if n is not None and (
            n.ndim != h.ndim + 1 or n.shape[:-2] != h.shape[:-1] or n.shape[-1] != h.shape[-1]
        ):
            raise InputError(
                f"negatives embeddings must be [*B, M, D] for anchors [*B, D] = {tuple(h.shape)}, "
                f"got {tuple(n.shape)}."
            )
        if n is not None and n.shape[-2] == 0 and not self.in_batch_negatives:
            raise InputError(
                f"{type(self).__name__}: the negatives {self.tensor_keys.negatives!r} hold M=0 "
                "negatives per anchor and in_batch_negatives is off: InfoNCE needs negatives "
                "(the loss would be 0)."
            )
        if self.gather is not None:  # this process's rows -> the whole batch's
            h, p = self.gather(h), self.gather(p)
            n = None if n is None else self.gather(n)
        batch_shape, dim = h.shape[:-1], h.shape[-1]
        h, p = self._unit(h).reshape(-1, dim), self._unit(p).reshape(-1, dim)
        if n is not None:
            n = self._unit(n).reshape(h.shape[0], -1, dim)

        others_valid = None
        if self.in_batch_negatives:
            task = integer_ids(
                self._require(tensordict, "task_id"),
                repr(self.tensor_keys.task_id),
                owner=type(self).__name__,
            ).reshape(-1)
            if self.gather is not None:
                task = self.gather(task)
            if task.shape[0] != h.shape[0]:
                raise InputError(f"task_id has {task.shape[0]} entries for {h.shape[0]} anchors.")
            others_valid = task.unsqueeze(-1) != task.unsqueeze(0)  # same task -> masked out

        directions = [
            self._direction(h, p, n, p if self.in_batch_negatives else None, others_valid)
        ]
        if self.symmetric:
            directions.append(
                self._direction(p, h, n, h if self.in_batch_negatives else None, others_valid)
            )
        row_loss = torch.stack([d[0] for d in directions]).mean(0).reshape(batch_shape)
        hits = torch.cat([d[1] for d in directions])
        neg_sum = sum(d[3].sum() for d in directions)
        neg_count = sum(d[4].sum() for d in directions)
        return TensorDict(
            {
                # gathered rows: a per-row mask of this process's slice cannot apply to them
                "loss_nce": self._reduce_loss(
                    row_loss, tensordict if self.gather is None else None
                ),
                "nce_accuracy": hits.float().mean(),
                "nce_pos_sim": directions[0][2].mean(),
                "nce_neg_sim": neg_sum / neg_count.clamp_min(1),
            },
            batch_size=[],
        )
