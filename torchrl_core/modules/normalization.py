"""Per-dimension min/max normalisation to ``[-1, 1]`` stored in ``state_dict`` (checkpointed)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_core.errors import InputError, RunError, UnknownKeyError

__all__ = ["ObsActionNormalizer", "RangeNormalizer"]


class RangeNormalizer(nn.Module):
    """Maps each of the last ``D`` dimensions linearly from its fitted ``[min, max]`` to ``[-1, 1]``.

    This is Diffusion Policy's ``"limits"`` mode: ``normalize(x) = x * scale + offset`` with
    ``scale = 2 / (max - min)`` and ``offset = -1 - min * scale``. Dimensions whose range is below
    ``range_eps`` are not scaled (``scale = 1``) and are shifted so that their value maps to 0.
    The statistics are registered buffers (``offset``, ``scale``, ``fitted``), so they are saved
    with the ``state_dict`` and restored by ``load_state_dict`` without refitting; a normaliser
    created without ``dim`` adopts the stored size at load time.

    Args:
        dim: number of dimensions ``D``, or ``None`` to take it from :meth:`fit` / the checkpoint.
        range_eps: ranges below this are treated as constant.

    Examples:
        >>> import torch
        >>> norm = RangeNormalizer().fit(torch.tensor([[0.0, 5.0], [2.0, 5.0], [4.0, 5.0]]))
        >>> norm.normalize(torch.tensor([[0.0, 5.0], [4.0, 5.0]]))
        tensor([[-1.,  0.],
                [ 1.,  0.]])
        >>> x = torch.randn(3, 7, 2)
        >>> torch.allclose(norm.unnormalize(norm.normalize(x)), x, atol=1e-6)
        True
        >>> fresh = RangeNormalizer()
        >>> _ = fresh.load_state_dict(norm.state_dict())
        >>> torch.equal(fresh.scale, norm.scale)
        True
    """

    offset: torch.Tensor
    scale: torch.Tensor
    fitted: torch.Tensor

    def __init__(self, dim: int | None = None, *, range_eps: float = 1e-4) -> None:
        super().__init__()
        if dim is not None and dim <= 0:
            raise InputError(f"dim must be positive or None, got {dim}.")
        self.range_eps = float(range_eps)
        size = 0 if dim is None else int(dim)
        self.register_buffer("offset", torch.zeros(size))
        self.register_buffer("scale", torch.ones(size))
        self.register_buffer("fitted", torch.tensor(False))

    @property
    def dim(self) -> int | None:
        """The number of normalised dimensions, ``None`` before fitting when not given."""
        return int(self.offset.numel()) or None

    @torch.no_grad()
    def fit(
        self, x: torch.Tensor, *, require_range: bool = False, name: str = "the data"
    ) -> RangeNormalizer:
        """Fits min/max over all leading dimensions of ``x [..., D]``; returns ``self``.

        With ``require_range``, a dimension of (near) zero range is a ``ValueError`` naming
        ``name`` and the dimension (for a point cloud, the axis: 0 = x, 1 = y, 2 = z), instead
        of a dimension left unscaled.
        """
        if x.dim() < 1 or x.shape[-1] == 0 or x.numel() == 0:
            raise InputError(f"cannot fit a RangeNormalizer on {name}, shape {tuple(x.shape)}.")
        if self.dim is not None and x.shape[-1] != self.dim:
            raise InputError(
                f"expected {name} with {self.dim} dims per vector, got shape {tuple(x.shape)}."
            )
        flat = x.detach().reshape(-1, x.shape[-1]).to(torch.float64)
        if not torch.isfinite(flat).all():
            bad = int((~torch.isfinite(flat)).any(-1).sum())
            raise InputError(
                f"cannot fit a RangeNormalizer on {name} (shape {tuple(x.shape)}): {bad} of its "
                "vectors hold NaN or inf values."
            )
        low, high = flat.amin(dim=0), flat.amax(dim=0)
        span = high - low
        constant = span < self.range_eps
        if require_range and bool(constant.any()):
            raise InputError(
                f"{name} (shape {tuple(x.shape)}) has dimensions of zero range: "
                f"{constant.nonzero().flatten().tolist()} (0 = x, 1 = y, 2 = z for a point "
                f"cloud), each within {self.range_eps} of a constant. Check the crop box and "
                "the data."
            )
        scale = torch.where(constant, torch.ones_like(span), 2.0 / span.clamp_min(self.range_eps))
        offset = torch.where(constant, -low, -1.0 - low * scale)
        device = self.offset.device
        self.offset = offset.to(device=device, dtype=torch.float32)
        self.scale = scale.to(device=device, dtype=torch.float32)
        self.fitted = torch.tensor(True, device=device)
        return self

    def _check(self, x: torch.Tensor) -> None:
        if not bool(self.fitted):
            raise RunError("RangeNormalizer is not fitted: call fit(x) or load a state_dict.")
        if x.dim() < 1 or x.shape[-1] != self.offset.numel():
            raise InputError(
                f"expected a tensor of shape [..., {self.offset.numel()}], got {tuple(x.shape)}."
            )

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Maps ``x [..., D]`` into ``[-1, 1]`` (for data within the fitted range)."""
        self._check(x)
        return (x * self.scale + self.offset).to(x.dtype)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Inverts :meth:`normalize`."""
        self._check(x)
        return ((x - self.offset) / self.scale).to(x.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`normalize`."""
        return self.normalize(x)

    def _load_from_state_dict(
        self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any
    ) -> None:
        # an un-sized normaliser adopts the checkpoint's size (a sized one reports a mismatch)
        if self.offset.numel() == 0:
            for name in ("offset", "scale"):
                stored = state_dict.get(prefix + name)
                if stored is not None:
                    device = getattr(self, name).device
                    setattr(self, name, torch.empty_like(stored, device=device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, fitted={bool(self.fitted)}"


def _module_name(key: str | tuple[str, ...]) -> str:
    name = key if isinstance(key, str) else "/".join(key)
    if not name or "." in name:
        raise InputError(f"normaliser keys must be non-empty and contain no '.', got {key!r}.")
    return name


def _td_key(name: str) -> str | tuple[str, ...]:
    return tuple(name.split("/")) if "/" in name else name


class ObsActionNormalizer(nn.Module):
    """A :class:`RangeNormalizer` per TensorDict key (observations and the action).

    Nested keys ``("a", "b")`` are stored under the module name ``"a/b"``. The normalisers are
    saved in the ``state_dict``; an empty ``ObsActionNormalizer`` loads any checkpoint.

    Args:
        action_key: the key used by :meth:`normalize_action` / :meth:`unnormalize_action`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(
        ...     {"agent_pos": torch.randn(100, 2, 9), "action": torch.rand(100, 16, 4) * 3},
        ...     batch_size=[100],
        ... )
        >>> norm = ObsActionNormalizer().fit(td, ["agent_pos", "action"])
        >>> out = norm.normalize(td)
        >>> bool(out["action"].min() >= -1 - 1e-6 and out["action"].max() <= 1 + 1e-6)
        True
        >>> torch.allclose(norm.unnormalize_action(out["action"]), td["action"], atol=1e-5)
        True
    """

    def __init__(self, action_key: str | tuple[str, ...] = "action") -> None:
        super().__init__()
        self.action_key = action_key
        self.normalizers = nn.ModuleDict()

    @property
    def fitted_keys(self) -> list[str | tuple[str, ...]]:
        """The fitted keys."""
        return [_td_key(name) for name in self.normalizers]

    def fit(
        self,
        tensordict: TensorDictBase,
        keys: Iterable[str | tuple[str, ...]],
        *,
        require_range: Iterable[str | tuple[str, ...]] = (),
    ) -> ObsActionNormalizer:
        """Fits one normaliser per key on ``tensordict[key]`` (over all leading dims).

        A point cloud ``[..., N, 3]`` gets one range per axis (x, y, z) over every point of
        every frame, as DP3's normaliser. Keys in ``require_range`` must vary along every
        dimension: a constant axis (e.g. a cloud flattened onto one plane by a bad crop) is a
        ``ValueError`` naming the key and the axis, instead of a silently unscaled input.
        Other keys may hold constant dimensions (padding), which are only centred.
        """
        strict = {_module_name(k) for k in require_range}
        for key in keys:
            name = _module_name(key)
            norm = RangeNormalizer().fit(
                tensordict.get(key), require_range=name in strict, name=f"{key!r}"
            )
            self.normalizers[name] = norm
        return self

    def __getitem__(self, key: str | tuple[str, ...]) -> RangeNormalizer:
        name = _module_name(key)
        if name not in self.normalizers:
            raise UnknownKeyError(
                f"no normaliser fitted for {key!r}; fitted keys: {self.fitted_keys}."
            )
        return self.normalizers[name]

    def normalize(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Returns a shallow copy of ``tensordict`` with every fitted key that is present
        normalised."""
        out = tensordict.copy()
        for name, norm in self.normalizers.items():
            key = _td_key(name)
            if key in tensordict.keys(include_nested=True):
                out.set(key, norm.normalize(tensordict.get(key)))
        return out

    def unnormalize(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Inverts :meth:`normalize`."""
        out = tensordict.copy()
        for name, norm in self.normalizers.items():
            key = _td_key(name)
            if key in tensordict.keys(include_nested=True):
                out.set(key, norm.unnormalize(tensordict.get(key)))
        return out

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        """Normalises an action tensor with the ``action_key`` normaliser."""
        return self[self.action_key].normalize(action)

    def unnormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        """Maps a normalised action (e.g. a sampled chunk) back to the environment's range."""
        return self[self.action_key].unnormalize(action)

    def _load_from_state_dict(
        self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any
    ) -> None:
        # create the normalisers a checkpoint holds, so that they are loaded (not refitted)
        head = prefix + "normalizers."
        for full_key in state_dict:
            if full_key.startswith(head):
                name = full_key[len(head) :].split(".", 1)[0]
                if name not in self.normalizers:
                    self.normalizers[name] = RangeNormalizer()
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
