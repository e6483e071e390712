"""Data-parallel training under ``torchrun``: who this process is, and the loop's collectives.

:func:`init_distributed` reads ``torchrun``'s environment (``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``) and joins the process group (``gloo`` on CPUs,
``nccl`` on GPUs); without them it returns a single-process :class:`DistributedContext`, whose
helpers are then the identity, so a run not launched by ``torchrun`` is unchanged. Every rank
draws the same global batch and keeps its slice (:meth:`DistributedContext.shard`); each loss
says what its mean runs over, so that DDP's average over the ranks is the global batch's loss
(:meth:`DistributedContext.loss_weight`); Stage I's terminal InfoNCE sees the whole batch through
an all-gather with gradient (:class:`OutcomeTrainingStep`); rank 0 alone writes and evaluates.
The derivation of the weights and gradients, what is tested and the caveats are in
``docs/scale_out.md``; study cells as cluster jobs are :mod:`torchrl_core.pipeline.study_executors`.
"""

from __future__ import annotations

import datetime
import hashlib
import inspect
import os
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl import torchrl_logger

from torchrl_core.errors import InputError, RunError
from torchrl_core.pipeline._device import check_device_name, resolve_device

__all__ = [
    "DEFAULT_TIMEOUT_MINUTES",
    "TORCHRUN_ENV_VARS",
    "DistributedContext",
    "OutcomeTrainingStep",
    "TrainingStep",
    "distributed_session",
    "init_distributed",
    "launched_by_torchrun",
    "rank_seed",
    "shard_bounds",
]

#: the variables ``torchrun`` (``torch.distributed.run``) sets in every process it starts.
TORCHRUN_ENV_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
#: how long a rank waits in a collective (e.g. while rank 0 runs a periodic evaluation).
DEFAULT_TIMEOUT_MINUTES = 120.0


