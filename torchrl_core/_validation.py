"""Input checks shared by the public entry points (not public API).

Each check raises a :class:`TypeError` (wrong kind of value) or a :class:`ValueError` (right
kind, wrong value) whose message names the argument, what was given and what is accepted, so
that bad input fails at the entry point rather than deep inside torch.
"""

from __future__ import annotations

import math
import numbers
import operator
from typing import Any

import torch

from torchrl_core.errors import InputError, InputTypeError

__all__: list[str] = []


def _prefix(owner: str | None) -> str:
    return f"{owner}: " if owner else ""


def check_int(
    value: Any,
    name: str,
    *,
    minimum: int | None = None,
    maximum: int | None = None,
    owner: str | None = None,
) -> int:
    """``value`` as an ``int`` (Python or NumPy integer, not a bool or a float) in range."""
    if isinstance(value, bool):
        raise InputTypeError(f"{_prefix(owner)}{name} must be an integer, got the bool {value!r}.")
    try:
        number = operator.index(value)
    except TypeError:
        raise InputTypeError(
            f"{_prefix(owner)}{name} must be an integer, got {value!r} ({type(value).__name__})."
        ) from None
    if (minimum is not None and number < minimum) or (maximum is not None and number > maximum):
        if maximum is None:
            need = f">= {minimum}"
        elif minimum is None:
            need = f"<= {maximum}"
        else:
            need = f"in [{minimum}, {maximum}]"
        raise InputError(f"{_prefix(owner)}{name} must be an integer {need}, got {number}.")
    return number


def check_number(
    value: Any,
    name: str,
    *,
    minimum: float | None = None,
    positive: bool = False,
    owner: str | None = None,
) -> float:
    """``value`` as a finite ``float`` (not a bool), ``>= minimum`` and ``> 0`` if ``positive``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputTypeError(
            f"{_prefix(owner)}{name} must be a number, got {value!r} ({type(value).__name__})."
        )
    number = float(value)
    low = (minimum is not None and number < minimum) or (positive and number <= 0)
    if not math.isfinite(number) or low:
        need = " > 0" if positive else (f" >= {minimum}" if minimum is not None else "")
        raise InputError(f"{_prefix(owner)}{name} must be a finite number{need}, got {value!r}.")
    return number


def check_nested_key(key: Any, name: str, *, owner: str | None = None) -> Any:
    """A tensordict key: a non-empty string or a non-empty tuple of non-empty strings."""
    ok = (isinstance(key, str) and key != "") or (
        isinstance(key, tuple) and key and all(isinstance(k, str) and k for k in key)
    )
    if not ok:
        raise InputTypeError(
            f"{_prefix(owner)}{name} must be a tensordict key (a non-empty str or a tuple of "
            f"them, e.g. 'point_cloud' or ('next', 'point_cloud')), got {key!r}."
        )
    return key


def check_tensor(value: Any, name: str, *, owner: str | None = None) -> torch.Tensor:
    """``value`` must be a tensor with data (not on the ``"meta"`` device)."""
    if not isinstance(value, torch.Tensor):
        raise InputTypeError(
            f"{_prefix(owner)}{name} must be a torch.Tensor, got {type(value).__name__}."
        )
    if value.device.type == "meta":
        raise InputError(
            f"{_prefix(owner)}{name}: on the 'meta' device (a shape without data); "
            "materialise it on a real device first (e.g. .to_empty(device='cpu') and load "
            "its values)."
        )
    return value


def check_module_has_data(module: torch.nn.Module, name: str, *, owner: str | None = None) -> None:
    """Refuses a module whose parameters or buffers are on the ``"meta"`` device."""
    for tensor in (*module.parameters(), *module.buffers()):
        if tensor.device.type == "meta":
            raise InputError(
                f"{_prefix(owner)}{name} has parameters on the 'meta' device (no weights); "
                "load its weights (e.g. load_outcome_encoder) or move it with .to_empty()."
            )


def integer_ids(value: Any, name: str, *, owner: str | None = None) -> torch.Tensor:
    """Integer ids (task ids, episode ids) as an ``int64`` tensor.

    Accepts integer tensors and floating tensors holding whole numbers; refuses bools, complex
    numbers, NaN/inf and fractions, and tensors without data.
    """
    ids = check_tensor(value, name, owner=owner)
    if ids.dtype == torch.bool or ids.is_complex():
        raise InputTypeError(
            f"{_prefix(owner)}{name} must hold integer ids, got dtype {ids.dtype}."
        )
    if ids.is_floating_point():
        finite = torch.isfinite(ids)
        whole = finite & (ids == ids.round())
        if not bool(whole.all()):
            bad = ids[~whole].flatten()[:5].tolist()
            raise InputError(
                f"{_prefix(owner)}{name} must hold integer ids, got non-integer value(s) {bad} "
                f"(dtype {ids.dtype})."
            )
    return ids.to(torch.int64)


def run_encoder(
    encoder: Any, obs: torch.Tensor, what: str, *, owner: str | None = None
) -> torch.Tensor:
    """``encoder(obs)``; an error inside the encoder (typically a shape or dtype mismatch deep in
    torch) becomes a :class:`ValueError` (:class:`TypeError` for non-float input) that names the
    input, its shape and dtype; the original error is chained. Out-of-memory errors pass."""
    try:
        return encoder(obs)
    except torch.OutOfMemoryError:
        raise
    except (RuntimeError, NotImplementedError, IndexError) as err:
        cls = ValueError if obs.is_floating_point() else TypeError
        detail = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise cls(
            f"{_prefix(owner)}the encoder cannot read {what} of shape {tuple(obs.shape)} and "
            f"dtype {obs.dtype}: {detail}"
        ) from err
