"""Scripted demonstrators for Meta-World: the expert, a perturbed expert, and a failing one.

Each is a TensorDict module reading Meta-World's raw 39-d observation (``"full_state"``) and the
step counter, and writing ``"action"``, so it runs in ``env.rollout`` and in TorchRL collectors
like any policy. Per-episode randomness (noise, speed, when to give up) comes from
:meth:`ScriptedDemonstrator.reset`, seeded by the episode's seed, so a demo is reproducible from
its seed alone.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_core.errors import InputError
from torchrl_core.tasks import resolve_task_name

__all__ = ["DEMONSTRATORS", "DemonstratorConfig", "ScriptedDemonstrator"]

DEMONSTRATORS = ("expert", "perturbed", "stopped")
"""``expert``: Meta-World's scripted policy. ``perturbed``: the same policy moving slower and
with noise, a demonstrator whose motion differs from the robot demos' (a stand-in for another
embodiment). ``stopped``: follows the expert, then stops moving part-way: mostly fails."""


@dataclass
class DemonstratorConfig:
    """Parameters of a :class:`ScriptedDemonstrator`.

    Attributes:
        kind: one of :data:`DEMONSTRATORS`.
        noise_std: std of Gaussian noise on the xyz action (``perturbed``).
        speed_range: per-episode factor on the xyz action, drawn uniformly (``perturbed``).
        stop_range: per-episode step at which the demonstrator stops, drawn uniformly
            (``stopped``); it then holds still for ``hold_steps`` steps and the episode ends.
        hold_steps: steps of standing still after stopping (``stopped``).

    Raises:
        ValueError: an unknown ``kind``, or a range whose low is above its high (or, for
            ``speed_range``, not positive).

    Examples:
        A demonstrator that stops at step 20 and stands still 5 steps, so its episodes last 25:

        >>> cfg = DemonstratorConfig("stopped", stop_range=(20, 20), hold_steps=5)
        >>> ScriptedDemonstrator("reach", cfg).horizon(max_episode_steps=300)
        25
        >>> DemonstratorConfig("perturbed").to_dict()["speed_range"]
        (0.5, 0.9)
        >>> DemonstratorConfig("random")
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: Unknown demonstrator 'random'; accepted: expert, perturbed, stopped.
    """

    kind: Literal["expert", "perturbed", "stopped"] = "expert"
    noise_std: float = 0.15
    speed_range: tuple[float, float] = (0.5, 0.9)
    stop_range: tuple[int, int] = (5, 40)
    hold_steps: int = 10

    def __post_init__(self) -> None:
        if self.kind not in DEMONSTRATORS:
            raise InputError(
                f"Unknown demonstrator {self.kind!r}; accepted: {', '.join(DEMONSTRATORS)}."
            )
        lo, hi = self.speed_range
        if not 0 < lo <= hi:
            raise InputError(f"speed_range must satisfy 0 < low <= high, got {self.speed_range}.")
        lo, hi = self.stop_range
        if not 0 <= lo <= hi:
            raise InputError(f"stop_range must satisfy 0 <= low <= high, got {self.stop_range}.")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class ScriptedDemonstrator(TensorDictModuleBase):
    """A Meta-World scripted policy as a TensorDict module (``"full_state"`` -> ``"action"``).

    Args:
        task: Meta-World task (with or without ``-v3``).
        config: a :class:`DemonstratorConfig` or the name of one of :data:`DEMONSTRATORS`.
        seed: seed of the first episode's randomness (call :meth:`reset` per episode).

    Examples:
        >>> from torchrl_core.envs import make_metaworld_env
        >>> env = make_metaworld_env("reach", obs="full_state", terminate_on_success=True)
        >>> expert = ScriptedDemonstrator("reach")
        >>> expert.reset(seed=0)
        >>> traj = env.rollout(200, expert, auto_reset=False, tensordict=env.reset(seed=0))
        >>> bool(traj["next", "success"][-1])
        True
    """

    in_keys = ["full_state", "step_count"]
    out_keys = ["action"]

    def __init__(
        self, task: str, config: DemonstratorConfig | str = "expert", *, seed: int = 0
    ) -> None:
        super().__init__()
        from metaworld.policies import ENV_POLICY_MAP

        self.task = resolve_task_name(task)
        self.config = DemonstratorConfig(kind=config) if isinstance(config, str) else config
        self._policy = ENV_POLICY_MAP[self.task]()
        self.reset(seed)

    def reset(self, seed: int) -> None:
        """Draws this episode's randomness from ``seed``."""
        cfg = self.config
        self._rng = np.random.default_rng([int(seed), 7919])  # decorrelated from the env's stream
        self.speed = float(self._rng.uniform(*cfg.speed_range)) if cfg.kind == "perturbed" else 1.0
        self.stop_step = (
            int(self._rng.integers(cfg.stop_range[0], cfg.stop_range[1] + 1))
            if cfg.kind == "stopped"
            else None
        )

    def horizon(self, max_episode_steps: int) -> int:
        """How many steps this episode may last (a stopped demonstrator ends early)."""
        if self.stop_step is None:
            return max_episode_steps
        return min(max_episode_steps, self.stop_step + self.config.hold_steps)

    def _act(self, full_state: np.ndarray, step: int) -> np.ndarray:
        action = np.asarray(self._policy.get_action(full_state), dtype=np.float32)
        if self.config.kind == "perturbed":
            action[:3] = self.speed * action[:3] + self._rng.normal(0, self.config.noise_std, 3)
        elif self.stop_step is not None and step >= self.stop_step:
            action[:3] = 0.0  # stand still, keep the gripper command
        return np.clip(action, -1.0, 1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("full_state")
        steps = tensordict.get("step_count", None)
        flat_obs = obs.reshape(-1, obs.shape[-1]).detach().cpu().double().numpy()
        flat_steps = (
            np.zeros(len(flat_obs), dtype=np.int64)
            if steps is None
            else steps.reshape(-1).cpu().numpy()
        )
        actions = np.stack(
            [self._act(o, int(s)) for o, s in zip(flat_obs, flat_steps, strict=True)]
        )
        action = torch.as_tensor(actions, device=obs.device).reshape(*obs.shape[:-1], 4)
        tensordict.set("action", action)
        return tensordict
