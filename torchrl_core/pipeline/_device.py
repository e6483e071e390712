"""The ``device`` option of the training loops: check its spelling, resolve it, move and save.

A config stores the device as a string (it goes to JSON). Its spelling is checked when the config
is built (:func:`check_device_name`), so a study config naming ``"cuda"`` still loads on a
CPU-only machine; whether the device exists is checked when a run starts (:func:`resolve_device`).
Files are always written with CPU tensors (:func:`to_cpu`), so that they load anywhere.
"""

from __future__ import annotations

import re
from typing import Any

import torch

from torchrl_core.errors import InputError, RunError

__all__ = [
    "ACCEPTED_DEVICES",
    "check_device_name",
    "resolve_device",
    "rng_states",
    "set_rng_states",
    "to_cpu",
]

ACCEPTED_DEVICES = ("cpu", "cuda", "cuda:N", "mps")
_DEVICE_NAME = re.compile(r"(cpu|cuda(:\d+)?|mps)")


def check_device_name(device: Any) -> str:
    """``device`` as a canonical string; raises :class:`ValueError` on anything else.

    Examples:
        >>> check_device_name("cuda:1"), check_device_name(torch.device("cpu"))
        ('cuda:1', 'cpu')
        >>> check_device_name("gpu")
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: unknown device 'gpu'; accepted values: 'cpu', 'cuda', 'cuda:N' (N a GPU index, e.g. 'cuda:0') or 'mps'.
    """
    name = str(device) if isinstance(device, torch.device) else device
    if not isinstance(name, str) or not _DEVICE_NAME.fullmatch(name.strip().lower()):
        raise InputError(
            f"unknown device {device!r}; accepted values: 'cpu', 'cuda', 'cuda:N' (N a GPU "
            "index, e.g. 'cuda:0') or 'mps'."
        )
    return name.strip().lower()


def resolve_device(device: Any) -> torch.device:
    """The :class:`torch.device` of ``device``, checked against this machine.

    ``"cuda"`` becomes ``cuda:<current device>`` (an explicit index, so that device comparisons
    hold).

    Raises:
        ValueError: a misspelt device, or a GPU index this machine does not have.
        RuntimeError: CUDA (or MPS) is requested but this torch build or machine has none.

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    name = check_device_name(device)
    resolved = torch.device(name)
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise RunError(
                f"device={name!r} asks for CUDA, but torch.cuda.is_available() is False on this "
                f"machine (torch {torch.__version__}, built "
                + (f"with CUDA {torch.version.cuda}" if torch.version.cuda else "without CUDA")
                + "): use device='cpu' (CLI: --device cpu), or install a CUDA build of torch on a "
                "machine with an NVIDIA GPU."
            )
        count = torch.cuda.device_count()
        if resolved.index is None:
            resolved = torch.device("cuda", torch.cuda.current_device())
        elif resolved.index >= count:
            raise InputError(
                f"device={name!r}: this machine has {count} CUDA device(s), cuda:0 to "
                f"cuda:{count - 1}."
            )
    elif resolved.type == "mps" and not torch.backends.mps.is_available():
        raise RunError(
            f"device={name!r} asks for Apple's MPS, but torch.backends.mps.is_available() is "
            "False on this machine: use device='cpu' (CLI: --device cpu)."
        )
    return resolved


def to_cpu(obj: Any) -> Any:
    """``obj`` with every tensor (in nested dicts, lists and tuples) on the CPU.

    CPU tensors are returned as they are (no copy), so a CPU run saves exactly what it did before.
    """
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu() if obj.device.type != "cpu" else obj
    if isinstance(obj, dict):
        return type(obj)((k, to_cpu(v)) for k, v in obj.items())
    if isinstance(obj, (list, tuple)) and not hasattr(obj, "_fields"):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


def rng_states(device: torch.device) -> dict[str, Any]:
    """The RNG states a checkpoint keeps: the CPU one and, on CUDA, the device's own."""
    return {
        "torch_rng": torch.get_rng_state(),
        "cuda_rng": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
    }


def set_rng_states(state: dict[str, Any], device: torch.device) -> None:
    """Restores :func:`rng_states`; a CUDA state is used only when resuming on CUDA (a run that
    moves between devices cannot replay the same random numbers anyway)."""
    torch.set_rng_state(state["torch_rng"])
    if device.type == "cuda" and state.get("cuda_rng") is not None:
        torch.cuda.set_rng_state(state["cuda_rng"], device)
