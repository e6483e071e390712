"""Helpers shared by the transforms of :mod:`torchrl_core.transforms` (not public API)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase

from torchrl_core.errors import InputError, InputTypeError
from torchrl_core.tasks import ALL_TASKS, task_id

__all__: list[str] = []


def _key_str(key: NestedKey) -> str:
    return repr(key)


def available_keys(tensordict: TensorDictBase) -> list[str]:
    """The leaf keys of ``tensordict`` as sorted strings, for error messages."""
    return sorted(_key_str(k) for k in tensordict.keys(include_nested=True, leaves_only=True))


def missing_key_error(owner: str, key: NestedKey, tensordict: TensorDictBase) -> KeyError:
    """A :class:`KeyError` that names the missing ``key`` and the keys that are there."""
    return KeyError(
        f"{owner}: key {key!r} not found in the tensordict (batch size "
        f"{tuple(tensordict.batch_size)}); available keys: {', '.join(available_keys(tensordict))}."
    )


def module_device_dtype(module: torch.nn.Module) -> tuple[torch.device | None, torch.dtype | None]:
    """Device and floating dtype of the first parameter (or buffer) of ``module``."""
    for tensor in module.parameters():
        return tensor.device, tensor.dtype
    for tensor in module.buffers():
        return tensor.device, tensor.dtype if tensor.is_floating_point() else None
    return None, None


def reset_mask(tensordict: TensorDictBase | None, batch_size: torch.Size) -> torch.Tensor:
    """Boolean ``[*batch_size]`` mask of the entries being reset (all when no ``"_reset"``)."""
    reset = None if tensordict is None else tensordict.get("_reset", None)
    if reset is None:
        return torch.ones(batch_size, dtype=torch.bool)
    reset = reset.to(torch.bool).cpu()
    if reset.ndim > len(batch_size):
        reset = reset.flatten(len(batch_size), -1).any(-1)
    return reset.expand(batch_size)


def per_entry(value: torch.Tensor, batch_size: torch.Size, what: str, owner: str) -> torch.Tensor:
    """``value`` as a ``[*batch_size]`` tensor: accepts ``[*batch_size]``, ``[*batch_size, 1]``
    or one value for the whole batch."""
    batch_size = torch.Size(batch_size)
    if value.shape == batch_size:
        return value
    if value.shape == (*batch_size, 1):
        return value.squeeze(-1)
    if value.numel() == 1:
        return value.reshape(()).expand(batch_size)
    raise InputError(
        f"{owner}: {what} has shape {tuple(value.shape)}; expected {tuple(batch_size)} (one per "
        f"entry of the tensordict), {(*batch_size, 1)} or a single value."
    )


def task_table(
    entries: Mapping[Any, torch.Tensor] | Mapping[Any, str], owner: str
) -> tuple[list[int], list[Any]]:
    """Sorted ``(task_ids, values)`` of a ``{task: value}`` mapping whose keys are task ids
    (``int``) or Meta-World task names (resolved with :func:`torchrl_core.tasks.task_id`)."""
    if not entries:
        raise InputError(f"{owner}: the mapping of tasks is empty.")
    resolved: dict[int, Any] = {}
    for key, value in entries.items():
        if isinstance(key, torch.Tensor) and key.numel() == 1:
            key = key.item()
        if isinstance(key, str):
            tid = task_id(key)
        elif isinstance(key, int) and not isinstance(key, bool):
            tid = int(key)
        else:
            raise InputTypeError(
                f"{owner}: task keys must be int task ids or task names, got {key!r} "
                f"({type(key).__name__})."
            )
        if tid in resolved:
            raise InputError(f"{owner}: task id {tid} appears twice (key {key!r}).")
        resolved[tid] = value
    ids = sorted(resolved)
    return ids, [resolved[i] for i in ids]


def describe_task_ids(ids: list[int]) -> str:
    """``"18 (drawer-open-v3), 35 (push-v3)"``: ids with their Meta-World names when known."""
    return ", ".join(f"{i} ({ALL_TASKS[i]})" if 0 <= i < len(ALL_TASKS) else str(i) for i in ids)
