"""The diffusion noise schedule of DP3, shared by its loss and its actor.

:class:`DiffusionScheduleConfig` holds the fields both need and builds diffusers' schedulers
from them: ``DDPMScheduler`` to add noise in training (:class:`DiffusionChunkLoss`) and
``DDIMScheduler`` to denoise at inference (:class:`~torchrl_core.modules.DiffusionChunkActor`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

from torchrl_core.errors import InputError

__all__ = ["DiffusionScheduleConfig"]

_PREDICTION_TYPES = ("sample", "epsilon")


@dataclass(frozen=True)
class DiffusionScheduleConfig:
    """The noise schedule shared by :class:`DiffusionChunkLoss` and :class:`DiffusionChunkActor`.

    Training uses diffusers' ``DDPMScheduler`` (:meth:`ddpm`) and inference its
    ``DDIMScheduler`` (:meth:`ddim`), both built from these very fields, so that the two always
    agree. The defaults are DP3's: 100 training steps, the cosine (``squaredcos_cap_v2``)
    schedule, ``sample`` prediction (the net predicts the clean chunk) and clipping of the
    predicted clean chunk to ``[-clip_sample_range, clip_sample_range]``.

    Attributes:
        num_train_timesteps (int): number of diffusion steps ``T``. Defaults to ``100``.
        beta_schedule (str): diffusers beta schedule. Defaults to ``"squaredcos_cap_v2"``.
        beta_start (float): first beta (linear schedules only). Defaults to ``1e-4``.
        beta_end (float): last beta (linear schedules only). Defaults to ``0.02``.
        prediction_type (str): ``"sample"`` (clean chunk) or ``"epsilon"`` (noise).
            Defaults to ``"sample"``.
        clip_sample (bool): clip the predicted clean chunk while sampling. Defaults to ``True``.
        clip_sample_range (float): the clipping bound. Defaults to ``1.0``.

    Examples:
        >>> from torchrl_core.objectives import DiffusionScheduleConfig
        >>> cfg = DiffusionScheduleConfig()
        >>> cfg.ddpm().config.num_train_timesteps, cfg.ddim(10).timesteps.tolist()
        (100, [90, 80, 70, 60, 50, 40, 30, 20, 10, 0])
    """

    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 1e-4
    beta_end: float = 0.02
    prediction_type: Literal["sample", "epsilon"] = "sample"
    clip_sample: bool = True
    clip_sample_range: float = 1.0

    def __post_init__(self) -> None:
        if self.prediction_type not in _PREDICTION_TYPES:
            raise InputError(
                f"prediction_type must be one of {_PREDICTION_TYPES}, got {self.prediction_type!r}."
            )
        if int(self.num_train_timesteps) < 1:
            raise InputError(f"num_train_timesteps must be >= 1, got {self.num_train_timesteps}.")

    def as_dict(self) -> dict:
        return asdict(self)

    def ddpm(self):
        """A diffusers ``DDPMScheduler`` (training: ``add_noise``)."""
        from diffusers import DDPMScheduler

        return DDPMScheduler(**self.as_dict())

    def ddim(self, num_inference_steps: int):
        """A diffusers ``DDIMScheduler`` with ``set_timesteps(num_inference_steps)`` done."""
        from diffusers import DDIMScheduler

        if not 1 <= int(num_inference_steps) <= self.num_train_timesteps:
            raise InputError(
                f"num_inference_steps must be in [1, {self.num_train_timesteps}], "
                f"got {num_inference_steps}."
            )
        scheduler = DDIMScheduler(**self.as_dict(), set_alpha_to_one=True, steps_offset=0)
        scheduler.set_timesteps(int(num_inference_steps))
        return scheduler
