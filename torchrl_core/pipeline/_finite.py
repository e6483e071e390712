"""NaN / inf guards of the training loop.

Two places can bring a non-finite number into the weights: the data (a corrupted or badly
converted demo) and the loss (a diverging step). Each stage checks its data once, before training,
and the loop checks every loss before its update. A non-finite loss either stops the run
(``"raise"``, the default: the last checkpoint is intact) or skips that update (``"skip"``: logged
and counted, the next batch taking its place), with a stop after :data:`MAX_CONSECUTIVE_SKIPS`
skips in a row, which means the run has diverged rather than met one bad batch.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDictBase

from torchrl_core.errors import InputError

NON_FINITE_POLICIES = ("raise", "skip")
MAX_CONSECUTIVE_SKIPS = 10


def check_non_finite_policy(value: str) -> str:
    if value not in NON_FINITE_POLICIES:
        raise InputError(
            f"on_non_finite must be one of {list(NON_FINITE_POLICIES)}, got {value!r}."
        )
    return value


def check_finite_frames(frames: TensorDictBase, stage: str) -> None:
    """Raises ``ValueError`` naming every floating-point key of ``frames`` (``[F, ...]``) that
    holds NaN or inf, with how many frames and the first one's task and episode."""
    problems = []
    for key, value in frames.items(True, True):
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            continue
        finite = torch.isfinite(value.reshape(value.shape[0], -1)).all(-1)
        if bool(finite.all()):
            continue
        first = int((~finite).nonzero()[0])
        where = [f"frame {first}"]
        for name in ("task_id", "episode", "episode_uid"):
            if name in frames.keys():
                where.append(f"{name} {int(frames[name][first])}")
        problems.append(f"{key!r} in {int((~finite).sum())} frames (first: {', '.join(where)})")
    if problems:
        raise InputError(
            f"{stage}: the demonstrations hold non-finite values (NaN/inf): "
            + "; ".join(problems)
            + ". Training on them would corrupt the weights: fix or regenerate those datasets."
        )


def non_finite_loss_message(
    stage: str,
    step: int,
    metrics: TensorDictBase,
    loss_keys: Iterable[str],
    batch: TensorDictBase,
) -> str:
    """What went non-finite at ``step`` (1-based): which losses, and which batch keys."""
    bad_losses = [k for k in loss_keys if not torch.isfinite(metrics[k]).all()]
    bad_inputs = [
        str(k)
        for k, v in batch.items(True, True)
        if isinstance(v, torch.Tensor) and v.is_floating_point() and not torch.isfinite(v).all()
    ]
    return f"{stage}: non-finite loss at step {step} ({', '.join(bad_losses)}); " + (
        f"the batch has non-finite values in {bad_inputs}: check the demos."
        if bad_inputs
        else "the batch is finite: lower the learning rate (the last checkpoint is intact)."
    )
