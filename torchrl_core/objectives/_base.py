"""Shared plumbing of the CORE Stage-I losses (keys, lazy ``in_keys``, embedding look-up)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives.common import LossModule

from torchrl_core._validation import check_tensor, run_encoder
from torchrl_core.errors import InputError, InputTypeError

__all__: list[str] = []

_REDUCTIONS = ("mean", "sum", "none")


def _check_reduction(reduction: str) -> str:
    if reduction not in _REDUCTIONS:
        raise InputError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}.")
    return reduction


def _prefixed(prefix: str, key: NestedKey) -> tuple[str, ...]:
    """``("anchor", key)`` for a string key, ``("anchor", *key)`` for a nested one."""
    if isinstance(key, str):
        return (prefix, key)
    return (prefix, *key)


class _CallableHead(nn.Module):
    """Wraps a head given as a callable so that it is an ``nn.Module`` of the loss.

    A bound method of an ``nn.Module`` (e.g. ``OutcomeHeads.time_to_goal``) registers its owner,
    so that the owner's parameters are listed by ``loss.parameters()``, move with ``loss.to()``
    and are saved in ``loss.state_dict()``. Any other callable is stored as is (no parameters).
    """

    def __init__(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> None:
        super().__init__()
        owner = getattr(fn, "__self__", None)
        if isinstance(owner, nn.Module) and hasattr(fn, "__name__"):
            self.owner = owner
            self._method = fn.__name__
            self._fn = None
        else:
            self.owner = None
            self._method = None
            self._fn = fn

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if self._fn is not None:
            return self._fn(z)
        return getattr(self.owner, self._method)(z)

    def extra_repr(self) -> str:
        return f"method={self._method!r}" if self._fn is None else f"fn={self._fn!r}"


def _as_module(head: nn.Module | Callable[[torch.Tensor], torch.Tensor], name: str) -> nn.Module:
    if isinstance(head, nn.Module):
        return head
    if not callable(head):
        raise InputTypeError(
            f"{name} must be an nn.Module or a callable, got {type(head).__name__}."
        )
    return _CallableHead(head)


class _OutcomeLoss(LossModule):
    """Base of the Stage-I losses: non-functional, lazy ``in_keys``, helpful key errors.

    The networks are held as ordinary sub-modules (not through ``convert_to_functional``): the
    loss trains the very parameters of the encoder it is given, so the encoder can be shared with
    a policy (auxiliary representation loss) and ``loss.parameters()`` are the encoder's own.
    ``get_stateful_net("encoder")`` returns the encoder itself.
    """

    def __init__(self) -> None:
        super().__init__()
        self._in_keys = None

    @property
    def functional(self) -> bool:
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _build_in_keys(self) -> list[NestedKey]:
        raise NotImplementedError

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            keys: list[NestedKey] = []
            for key in self._build_in_keys():
                if key not in keys:
                    keys.append(key)
            self._in_keys = keys
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None  # invalidate the cached in_keys

    def reduction_size(self, tensordict: TensorDictBase) -> int:
        """How many terms ``reduction="mean"`` averages over in ``tensordict`` (here: its rows).

        Data-parallel training splits a batch into slices whose means must be weighed by their
        share of these terms (:class:`~torchrl_core.pipeline.distributed.DistributedContext`);
        a loss whose mean runs over something else (valid steps, valid rows) says so here.
        """
        return int(tensordict.batch_size.numel())

    def _missing(self, name: str, alternative: str | None = None) -> KeyError:
        key = getattr(self.tensor_keys, name)
        msg = f"{type(self).__name__}: the input tensordict has no entry {key!r} (key {name!r})"
        if alternative is not None:
            msg += f" nor the precomputed embedding {getattr(self.tensor_keys, alternative)!r}"
        msg += f". If your data stores it elsewhere, call `loss.set_keys({name}=<key>)`"
        if alternative is not None:
            msg += f" (or `set_keys({alternative}=<key>)`)"
        return KeyError(msg + ".")

    def _require(self, tensordict: TensorDictBase, name: str) -> torch.Tensor:
        value = tensordict.get(getattr(self.tensor_keys, name), default=None)
        if value is None:
            raise self._missing(name)
        return value

    def _check_not_empty(
        self, tensordict: TensorDictBase, rows: torch.Tensor | None = None
    ) -> None:
        """Refuses an empty batch (no row to average over: the loss would be NaN or fail).

        ``rows``, if given, is a per-row tensor ``[*B, ...]`` checked too (for a tensordict
        without batch dimensions).
        """
        shape = tensordict.batch_size if rows is None else rows.shape[:-1]
        if tensordict.batch_size.numel() == 0 or shape.numel() == 0:
            raise InputError(
                f"{type(self).__name__}: the batch is empty (batch size "
                f"{tuple(tensordict.batch_size)}, rows {tuple(shape)}); a loss needs at least "
                "one row."
            )

    def _embed(
        self,
        encoder: nn.Module,
        tensordict: TensorDictBase,
        observation: str,
        embedding: str,
        *,
        required: bool = True,
    ) -> torch.Tensor | None:
        """The precomputed embedding if present, else ``encoder(observation)``."""
        z = tensordict.get(getattr(self.tensor_keys, embedding), default=None)
        if z is not None:
            return z
        key = getattr(self.tensor_keys, observation)
        obs = tensordict.get(key, default=None)
        if obs is None:
            if not required:
                return None
            raise self._missing(observation, embedding)
        check_tensor(obs, repr(key), owner=type(self).__name__)
        return run_encoder(encoder, obs, repr(key), owner=type(self).__name__)
