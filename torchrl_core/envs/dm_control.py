"""DeepMind Control Suite tasks as TorchRL environments, with the Meta-World env's key conventions."""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from typing import Any

import torchrl_core.envs._gl  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from torchrl_core.errors import InputError, MissingDependencyError

import numpy as np  # isort: skip
import torch
from torchrl.envs import (
    CatTensors,
    DMControlEnv,
    DoubleToFloat,
    FlattenObservation,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.libs.dm_control import DMControlWrapper

__all__ = ["DMC_OBS_MODES", "make_dmcontrol_env"]

DMC_OBS_MODES = ("state", "pixels")
"""Observation modes of :func:`make_dmcontrol_env`: ``"state"`` is every proprioceptive entry of
the task concatenated, ``"pixels"`` the rendered RGB image."""


def _available() -> dict[str, tuple[str, ...]]:
    return {domain: tuple(tasks) for domain, tasks in DMControlEnv.available_envs}


class _DMControlEnv(DMControlEnv):
    """:class:`~torchrl.envs.DMControlEnv` whose ``render_kwargs`` reach the pixel wrapper.

    TorchRL 0.14.1's ``DMControlEnv`` forwards ``render_kwargs`` to the task constructor (which
    rejects them), so the image size cannot be chosen; this subclass builds the suite env itself
    and hands ``render_kwargs`` to :class:`~torchrl.envs.DMControlWrapper`, which applies them.
    It also checks the camera before the pixel wrapper renders its first frame, and frees the
    OpenGL context on :meth:`close` (dm_control only frees it at garbage collection, which at
    interpreter exit comes after its render thread is gone and prints tracebacks).
    """

    def _build_env(
        self,
        env_name: str,
        task_name: str,
        _seed: int | None = None,
        from_pixels: bool = False,
        pixels_only: bool = False,
        camera_id: int | str = 0,
        render_kwargs: dict[str, Any] | None = None,
        **task_kwargs: Any,
    ) -> Any:
        from dm_control import suite

        self.env_name, self.task_name = env_name, task_name
        if _seed is not None:
            task_kwargs["random"] = np.random.RandomState(_seed)
        env = suite.load(env_name, task_name, task_kwargs=task_kwargs)
        if from_pixels:
            model = env.physics.model
            names = [model.id2name(i, "camera") for i in range(model.ncam)]
            valid = (
                camera_id in names
                if isinstance(camera_id, str)
                else isinstance(camera_id, (int, np.integer)) and -1 <= camera_id < model.ncam
            )
            if not valid:
                raise InputError(
                    f"Unknown camera {camera_id!r} for {env_name}-{task_name}; accepted: an id in "
                    f"[-1, {model.ncam - 1}] (-1 is the free camera) or a name out of {names}."
                )
        return DMControlWrapper._build_env(
            self,
            env,
            from_pixels=from_pixels,
            pixels_only=pixels_only,
            camera_id=camera_id,
            render_kwargs=render_kwargs,
        )

    def close(self, *, raise_if_closed: bool = True) -> None:
        physics = getattr(self._env, "physics", None)
        if physics is not None and getattr(physics, "_contexts", None):
            physics._free_rendering_contexts()
        super().close(raise_if_closed=raise_if_closed)


def make_dmcontrol_env(
    domain: str,
    task: str,
    *,
    obs: str | Sequence[str] = ("state",),
    image_size: int = 84,
    camera_id: int | str = 0,
    seed: int | None = 0,
    frame_skip: int = 1,
    device: torch.device | str | None = None,
) -> TransformedEnv:
    """A DeepMind Control Suite task as a TorchRL environment.

    Observations follow :func:`~torchrl_core.envs.make_metaworld_env`'s names:

    - ``"state"``: ``[D]`` float32, all of the task's proprioceptive entries (flattened,
      concatenated in dm_control's order), e.g. ``D = 17`` for cheetah-run;
    - ``"pixels"``: ``[image_size, image_size, 3]`` uint8 RGB from camera ``camera_id``.

    Actions and rewards are float32; every step carries ``"step_count"``. dm_control ends each
    episode by time limit (``truncated``), 1000 physics steps unless the task says otherwise.

    Args:
        domain: dm_control domain, e.g. ``"cheetah"``.
        task: task of that domain, e.g. ``"run"``.

    Keyword Args:
        obs: observation mode(s) out of :data:`DMC_OBS_MODES`.
        image_size: height and width of the render in pixels (``"pixels"`` mode).
        camera_id: camera index (``-1`` is the free camera) or name.
        seed: seed of the episode sequence (``None`` leaves the env unseeded).
        frame_skip: physics steps per action (rewards summed).
        device: device of the output tensors.

    Raises:
        ValueError: unknown domain, task, observation mode or camera, or a bad size.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_dmcontrol_env("cheetah", "run", obs=("state", "pixels"), image_size=64)
        >>> check_env_specs(env)
        >>> td = env.rollout(3)
        >>> td["next", "state"].shape, td["next", "pixels"].shape
        (torch.Size([3, 17]), torch.Size([3, 64, 64, 3]))
        >>> env.close()
    """
    if importlib.util.find_spec("dm_control") is None:
        raise MissingDependencyError(
            "make_dmcontrol_env needs dm_control: pip install 'torchrl-core[dmc]' (or dm-control)."
        )
    available = _available()
    if domain not in available:
        raise InputError(
            f"Unknown dm_control domain {domain!r}; accepted: {', '.join(sorted(available))}."
        )
    if task not in available[domain]:
        raise InputError(
            f"Unknown task {task!r} for dm_control domain {domain!r}; accepted: "
            f"{', '.join(available[domain])}."
        )
    modes = (obs,) if isinstance(obs, str) else tuple(dict.fromkeys(obs))
    if not modes:
        raise InputError(f"obs must name at least one observation mode out of {DMC_OBS_MODES}.")
    unknown = [m for m in modes if m not in DMC_OBS_MODES]
    if unknown:
        raise InputError(
            f"Unknown observation mode(s) {unknown}; accepted: {', '.join(DMC_OBS_MODES)}."
        )
    from_pixels = "pixels" in modes
    if from_pixels and (not isinstance(image_size, int) or image_size <= 0):
        raise InputError(f"image_size must be a positive integer, got {image_size!r}.")
    if not isinstance(frame_skip, int) or frame_skip <= 0:
        raise InputError(f"frame_skip must be a positive integer, got {frame_skip!r}.")

    kwargs: dict[str, Any] = {}
    if from_pixels:
        kwargs.update(
            from_pixels=True,
            # Without "state" only the image is kept; with it the proprioceptive entries stay.
            pixels_only="state" not in modes,
            camera_id=camera_id,
            render_kwargs={"height": image_size, "width": image_size},
        )
    base = _DMControlEnv(domain, task, _seed=seed, frame_skip=frame_skip, device=device, **kwargs)
    env = TransformedEnv(base, DoubleToFloat())
    if "state" in modes:
        state_keys = [k for k in base.observation_spec.keys() if k != "pixels"]
        for key in state_keys:
            ndim = len(base.observation_spec[key].shape)
            if ndim > 1:  # e.g. manipulator's arm_pos [8, 2]
                env.append_transform(
                    FlattenObservation(-ndim, -1, in_keys=[key], allow_positive_dim=False)
                )
        env.append_transform(CatTensors(in_keys=state_keys, out_key="state", sort=False))
    env.append_transform(StepCounter())
    if seed is not None:
        env.set_seed(seed)
    return env
