"""``z_t = f_phi(O_t)``: the frozen outcome encoder as a TorchRL transform (CORE Stage III)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from torchrl_core._validation import (
    check_module_has_data,
    check_nested_key,
    check_tensor,
    run_encoder,
)
from torchrl_core.errors import InputError, InputTypeError, UnknownKeyError
from torchrl_core.transforms._utils import missing_key_error, module_device_dtype

__all__ = ["OutcomeEmbeddingTransform"]


class OutcomeEmbeddingTransform(Transform):
    """Writes the outcome embedding ``z_t = f_phi(O_t)`` of an observation (paper Eq. 6).

    The encoder (e.g. an :class:`~torchrl_core.modules.OutcomeEncoder` from
    :func:`~torchrl_core.modules.load_outcome_encoder`) is frozen: it is put in eval mode (and
    kept there by :meth:`train`), its parameters get ``requires_grad=False`` and it runs under
    :func:`torch.no_grad`. It reads ``in_key`` of shape ``[*batch, *obs_shape]`` for any batch
    shape (``[]``, ``[B]``, ``[B, T]``, a batched env's ``[N]``...) and writes ``out_key`` of
    shape ``[*batch, D]`` (float32). Inputs are moved to the device of the encoder's parameters
    and the result back to the input's device.

    The same transform serves every place ``z_t`` is needed:

    - in a :class:`~torchrl.envs.TransformedEnv` (also inside a ``SerialEnv``/``ParallelEnv``
      worker; the transform pickles), at every step and reset; ``z_t`` is registered in the
      observation spec as ``Unbounded([*batch, D], float32)``;
    - as a replay-buffer transform at sample time (``rb.append_transform(t)``): the root and, when
      present, the ``"next"`` entry are encoded;
    - at write time (``rb.append_transform(t, invert=True)``): ``z_t`` is computed once per
      stored transition and cached in the storage, so sampling costs no encoder call.

    .. note:: a :class:`~torchrl.envs.TransformedEnv` moves its transforms to the env's device:
        inside an env the encoder runs where the env lives. To run it elsewhere, use it as a
        replay-buffer transform.

    Args:
        encoder: module mapping ``[n, *obs_shape]`` to ``[n, D]``.
        in_keys: observation key(s) to encode: a str or a sequence of keys (write a nested key
            as a tuple inside the sequence, e.g. ``[("agents", "point_cloud")]``).
        out_keys: key(s) written, one per in_key.

    Keyword Args:
        embed_dim: ``D``; defaults to ``encoder.embed_dim``. A value that disagrees with the
            encoder's ``embed_dim`` or with what the encoder returns raises a
            :class:`ValueError`.
        batch_chunk: encode at most this many observations per encoder call (bounds the
            memory of large replay-buffer batches); ``None`` encodes all at once.

    Raises:
        KeyError: an in_key is missing from the tensordict or the observation spec (the message
            lists the available keys).
        ValueError: the encoder's output size differs from ``embed_dim`` (the spec's size).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_core.modules import encoder_preset
        >>> f_phi = encoder_preset("cpu").build_encoder()
        >>> t = OutcomeEmbeddingTransform(f_phi, in_keys=["point_cloud"], out_keys=["z_t"])
        >>> td = TensorDict(
        ...     {"point_cloud": torch.randn(4, 2, 128, 3),
        ...      "next": {"point_cloud": torch.randn(4, 2, 128, 3)}},
        ...     batch_size=[4, 2],
        ... )
        >>> td = t(td)
        >>> td["z_t"].shape, td["next", "z_t"].shape
        (torch.Size([4, 2, 64]), torch.Size([4, 2, 64]))
        >>> torch.allclose(td["z_t"].norm(dim=-1), torch.ones(4, 2))
        True

        In an environment:

        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_core.envs import make_metaworld_env
        >>> base = make_metaworld_env("reach", obs=("point_cloud", "agent_pos"), num_points=64,
        ...                           image_size=64)
        >>> env = TransformedEnv(base, OutcomeEmbeddingTransform(f_phi))
        >>> check_env_specs(env)
        >>> env.rollout(3)["next", "z_t"].shape
        torch.Size([3, 64])
        >>> env.close()

        Cached at write time in a replay buffer:

        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
        >>> _ = rb.append_transform(OutcomeEmbeddingTransform(f_phi), invert=True)
        >>> _ = rb.extend(td.reshape(-1))
        >>> rb.storage[:]["z_t"].shape
        torch.Size([8, 64])
    """

    def __init__(
        self,
        encoder: nn.Module,
        in_keys: Sequence[NestedKey] | NestedKey = ("point_cloud",),
        out_keys: Sequence[NestedKey] | NestedKey = ("z_t",),
        *,
        embed_dim: int | None = None,
        batch_chunk: int | None = None,
    ) -> None:
        owner = type(self).__name__
        for name, keys in (("in_keys", in_keys), ("out_keys", out_keys)):
            if not isinstance(keys, (str, Sequence)):
                raise InputTypeError(
                    f"{owner}: {name} must be a key or a sequence of keys, got {keys!r}."
                )
        in_keys = [in_keys] if isinstance(in_keys, str) else list(in_keys)
        out_keys = [out_keys] if isinstance(out_keys, str) else list(out_keys)
        for key in (*in_keys, *out_keys):
            check_nested_key(key, "each of in_keys and out_keys", owner=owner)
        if not in_keys:
            raise InputError("OutcomeEmbeddingTransform needs at least one in_key.")
        if len(in_keys) != len(out_keys):
            raise InputError(
                f"in_keys and out_keys must have the same length, got {in_keys} and {out_keys}."
            )
        if not isinstance(encoder, nn.Module):
            raise InputTypeError(
                f"encoder must be a torch.nn.Module, got {type(encoder).__name__}."
            )
        check_module_has_data(encoder, "the encoder", owner=owner)
        encoder_dim = getattr(encoder, "embed_dim", None)
        if embed_dim is None:
            if encoder_dim is None:
                raise InputError(
                    "embed_dim was not given and the encoder has no `embed_dim` attribute; pass "
                    "embed_dim=D (the size of the encoder's output)."
                )
            embed_dim = encoder_dim
        if isinstance(embed_dim, bool) or not isinstance(embed_dim, int) or embed_dim <= 0:
            raise InputError(f"embed_dim must be a positive int, got {embed_dim!r}.")
        if encoder_dim is not None and int(encoder_dim) != embed_dim:
            raise InputError(
                f"embed_dim={embed_dim} disagrees with the encoder's embed_dim={encoder_dim}."
            )
        if batch_chunk is not None and (
            isinstance(batch_chunk, bool) or not isinstance(batch_chunk, int) or batch_chunk <= 0
        ):
            raise InputError(f"batch_chunk must be a positive int or None, got {batch_chunk!r}.")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        encoder.eval()
        encoder.requires_grad_(False)
        self.encoder = encoder
        self.embed_dim = int(embed_dim)
        self.batch_chunk = batch_chunk

    def train(self, mode: bool = True) -> OutcomeEmbeddingTransform:
        """Sets the transform's mode; the frozen encoder always stays in eval mode."""
        super().train(mode)
        self.encoder.eval()
        return self

    # ------------------------------------------------------------------------------ encoding

    @torch.no_grad()
    def encode(
        self, obs: torch.Tensor, batch_dims: int, *, what: str = "observations"
    ) -> torch.Tensor:
        """``[*batch, *obs_shape]`` (``batch_dims`` leading dims) -> ``[*batch, D]`` float32."""
        batch_shape, obs_shape = obs.shape[:batch_dims], obs.shape[batch_dims:]
        flat = obs.reshape(-1, *obs_shape)
        z = self._run_encoder(flat, what)
        self._check_output(z, flat.shape[0], obs_shape)
        return z.to(device=obs.device, dtype=torch.float32).reshape(*batch_shape, self.embed_dim)

    def _run_encoder(self, flat: torch.Tensor, what: str = "observations") -> torch.Tensor:
        device, dtype = module_device_dtype(self.encoder)
        if device is not None and flat.device != device:
            flat = flat.to(device)
        if dtype is not None and flat.is_floating_point() and flat.dtype != dtype:
            flat = flat.to(dtype)
        owner = type(self).__name__
        if self.batch_chunk is None or flat.shape[0] <= self.batch_chunk:
            return run_encoder(self.encoder, flat, what, owner=owner)
        parts = flat.split(self.batch_chunk)
        return torch.cat([run_encoder(self.encoder, part, what, owner=owner) for part in parts])

    def _check_output(self, z: torch.Tensor, n: int, obs_shape: torch.Size) -> None:
        if z.ndim != 2 or z.shape[0] != n or z.shape[-1] != self.embed_dim:
            raise InputError(
                f"the encoder returned shape {tuple(z.shape)} for {n} observations of shape "
                f"{tuple(obs_shape)}; expected ({n}, {self.embed_dim}) (embed_dim="
                f"{self.embed_dim}, the size registered in the observation spec)."
            )

    def _encode_td(self, tensordict: TensorDictBase, strict: bool) -> dict:
        """The embeddings ``{out_key: z}`` of ``tensordict``'s in_keys (nothing is written)."""
        out = {}
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            value = tensordict.get(in_key, None)
            if value is None:
                if strict and not self.missing_tolerance:
                    raise missing_key_error(type(self).__name__, in_key, tensordict)
                continue
            owner = type(self).__name__
            check_tensor(value, repr(in_key), owner=owner)
            if value.is_complex():
                raise InputTypeError(
                    f"{owner}: {in_key!r} has the complex dtype {value.dtype}; the encoder reads "
                    "real observations."
                )
            out[out_key] = self.encode(value, tensordict.batch_dims, what=repr(in_key))
        return out

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Encodes the root and, when it holds the in_keys, the ``"next"`` entry.

        Everything is encoded before anything is written: on an error the tensordict is left
        as it was.
        """
        root = self._encode_td(next_tensordict, strict=True)
        nxt = next_tensordict.get("next", None)
        if isinstance(nxt, TensorDictBase):
            nxt_out = self._encode_td(nxt, strict=False)
        for key, z in root.items():
            next_tensordict.set(key, z)
        if isinstance(nxt, TensorDictBase):
            # Shallow copy: ReplayBuffer.extend hands the user's own "next" to the transform.
            nxt = nxt.copy()
            for key, z in nxt_out.items():
                nxt.set(key, z)
            next_tensordict.set("next", nxt)
        return next_tensordict

    forward = _call  # offline path (replay-buffer sample, direct call)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    # ---------------------------------------------------------------------------------- specs

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            if in_key not in observation_spec.keys(True, True):
                keys = sorted(repr(k) for k in observation_spec.keys(True, True))
                raise UnknownKeyError(
                    f"{type(self).__name__}: key {in_key!r} is not in the observation spec; "
                    f"available keys: {', '.join(keys)}."
                )
            in_spec = observation_spec[in_key]
            self._check_encoder_reads(in_key, in_spec.shape[len(batch) :], in_spec.dtype)
            observation_spec[out_key] = Unbounded(
                shape=(*batch, self.embed_dim), dtype=torch.float32, device=in_spec.device
            )
        return observation_spec

    def _check_encoder_reads(
        self, in_key: NestedKey, obs_shape: torch.Size, dtype: torch.dtype
    ) -> None:
        """Runs the encoder on one zero observation: a bad encoder fails here, clearly."""
        probe = torch.zeros(1, *obs_shape, dtype=dtype)
        try:
            with torch.no_grad():
                z = self._run_encoder(probe)
        except Exception as err:  # a shape mismatch inside the encoder, typically
            raise InputError(
                f"{type(self).__name__}: the encoder cannot read {in_key!r} observations of shape "
                f"{tuple(obs_shape)} ({err})"
            ) from err
        self._check_output(z, 1, obs_shape)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(encoder={type(self.encoder).__name__}, "
            f"in_keys={self.in_keys}, out_keys={self.out_keys}, embed_dim={self.embed_dim})"
        )
