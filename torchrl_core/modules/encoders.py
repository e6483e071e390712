"""Observation backbones: a DP3-style PointNet for point clouds and an MLP for flat states.

Both map an observation with any number of leading batch dimensions to a feature vector of size
``out_dim``; :class:`~torchrl_core.modules.OutcomeEncoder` projects that feature into the
outcome space.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torchrl.modules import MLP

from torchrl_core.errors import InputError

__all__ = ["PointNetEncoder", "StateEncoder"]


def _check_widths(name: str, widths: Sequence[int]) -> tuple[int, ...]:
    widths = tuple(int(w) for w in widths)
    if not widths or any(w <= 0 for w in widths):
        raise InputError(f"{name} must be a non-empty sequence of positive ints, got {widths}.")
    return widths


def _norm(width: int, use_layernorm: bool) -> nn.Module:
    return nn.LayerNorm(width) if use_layernorm else nn.Identity()


class PointNetEncoder(nn.Module):
    """DP3's lightweight PointNet: a shared per-point MLP, a max-pool, and a projection.

    Every point goes through ``Linear -> LayerNorm -> ReLU`` for each width of ``hidden_dims``;
    the per-point features are max-pooled over the point dimension (so the output does not depend
    on the order of the points) and projected by ``Linear(hidden_dims[-1], out_dim)`` followed by
    ``LayerNorm(out_dim)``. This is the encoder of 3D Diffusion Policy (Ze et al., 2024), without
    its optional robot-state branch.

    Args:
        in_channels: number of channels per point (3 for xyz).
        hidden_dims: widths of the per-point MLP.
        out_dim: size of the output feature.
        use_layernorm: whether to put a LayerNorm after every linear layer (DP3 does).

    Examples:
        >>> import torch
        >>> enc = PointNetEncoder(in_channels=3, hidden_dims=(32, 64), out_dim=128)
        >>> points = torch.randn(4, 2, 256, 3)  # [B, T, N, 3]
        >>> enc(points).shape
        torch.Size([4, 2, 128])
        >>> perm = torch.randperm(256)
        >>> torch.allclose(enc(points), enc(points[..., perm, :]), atol=1e-6)
        True
    """

    def __init__(
        self,
        in_channels: int = 3,
        hidden_dims: Sequence[int] = (64, 128, 256),
        out_dim: int = 256,
        use_layernorm: bool = True,
    ) -> None:
        super().__init__()
        hidden_dims = _check_widths("hidden_dims", hidden_dims)
        if in_channels <= 0 or out_dim <= 0:
            raise InputError(
                f"in_channels and out_dim must be positive, got {in_channels}, {out_dim}."
            )
        self.in_channels = int(in_channels)
        self.out_dim = int(out_dim)
        layers: list[nn.Module] = []
        for width_in, width in zip(
            (self.in_channels,) + hidden_dims[:-1], hidden_dims, strict=True
        ):
            layers += [nn.Linear(width_in, width), _norm(width, use_layernorm), nn.ReLU()]
        self.point_mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(
            nn.Linear(hidden_dims[-1], self.out_dim), _norm(self.out_dim, use_layernorm)
        )

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Encodes ``points`` of shape ``[..., N, C]`` into features of shape ``[..., out_dim]``."""
        if points.dim() < 2 or points.shape[-1] != self.in_channels or points.shape[-2] == 0:
            raise InputError(
                f"expected points of shape [..., N, {self.in_channels}] with N > 0, "
                f"got {tuple(points.shape)}."
            )
        features = self.point_mlp(points)
        # max, not amax: its backward scatters into the argmax (2.6x faster at 64x2x512x128 on
        # CPU) where amax's compares the whole tensor; the weight gradients are the same
        return self.projection(features.max(dim=-2).values)


class StateEncoder(nn.Module):
    """An MLP for flat state vectors (``Linear -> LayerNorm -> ReLU`` per hidden width).

    The last layer is a plain ``Linear(hidden_dims[-1], out_dim)`` (a :class:`torchrl.modules.MLP`).

    Args:
        in_dim: size of the state vector.
        hidden_dims: widths of the hidden layers.
        out_dim: size of the output feature.
        use_layernorm: whether to put a LayerNorm after every hidden linear layer.

    Examples:
        >>> import torch
        >>> enc = StateEncoder(in_dim=21, hidden_dims=(64, 64), out_dim=32)
        >>> enc(torch.randn(8, 3, 21)).shape
        torch.Size([8, 3, 32])
    """

    def __init__(
        self,
        in_dim: int,
        hidden_dims: Sequence[int] = (256, 256),
        out_dim: int = 256,
        use_layernorm: bool = True,
    ) -> None:
        super().__init__()
        hidden_dims = _check_widths("hidden_dims", hidden_dims)
        if in_dim <= 0 or out_dim <= 0:
            raise InputError(f"in_dim and out_dim must be positive, got {in_dim}, {out_dim}.")
        self.in_dim = int(in_dim)
        self.out_dim = int(out_dim)
        self.mlp = MLP(
            in_features=self.in_dim,
            out_features=self.out_dim,
            num_cells=list(hidden_dims),
            activation_class=nn.ReLU,
            norm_class=nn.LayerNorm if use_layernorm else None,
            norm_kwargs=[{"normalized_shape": w} for w in hidden_dims] if use_layernorm else None,
        )

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """Encodes ``state`` of shape ``[..., in_dim]`` into features of shape ``[..., out_dim]``."""
        if state.dim() < 1 or state.shape[-1] != self.in_dim:
            raise InputError(
                f"expected state of shape [..., {self.in_dim}], got {tuple(state.shape)}."
            )
        return self.mlp(state)