def launched_by_torchrun(environ: Mapping[str, str] | None = None) -> bool:
    """Whether this process was started by ``torchrun`` (its rendezvous variables are set).

    Examples:
        >>> launched_by_torchrun({})
        False
        >>> launched_by_torchrun({"RANK": "0", "WORLD_SIZE": "2", "LOCAL_RANK": "0",
        ...                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29500"})
        True
    """
    env = os.environ if environ is None else environ
    return all(k in env for k in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"))


def shard_bounds(batch_size: int, rank: int, world_size: int) -> tuple[int, int]:
    """The rows ``[start, stop)`` of a global batch that ``rank`` trains on.

    Raises:
        ValueError: ``batch_size`` is not a multiple of ``world_size`` (equal slices keep the
            ranks' steps equally long and the averaged loss the global batch's).

    Examples:
        >>> shard_bounds(8, 0, 2), shard_bounds(8, 1, 2)
        ((0, 4), (4, 8))
        >>> shard_bounds(10, 0, 4)
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: batch_size 10 is not a multiple of the 4 processes (WORLD_SIZE): each rank trains on an equal slice of the global batch; use e.g. batch_size=8 or 12.
    """
    if world_size < 1 or not 0 <= rank < world_size:
        raise InputError(f"rank {rank} is not in [0, world_size={world_size}).")
    if batch_size % world_size:
        lower = batch_size - batch_size % world_size
        raise InputError(
            f"batch_size {batch_size} is not a multiple of the {world_size} processes "
            "(WORLD_SIZE): each rank trains on an equal slice of the global batch; use e.g. "
            f"batch_size={lower or world_size} or {lower + world_size}."
        )
    n = batch_size // world_size
    return rank * n, (rank + 1) * n


def rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s random stream (noise and diffusion / flow times).

    Rank 0 keeps the single-process stream (``seed`` itself), so a one-process ``torchrun`` run
    draws what a plain run draws; the others get distinct, reproducible seeds.

    Examples:
        >>> rank_seed(3, 0)
        3
        >>> rank_seed(3, 1) == rank_seed(3, 1) != rank_seed(3, 2)
        True
    """
    if rank == 0:
        return int(seed)
    digest = hashlib.sha256(f"torchrl_core.rank_seed:{int(seed)}:{int(rank)}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


def _digests(module: nn.Module) -> list[tuple[str, str]]:
    out = []
    for name, tensor in module.state_dict().items():
        data = tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8)
        out.append((name, hashlib.sha256(data.numpy().tobytes()).hexdigest()))
    return out


class _AllGatherRows(torch.autograd.Function):
    """``cat(all_gather(x))`` forward; backward: the all-reduced gradient of this rank's rows."""

    @staticmethod
    def forward(ctx: Any, tensor: torch.Tensor, rank: int, world_size: int) -> torch.Tensor:
        tensor = tensor.contiguous()
        parts = [torch.empty_like(tensor) for _ in range(world_size)]
        torch.distributed.all_gather(parts, tensor)
        ctx.rows = (rank * tensor.shape[0], (rank + 1) * tensor.shape[0])
        return torch.cat(parts, dim=0)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        grad = grad.clone(memory_format=torch.contiguous_format)  # all_reduce works in place
        torch.distributed.all_reduce(grad)
        start, stop = ctx.rows
        return grad[start:stop], None, None


@dataclass(frozen=True)
class DistributedContext:
    """Who this process is in a DDP run, and the few collectives the training loops need.

    ``DistributedContext()`` (what :func:`init_distributed` returns outside ``torchrun``) is a
    single process: :meth:`shard` returns the batch, :meth:`wrap` the module, the collectives
    return their input, and nothing is communicated.

    Attributes:
        rank, world_size, local_rank: this process's place (``RANK``, ``WORLD_SIZE``,
            ``LOCAL_RANK``).
        device: where this rank trains (``cuda:LOCAL_RANK`` on GPUs).
        backend: ``"gloo"`` or ``"nccl"``; ``None`` for a single process.

    Examples:
        >>> from tensordict import TensorDict
        >>> ctx = DistributedContext()
        >>> ctx.enabled, ctx.is_main, ctx.world_size
        (False, True, 1)
        >>> batch = TensorDict({"x": torch.arange(4)}, batch_size=[4])
        >>> ctx.shard(batch)["x"].tolist(), ctx.all_true(True), ctx.broadcast({"a": 1})
        ([0, 1, 2, 3], True, {'a': 1})
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        """True in a process group (even one of size 1), false for a plain process."""
        return self.backend is not None

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes files, logs and evaluates."""
        return self.rank == 0

    # ----------------------------------------------------------------- batches and losses
    def shard(self, batch: TensorDictBase) -> TensorDictBase:
        """This rank's contiguous slice of a global batch (see :func:`shard_bounds`)."""
        if not self.enabled:
            return batch
        start, stop = shard_bounds(batch.shape[0], self.rank, self.world_size)
        return batch[start:stop]

    def loss_weight(
        self, loss_module: nn.Module, batch: TensorDictBase, shard: TensorDictBase
    ) -> float:
        """The factor that makes DDP's average of the ranks' losses the global batch's loss.

        DDP averages the gradients over the ranks. A loss that is a mean over rows (MeanFlow)
        needs no correction with equal slices (the factor is 1); the DP3 loss is a mean over the
        valid (unpadded) steps, which the slices hold in different numbers, so rank ``r``
        weighs its mean by ``world_size * valid_r / valid_total``. Each loss says what its mean
        runs over (``reduction_size(tensordict)``, as the losses of
        :mod:`torchrl_core.objectives` do); a loss without it is taken as a mean over rows.
        """
        if not self.enabled:
            return 1.0
        size = getattr(loss_module, "reduction_size", None)
        if size is None or getattr(loss_module, "reduction", "mean") != "mean":
            return self.count_weight(shard.shape[0], batch.shape[0])
        return self.count_weight(size(shard), size(batch))

    def count_weight(self, local: int, total: int) -> float:
        """``world_size * local / total``: the weight of a mean over ``local`` of ``total`` items.

        A loss that is a mean over the ``local`` items (rows, valid steps...) of this rank's
        slice, times this weight, averages over the ranks to the mean over all ``total`` items
        of the global batch (``1.0`` for a single process; ``total = 0`` counts as 1).

        Examples:
            >>> DistributedContext(rank=1, world_size=2, backend="gloo").count_weight(3, 10)
            0.6
            >>> DistributedContext().count_weight(3, 10)
            1.0
        """
        if not self.enabled:
            return 1.0
        return self.world_size * local / max(total, 1)

    def wrap(self, module: nn.Module, **ddp_kwargs: Any) -> nn.Module:
        """``module`` in :class:`~torch.nn.parallel.DistributedDataParallel` (or as it is).

        The parameters and buffers of rank 0 are broadcast once, when wrapping; buffers are not
        re-synchronised at every forward (the policies' buffers are the fitted normalisers,
        constant during training).
        """
        if not self.enabled:
            return module
        kwargs: dict[str, Any] = {}
        if self.device.type == "cuda":
            kwargs["device_ids"] = [self.device.index]
        params = inspect.signature(nn.parallel.DistributedDataParallel.__init__).parameters
        kwargs[
            "forward_sync_buffers" if "forward_sync_buffers" in params else "broadcast_buffers"
        ] = False
        return nn.parallel.DistributedDataParallel(module, **(kwargs | ddp_kwargs))

    # ----------------------------------------------------------------- collectives
    def barrier(self) -> None:
        """Waits for every rank."""
        if self.enabled:
            torch.distributed.barrier()

    def all_true(self, flag: bool | torch.Tensor) -> bool:
        """Whether ``flag`` holds on every rank (e.g. "the loss is finite")."""
        if not self.enabled:
            return bool(flag)
        value = torch.tensor(int(bool(flag)), device=self.device)
        torch.distributed.all_reduce(value, op=torch.distributed.ReduceOp.MIN)
        return bool(value.item())

    def mean(self, value: torch.Tensor | float) -> float:
        """The average of ``value`` over the ranks (e.g. the global batch's loss, to log)."""
        if not self.enabled:
            return float(value)
        t = torch.as_tensor(value, dtype=torch.float64).detach().to(self.device).reshape(1)
        torch.distributed.all_reduce(t)
        return float(t.item()) / self.world_size

    def all_gather(self, tensor: torch.Tensor) -> torch.Tensor:
        """Every rank's ``tensor``, concatenated along dim 0 in rank order, *with gradient*.

        The rows of the global batch when each rank passes its slice (the slices have equal
        shapes). Differentiable: the backward gives each rank the sum, over all ranks, of the
        gradients of its rows (one all-reduce of the gathered tensor's gradient). With every
        rank computing the same loss ``L`` of the gathered tensor, a rank's rows thus receive
        ``world_size * dL/drows``, which DDP's gradient average brings back to ``dL/drows``
        (see :class:`OutcomeTrainingStep`). A single process gets ``tensor`` itself.

        This is :func:`torch.distributed.nn.functional.all_gather`'s maths, written here
        because that function (deprecated in torch 2.13) returns wrong gradients on gloo when
        the incoming gradient is not contiguous (its receive buffers copy the gradient's
        strides, the scatter writes contiguous bytes): the einsum of the InfoNCE negatives
        produces such a gradient.

        Examples:
            >>> DistributedContext().all_gather(torch.arange(3)).tolist()
            [0, 1, 2]
        """
        if not self.enabled:
            return tensor
        return _AllGatherRows.apply(tensor, self.rank, self.world_size)

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank (any picklable object)."""
        if not self.enabled:
            return obj
        box = [obj]
        torch.distributed.broadcast_object_list(box, src=0)
        return box[0]

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's ``obj``, in rank order, on every rank."""
        if not self.enabled:
            return [obj]
        out: list[Any] = [None] * self.world_size
        torch.distributed.all_gather_object(out, obj)
        return out

    def run_on_main(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """Runs ``fn`` on rank 0 only and returns its result on every rank.

        An exception raised by ``fn`` is raised on every rank (the others would otherwise wait
        for rank 0 until the timeout).
        """
        if not self.enabled:
            return fn(*args, **kwargs)
        result: Any = None
        error: BaseException | None = None
        if self.is_main:
            try:
                result = fn(*args, **kwargs)
            except Exception as err:  # re-raised below, on every rank
                error = err
        result, error = self.broadcast((result, error))
        if error is not None:
            raise error
        return result

    def check_replicas(self, module: nn.Module, what: str = "model") -> None:
        """Raises :class:`RuntimeError` unless ``module`` is bitwise the same on every rank.

        Compares a SHA-256 of every entry of the state dict (one small all-gather).
        """
        if not self.enabled or self.world_size == 1:
            return
        digests = self.gather(_digests(module))
        for r, other in enumerate(digests[1:], start=1):
            if other != digests[0]:
                names = [a[0] for a, b in zip(digests[0], other, strict=False) if a != b]
                raise RunError(
                    f"the {what} replicas diverged: rank {r} differs from rank 0 in "
                    f"{names[:5] or 'its entries'}; the ranks must run identical code and data."
                )

    def seed_rank(self, seed: int) -> None:
        """Gives ranks ``r > 0`` their own random stream (:func:`rank_seed`); rank 0 keeps its."""
        if self.enabled and self.rank > 0:
            torch.manual_seed(rank_seed(seed, self.rank))


def init_distributed(
    device: Any = "cpu", *, timeout_minutes: float = DEFAULT_TIMEOUT_MINUTES
) -> DistributedContext:
    """Joins the ``torchrun`` process group, or describes a single process.

    Three cases: a process group already initialised (by the caller) is used as it is; a
    process started by ``torchrun`` joins one (``gloo`` for the CPU, ``nccl`` for CUDA, each rank
    on ``cuda:LOCAL_RANK``); any other process gets ``DistributedContext(device=...)``.

    Args:
        device: ``"cpu"`` or ``"cuda"`` (``"cuda:N"`` only when ``N`` is ``LOCAL_RANK``).
        timeout_minutes: how long a rank waits in a collective before failing.

    Raises:
        ValueError: a malformed ``torchrun`` variable, ``device="mps"`` under ``torchrun``, or a
            CUDA index that is not the rank's ``LOCAL_RANK``.
        RuntimeError: CUDA asked for but missing, or fewer GPUs than local ranks.

    Examples:
        Outside ``torchrun``:

        >>> init_distributed("cpu")
        DistributedContext(rank=0, world_size=1, local_rank=0, device=device(type='cpu'), backend=None)
    """
    name = check_device_name(device)
    dist = torch.distributed
    initialized = dist.is_available() and dist.is_initialized()
    if not initialized and not launched_by_torchrun():
        return DistributedContext(device=resolve_device(name))
    if not dist.is_available():
        raise RunError("this torch build has no torch.distributed: it cannot run DDP.")
    if initialized:
        rank, world = dist.get_rank(), dist.get_world_size()
        local_rank = int(os.environ.get("LOCAL_RANK", rank))
    else:
        try:
            rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
            local_rank = int(os.environ.get("LOCAL_RANK", rank))
        except ValueError as err:
            raise InputError(
                "torchrun's RANK, WORLD_SIZE and LOCAL_RANK must be integers, got "
                + ", ".join(f"{k}={os.environ.get(k)!r}" for k in TORCHRUN_ENV_VARS[:3])
            ) from err
        if not 0 <= rank < world:
            raise InputError(f"RANK={rank} is not in [0, WORLD_SIZE={world}).")
    kind = torch.device(name)
    if kind.type == "mps":
        raise InputError(
            "DDP does not run on Apple's MPS: under torchrun use device='cpu' (gloo) or "
            "device='cuda' (nccl)."
        )
    if kind.type == "cuda":
        if not torch.cuda.is_available():
            resolve_device(name)  # raises its clear "no CUDA" error
        count = torch.cuda.device_count()
        if local_rank >= count:
            raise RunError(
                f"LOCAL_RANK={local_rank} but this machine has {count} CUDA device(s): start at "
                f"most {count} processes per node (torchrun --nproc_per_node={count})."
            )
        if kind.index is not None and kind.index != local_rank and world > 1:
            raise InputError(
                f"device={name!r}: under torchrun every rank uses cuda:LOCAL_RANK (here "
                f"cuda:{local_rank}); pass device='cuda' and choose GPUs with "
                "CUDA_VISIBLE_DEVICES."
            )
        torch.cuda.set_device(local_rank)
        resolved = torch.device("cuda", local_rank)
        backend = "nccl"
    else:
        resolved = torch.device("cpu")
        backend = "gloo"
    if initialized:
        backend = str(dist.get_backend())
        if resolved.type == "cpu" and backend == "nccl":
            raise InputError(
                "the process group uses nccl, which cannot reduce CPU tensors: train with "
                "device='cuda', or initialise the group with backend 'gloo'."
            )
    else:
        dist.init_process_group(
            backend=backend, timeout=datetime.timedelta(minutes=float(timeout_minutes))
        )
        torchrl_logger.info(
            f"DDP: rank {rank}/{world} (local {local_rank}) on {resolved}, backend {backend}"
        )
    return DistributedContext(
        rank=rank, world_size=world, local_rank=local_rank, device=resolved, backend=backend
    )


@contextmanager
def distributed_session(
    device: Any = "cpu", *, timeout_minutes: float = DEFAULT_TIMEOUT_MINUTES
) -> Iterator[DistributedContext]:
    """:func:`init_distributed` for a ``with`` block; leaves the process group it created.

    A process group that existed before is left as it is.

    Examples:
        >>> with distributed_session("cpu") as ctx:
        ...     ctx.enabled
        False
    """
    dist = torch.distributed
    owned = launched_by_torchrun() and not (dist.is_available() and dist.is_initialized())
    ctx = init_distributed(device, timeout_minutes=timeout_minutes)
    try:
        yield ctx
    finally:
        if owned and dist.is_initialized():
            dist.destroy_process_group()


class TrainingStep(nn.Module):
    """A Stage-III policy's loss as one module: ``batch -> loss_module(policy.loss_inputs(batch))``.

    DDP synchronises the gradients of the module it wraps, in the backward of what that
    module's forward returned; wrapping this (rather than the policy alone) puts both the
    observation / goal encoders and the denoiser (shared by the policy and its loss) under
    DDP, and keeps MeanFlow's ``torch.func.jvp`` inside the forward, on the plain network.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_core.modules import ObsActionNormalizer
        >>> from torchrl_core.policies import PolicyConfig, build_policy
        >>> frames = TensorDict({"action": torch.rand(32, 4), "state": torch.randn(32, 18)}, [32])
        >>> cfg = PolicyConfig(backbone="dp3", obs="state", horizon=8, n_action_steps=4,
        ...                    overrides={"down_dims": (16, 32)})
        >>> policy, loss = build_policy(cfg, ObsActionNormalizer().fit(frames, ["action", "state"]))
        >>> batch = TensorDict({("observation", "state"): torch.randn(4, 2, 18),
        ...                     "action_chunk": torch.rand(4, 8, 4) * 2 - 1}, [4])
        >>> metrics = DistributedContext().wrap(TrainingStep(policy, loss))(batch)
        >>> list(metrics.keys())
        ['loss_diffusion']
    """

    def __init__(self, policy: nn.Module, loss_module: nn.Module) -> None:
        super().__init__()
        self.policy = policy
        self.loss_module = loss_module

    def forward(self, batch: TensorDictBase) -> TensorDictBase:
        return self.loss_module(self.policy.loss_inputs(batch))


class OutcomeTrainingStep(nn.Module):
    """The Stage-I objective as one module, fed the *global* batch (what DDP wraps in Stage I).

    For a single process (``ctx`` not enabled) the forward is ``loss_module(batch)``, as a dict.
    Under DDP every rank passes the same global batch ``[B]`` and the module:

    * runs the loss on this rank's rows only (:meth:`DistributedContext.shard`): anchors,
      positives, negatives and the auxiliary heads' step frames are encoded there;
    * hands the InfoNCE term the all-gather *with gradient* as its ``gather`` hook
      (:meth:`DistributedContext.all_gather`, set on ``loss_module.nce_loss`` for the
      duration of the forward), so that it runs over the global batch's embeddings and
      ``task_id``: ``loss_nce`` and the ``nce_*`` metrics are the single-process ones on every
      rank. No weight: the all-gather's backward gives this rank's rows the sum of the ``W``
      ranks' (equal) gradients, ``W * dL/dz``, and DDP's average divides by ``W``;
    * computes the time-to-goal and terminal losses on its slice, weighted
      (:meth:`DistributedContext.count_weight`) so that DDP's average is the global batch's
      mean: the terminal BCE is a mean over rows (weight 1 with equal slices), the time-to-goal
      loss a mean over the *valid* rows, whose number differs between slices. Their metrics
      (``ttg_mae``, ``terminal_accuracy``) get the same weights.

    So the sum of the ``loss_*`` entries is this rank's loss, whose DDP-averaged gradient is the
    global batch's, and :meth:`DistributedContext.mean` of any entry is the global batch's value
    (up to float rounding: the rows are encoded in smaller batches).

    Args:
        loss_module: the Stage-I objective (its encoder and heads are the trained modules).
        ctx: where this process is (default: a single process).

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_core.modules import encoder_preset
        >>> from torchrl_core.objectives import OutcomeRepresentationLoss
        >>> enc_cfg = encoder_preset("state", in_dim=6)
        >>> loss = OutcomeRepresentationLoss(enc_cfg.build_encoder(), enc_cfg.build_heads(),
        ...                                  in_batch_negatives=True)
        >>> loss.set_observation_key("state")
        >>> batch = TensorDict({
        ...     ("anchor", "state"): torch.randn(4, 6), ("positive", "state"): torch.randn(4, 6),
        ...     ("negatives", "state"): torch.randn(4, 3, 6), "task_id": torch.tensor([0, 0, 1, 1]),
        ...     ("step", "state"): torch.randn(4, 6), "time_to_goal": torch.rand(4, 1),
        ...     "ttg_valid": torch.ones(4, 1, dtype=torch.bool),
        ...     "is_terminal": torch.zeros(4, 1, dtype=torch.bool)}, [4])
        >>> step = DistributedContext().wrap(OutcomeTrainingStep(loss))
        >>> sorted(k for k in step(batch) if k.startswith("loss_"))
        ['loss_nce', 'loss_terminal', 'loss_ttg']
    """

    def __init__(self, loss_module: nn.Module, ctx: DistributedContext | None = None) -> None:
        super().__init__()
        self.loss_module = loss_module
        self.ctx = DistributedContext() if ctx is None else ctx

    def forward(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        # a dict, not a TensorDict: DDP looks for the output's tensors (find_unused_parameters)
        if not self.ctx.enabled:
            return dict(self.loss_module(batch).items())
        shard, loss = self.ctx.shard(batch), self.loss_module
        nce, previous = loss.nce_loss, loss.nce_loss.gather
        nce.gather = self.ctx.all_gather  # the InfoNCE over every rank's rows
        try:
            out = dict(loss(shard).items())
        finally:
            nce.gather = previous
        for name, sub, weight in (
            ("loss_ttg", loss.ttg_loss, loss.lambda_ttg),
            ("loss_terminal", loss.terminal_loss, loss.lambda_term),
        ):
            if weight > 0:
                loss_factor, metric_factor = self._aux_factors(sub, batch, shard)
                for key in sub.out_keys:
                    out[key] = out[key] * (loss_factor if key == name else metric_factor)
        return out

    def _aux_factors(
        self, sub: nn.Module, batch: TensorDictBase, shard: TensorDictBase
    ) -> tuple[float, float]:
        """The weights of an auxiliary loss computed on the slice, and of its metric."""
        mean = self.ctx.count_weight(sub.reduction_size(shard), sub.reduction_size(batch))
        if sub.reduction == "mean":
            return mean, mean
        if sub.reduction == "sum":
            # the global sum is the slices' sum: DDP's average of world_size * local sums
            return float(self.ctx.world_size), mean
        raise InputError(
            f"{type(sub).__name__}(reduction={sub.reduction!r}) cannot be trained under DDP: a "
            "loss must be a scalar; accepted reductions: 'mean', 'sum'."
        )
