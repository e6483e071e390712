"""A Diffusion-Policy-style temporal UNet over action chunks, conditioned by FiLM.

The network denoises (or, for flow/MeanFlow objectives, predicts a velocity for) an action chunk
``[B, H, A]``. Every residual block is ``Conv1d -> GroupNorm -> Mish`` twice, with a per-channel
scale and bias (FiLM) computed from the concatenation of the sinusoidal embedding(s) of the time
input(s) and a global condition vector (observation feature, optionally with CORE goal latents).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_core.errors import InputError

__all__ = ["UNET_PRESETS", "ConditionalUnet1D", "SinusoidalTimeEmbedding"]

#: ``down_dims`` presets: ``"cpu"`` is what fits 2 CPU threads, ``"paper"`` is DP3 / Diffusion
#: Policy's size (about 255M parameters, use it on a GPU).
UNET_PRESETS: dict[str, tuple[int, ...]] = {"cpu": (64, 128, 256), "paper": (512, 1024, 2048)}


class SinusoidalTimeEmbedding(nn.Module):
    """Sinusoidal embedding of a scalar time per sample, followed by ``Linear -> Mish -> Linear``.

    Args:
        dim: size of the embedding (even).
        time_scale: multiplier applied to the time before the embedding; use e.g. 1000 for
            continuous times in ``[0, 1]`` so that they span the same frequencies as integer
            diffusion steps.

    Examples:
        >>> import torch
        >>> emb = SinusoidalTimeEmbedding(16)
        >>> emb(torch.tensor([0.0, 3.0, 7.5])).shape
        torch.Size([3, 16])
    """

    def __init__(self, dim: int, time_scale: float = 1.0) -> None:
        super().__init__()
        if dim <= 0 or dim % 2:
            raise InputError(f"time embedding dim must be a positive even int, got {dim}.")
        self.dim = int(dim)
        self.time_scale = float(time_scale)
        half = self.dim // 2
        freqs = torch.exp(
            -math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1)
        )
        self.register_buffer("freqs", freqs, persistent=False)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """Embeds times ``t`` of shape ``[B]`` into ``[B, dim]``."""
        angles = (t.to(self.freqs.dtype) * self.time_scale)[:, None] * self.freqs[None, :]
        return self.mlp(torch.cat([angles.sin(), angles.cos()], dim=-1))


#: Longest sequence on which :class:`_SameConv1d` multiplies unfolded windows instead of calling
#: oneDNN. Measured on a 2-core AVX2 CPU, one thread, batch 64, kernel 5, forward + backward:
#: 2.2-3.6x faster at length 1, 1.4-2.1x at 2, 1.1-1.5x at 4, 0.9-1.1x at 8 (benchmarks/README.md).
_MATMUL_CONV_MAX_LENGTH = 4


class _SameConv1d(nn.Conv1d):
    """``nn.Conv1d`` with odd kernel and "same" padding, computed as one matmul on short CPU inputs.

    With horizon 4 the UNet's inner levels run at lengths 2 and 1, where oneDNN's direct
    convolution spends most of its time on set-up and on the zero padding. There, taps that can
    only ever meet padding are dropped (``min(k // 2, L - 1)`` on each side of the centre) and the
    rest is an unfold followed by a matmul, which is the same sum of products. Same parameters
    and state dict as ``nn.Conv1d``; other devices and longer inputs use ``nn.Conv1d`` itself.
    """

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int) -> None:
        if kernel_size % 2 == 0:
            raise InputError(f"kernel_size must be odd for 'same' padding, got {kernel_size}.")
        super().__init__(in_ch, out_ch, kernel_size, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        length = x.shape[-1]
        if x.device.type != "cpu" or length > _MATMUL_CONV_MAX_LENGTH:
            return super().forward(x)
        centre = self.kernel_size[0] // 2
        reach = min(centre, length - 1)
        weight = self.weight[..., centre - reach : centre + reach + 1]
        windows = F.pad(x, (reach, reach)).unfold(-1, 2 * reach + 1, 1)  # [N, C, L, taps]
        n = x.shape[0]
        cols = windows.permute(0, 2, 1, 3).reshape(n * length, -1)
        out = torch.addmm(self.bias, cols, weight.reshape(self.out_channels, -1).t())
        return out.reshape(n, length, self.out_channels).transpose(1, 2)


class _ConvBlock(nn.Sequential):
    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(
            _SameConv1d(in_ch, out_ch, kernel_size),
            nn.GroupNorm(n_groups, out_ch),
            nn.Mish(),
        )


class _FiLMResBlock(nn.Module):
    """Two conv blocks; the output of the first is modulated by ``scale * x + bias`` from cond."""

    def __init__(
        self, in_ch: int, out_ch: int, cond_dim: int, kernel_size: int, n_groups: int
    ) -> None:
        super().__init__()
        self.out_ch = out_ch
        self.block0 = _ConvBlock(in_ch, out_ch, kernel_size, n_groups)
        self.block1 = _ConvBlock(out_ch, out_ch, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_ch))
        self.residual = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block0(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block1(scale * h + bias)
        return h + self.residual(x)


def _match_length(x: torch.Tensor, length: int) -> torch.Tensor:
    """Crops or right-pads (replicating the last step) ``x [B, C, L]`` to ``length``."""
    if x.shape[-1] > length:
        return x[..., :length]
    if x.shape[-1] < length:
        return F.pad(x, (0, length - x.shape[-1]), mode="replicate")
    return x


class ConditionalUnet1D(nn.Module):
    """A 1D temporal UNet with FiLM conditioning (Diffusion Policy / DP3 / MP1 backbone).

    The chunk ``[B, H, A]`` is treated as ``A`` channels over ``H`` steps. For each width of
    ``down_dims`` there are two FiLM residual blocks and (except at the deepest level) a stride-2
    downsampling conv; two residual blocks sit in the middle; the up path mirrors the down path
    with skip connections and transposed-conv upsampling; a final conv block and a 1x1 conv map
    back to ``A`` channels. Any horizon ``H >= 1`` works: lengths that become odd after
    downsampling are cropped/padded back to the skip connection's length.

    The FiLM condition is ``cat[emb(t_1), ..., emb(t_k), global_cond]`` with one sinusoidal
    embedding (each ``time_embed_dim``) per time input: ``num_time_inputs=1`` for diffusion
    timesteps, ``2`` for MeanFlow's ``(r, t)``.

    Args:
        action_dim: ``A``, channels of the chunk.
        global_cond_dim: size of ``global_cond`` (may be 0: then pass ``None``).
        down_dims: channel widths of the levels, see :data:`UNET_PRESETS`.
        kernel_size: conv kernel size (odd).
        n_groups: GroupNorm groups; must divide every width of ``down_dims``.
        time_embed_dim: size of each time embedding.
        num_time_inputs: number of scalar time inputs per sample.
        time_scale: multiplier applied to the time inputs before the sinusoidal embedding.

    Examples:
        >>> import torch
        >>> net = ConditionalUnet1D(action_dim=4, global_cond_dim=32, down_dims=(16, 32, 64))
        >>> x = torch.randn(2, 16, 4)
        >>> net(x, torch.tensor([3, 10]), torch.randn(2, 32)).shape
        torch.Size([2, 16, 4])
        >>> mf = ConditionalUnet1D(4, 32, down_dims=(16, 32), num_time_inputs=2)
        >>> mf(torch.randn(2, 5, 4), torch.rand(2, 2), torch.randn(2, 32)).shape
        torch.Size([2, 5, 4])
    """

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        *,
        down_dims: Sequence[int] = UNET_PRESETS["cpu"],
        kernel_size: int = 5,
        n_groups: int = 8,
        time_embed_dim: int = 128,
        num_time_inputs: int = 1,
        time_scale: float = 1.0,
    ) -> None:
        super().__init__()
        down_dims = tuple(int(d) for d in down_dims)
        if action_dim <= 0 or global_cond_dim < 0:
            raise InputError(
                f"action_dim must be positive and global_cond_dim non-negative, got "
                f"{action_dim}, {global_cond_dim}."
            )
        if not down_dims or any(d <= 0 or d % n_groups for d in down_dims):
            raise InputError(
                f"down_dims must be non-empty positive multiples of n_groups={n_groups}, "
                f"got {down_dims}."
            )
        if kernel_size <= 0 or kernel_size % 2 == 0:
            raise InputError(f"kernel_size must be a positive odd int, got {kernel_size}.")
        if num_time_inputs <= 0:
            raise InputError(f"num_time_inputs must be positive, got {num_time_inputs}.")
        self.action_dim = int(action_dim)
        self.global_cond_dim = int(global_cond_dim)
        self.num_time_inputs = int(num_time_inputs)
        self.down_dims = down_dims
        self.time_embeds = nn.ModuleList(
            SinusoidalTimeEmbedding(time_embed_dim, time_scale) for _ in range(num_time_inputs)
        )
        cond_dim = num_time_inputs * time_embed_dim + self.global_cond_dim
        self.cond_dim = cond_dim

        def res(i: int, o: int) -> _FiLMResBlock:
            return _FiLMResBlock(i, o, cond_dim, kernel_size, n_groups)

        widths = (self.action_dim,) + down_dims
        n_levels = len(down_dims)
        self.down = nn.ModuleList()
        for level, (w_in, w_out) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            last = level == n_levels - 1
            self.down.append(
                nn.ModuleList(
                    [
                        res(w_in, w_out),
                        res(w_out, w_out),
                        nn.Identity() if last else nn.Conv1d(w_out, w_out, 3, stride=2, padding=1),
                    ]
                )
            )
        self.mid = nn.ModuleList([res(down_dims[-1], down_dims[-1]) for _ in range(2)])
        self.up = nn.ModuleList()
        for level in reversed(range(n_levels - 1)):
            # consumes the skip of level + 1 and upsamples back to the length of level ``level``
            w_skip, w_out = down_dims[level + 1], down_dims[level]
            self.up.append(
                nn.ModuleList(
                    [
                        res(2 * w_skip, w_out),
                        res(w_out, w_out),
                        nn.ConvTranspose1d(w_out, w_out, 4, stride=2, padding=1),
                    ]
                )
            )
        self.final = nn.Sequential(
            _ConvBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], self.action_dim, 1),
        )

    def _times(self, timestep: torch.Tensor | float | int, batch: int) -> torch.Tensor:
        t = torch.as_tensor(timestep)
        if t.dim() == 0:
            t = t.expand(batch)
        if t.dim() == 1 and self.num_time_inputs == 1:
            t = t[:, None]
        if t.dim() != 2 or t.shape[-1] != self.num_time_inputs or t.shape[0] not in (1, batch):
            expected = "[B]" if self.num_time_inputs == 1 else f"[B, {self.num_time_inputs}]"
            raise InputError(
                f"expected timestep of shape {expected} with B={batch}, got {tuple(t.shape)}."
            )
        return t.expand(batch, -1)

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor | float | int,
        global_cond: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Maps ``sample [B, H, A]``, ``timestep [B]`` / ``[B, k]`` (int or float) and
        ``global_cond [B, C]`` to an output of shape ``[B, H, A]``."""
        if sample.dim() != 3 or sample.shape[-1] != self.action_dim or sample.shape[1] == 0:
            raise InputError(
                f"expected sample of shape [B, H, {self.action_dim}], got {tuple(sample.shape)}."
            )
        batch = sample.shape[0]
        times = self._times(timestep, batch).to(sample.device)
        parts = [emb(times[:, i]) for i, emb in enumerate(self.time_embeds)]
        if self.global_cond_dim:
            if global_cond is None or global_cond.shape != (batch, self.global_cond_dim):
                got = None if global_cond is None else tuple(global_cond.shape)
                raise InputError(
                    f"expected global_cond of shape [{batch}, {self.global_cond_dim}], got {got}."
                )
            parts.append(global_cond.to(parts[0].dtype))
        cond = torch.cat(parts, dim=-1)

        x = sample.transpose(1, 2)
        skips: list[torch.Tensor] = []
        for block0, block1, downsample in self.down:
            x = block1(block0(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, cond)
        skips.pop(0)  # the full-resolution features feed no up level (as in Diffusion Policy)
        for block0, block1, upsample in self.up:
            skip = skips.pop()
            x = torch.cat([_match_length(x, skip.shape[-1]), skip], dim=1)
            x = upsample(block1(block0(x, cond), cond))
        x = _match_length(x, sample.shape[1])
        return self.final(x).transpose(1, 2)
