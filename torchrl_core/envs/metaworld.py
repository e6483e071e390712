"""Meta-World v3 as TorchRL environments with point-cloud, agent-state and object-state observations."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import (
    Compose,
    GymWrapper,
    RenameTransform,
    StepCounter,
    TensorDictPrimer,
    TransformedEnv,
)
from torchrl.envs.gym_like import default_info_dict_reader

from torchrl_core.envs.point_cloud import (
    DEFAULT_CROP_BOX,
    FPS_BACKENDS,
    DepthCamera,
    check_crop_box,
)
from torchrl_core.errors import InputError
from torchrl_core.tasks import resolve_task_name, task_id

__all__ = [
    "MAX_EPISODE_STEPS",
    "METAWORLD_CAMERAS",
    "OBS_MODES",
    "MetaWorldGymEnv",
    "make_metaworld_env",
]

OBS_MODES = ("point_cloud", "agent_pos", "state", "pixels", "full_state")
"""Observation modes. ``full_state`` is Meta-World's raw 39-d vector (goal included): what the
scripted experts read, kept apart so that a policy only sees the goal when it asks for it."""

METAWORLD_CAMERAS = (
    "topview",
    "corner",
    "corner2",
    "corner3",
    "corner4",
    "behindGripper",
    "gripperPOV",
)
"""The cameras of every Meta-World v3 scene. ``corner4`` is DP3's (moved) ``corner2``."""

MAX_EPISODE_STEPS = 500  # Meta-World's own horizon; stepping past it raises inside the env.

_STATE_DIM = 18  # hand xyz, gripper opening, two objects' position + quaternion (padded)
_ROBOT_STATE = slice(0, 4)  # the entries of "state" that describe the robot: hand xyz, gripper
_GOAL_SLICE = slice(36, 39)


def _check_obs_modes(obs: str | Sequence[str]) -> tuple[str, ...]:
    modes = (obs,) if isinstance(obs, str) else tuple(obs)
    if not modes:
        raise InputError(f"obs must name at least one observation mode out of {OBS_MODES}.")
    unknown = [m for m in modes if m not in OBS_MODES]
    if unknown:
        raise InputError(
            f"Unknown observation mode(s) {unknown}; accepted: {', '.join(OBS_MODES)}."
        )
    return tuple(dict.fromkeys(modes))


class MetaWorldGymEnv(gymnasium.Env):
    """A Meta-World v3 task as a gymnasium env with dictionary observations.

    Differences with ``gymnasium.make("Meta-World/MT1", ...)``, each on purpose:

    - initial states are drawn at random from the task's full reset distribution by a seeded
      generator (``reset(seed=s)`` is honoured), instead of MT1's 50 fixed configurations;
    - ``info["success"]`` is latched: true from the first successful step on (Meta-World's own
      flag is recomputed from the state and can fall back to false);
    - ``terminate_on_success`` ends the episode at the first success;
    - observations are the modes of :data:`OBS_MODES`.

    Use :func:`make_metaworld_env` for the TorchRL env; this class is its gymnasium core.

    Examples:
        >>> env = MetaWorldGymEnv("drawer-open", obs=("state", "agent_pos"), max_episode_steps=2)
        >>> obs, info = env.reset(seed=0)
        >>> obs["state"].shape, obs["agent_pos"].shape, info["success"]
        ((18,), (9,), array(False))
        >>> np.array_equal(env.reset(seed=0)[0]["state"], obs["state"])  # seeded reset
        True
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
        >>> terminated, truncated
        (False, False)
        >>> env.step(np.zeros(4, dtype=np.float32))[3]  # truncated at max_episode_steps
        True
        >>> env.close()
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        task: str,
        obs: Sequence[str] = ("point_cloud", "agent_pos"),
        *,
        num_points: int = 512,
        camera: str = "corner4",
        image_size: int = 128,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        remove_robot: bool = False,
        terminate_on_success: bool = False,
        include_goal: bool = False,
        goal_marker: bool = False,
        crop_box: Sequence[Sequence[float]] = DEFAULT_CROP_BOX,
        fps_backend: str = "auto",
    ) -> None:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        self.task = resolve_task_name(task)
        self.obs_modes = _check_obs_modes(obs)
        if not isinstance(num_points, int) or num_points <= 0:
            raise InputError(f"num_points must be a positive integer, got {num_points!r}.")
        if not isinstance(max_episode_steps, int) or not 0 < max_episode_steps <= MAX_EPISODE_STEPS:
            raise InputError(
                f"max_episode_steps must be an integer in [1, {MAX_EPISODE_STEPS}] (Meta-World's "
                f"horizon), got {max_episode_steps!r}."
            )
        if fps_backend not in FPS_BACKENDS:
            raise InputError(
                f"Unknown FPS backend {fps_backend!r}; accepted: {', '.join(FPS_BACKENDS)}."
            )
        self.num_points = num_points
        self.max_episode_steps = max_episode_steps
        self.remove_robot = remove_robot
        self.terminate_on_success = terminate_on_success
        self.include_goal = include_goal
        self.goal_marker = bool(goal_marker)
        self.fps_backend = fps_backend

        # The goal-observable class draws a fresh random task per reset when its rand vec is not
        # frozen; seeded_rand_vec makes it draw from the env's own (seedable) generator.
        self._mw = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{self.task}-goal-observable"](seed=0)
        self._mw._freeze_rand_vec = False
        self._mw.seeded_rand_vec = True

        self._camera: DepthCamera | None = None
        self._camera_modes = "point_cloud" in self.obs_modes or "pixels" in self.obs_modes
        if self._camera_modes:
            # Validate the camera now (clear error) but create the GL context lazily, in the
            # process that renders: a ParallelEnv worker must not inherit the parent's context.
            names = DepthCamera.camera_names(self._mw.model)
            if camera not in names:
                raise InputError(f"Unknown camera {camera!r}; Meta-World has: {', '.join(names)}.")
            if not isinstance(image_size, int) or image_size <= 0:
                raise InputError(f"image_size must be a positive integer, got {image_size!r}.")
            crop_box = check_crop_box(crop_box)
        self.camera = camera
        self.image_size = image_size
        self.crop_box = crop_box

        self.observation_space = gymnasium.spaces.Dict(self._obs_spaces())
        self.action_space = self._mw.action_space
        self._t = 0
        self._success = False

    def _obs_spaces(self) -> dict[str, gymnasium.spaces.Space]:
        def box(*shape: int) -> gymnasium.spaces.Box:
            return gymnasium.spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)

        spaces = {
            "point_cloud": box(self.num_points, 3),
            "agent_pos": box(9),
            "state": box(_STATE_DIM + 3 * self.include_goal),
            "pixels": gymnasium.spaces.Box(
                0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8
            ),
            "full_state": box(39),
        }
        return {m: spaces[m] for m in self.obs_modes}

    @property
    def depth_camera(self) -> DepthCamera:
        if self._camera is None:
            self._camera = DepthCamera(
                self._mw.model,
                self.camera,
                image_size=self.image_size,
                crop_box=self.crop_box,
                goal_marker=self.goal_marker,
                # Antialiasing is for RGB only: a point-cloud-only env renders faster without.
                multisample="pixels" in self.obs_modes,
            )
        return self._camera

    def _observe(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        mw, out = self._mw, {}
        for mode in self.obs_modes:
            if mode == "point_cloud":
                out[mode] = self.depth_camera.point_cloud(
                    mw.data,
                    self.num_points,
                    remove_robot=self.remove_robot,
                    fps_backend=self.fps_backend,
                )
            elif mode == "agent_pos":
                out[mode] = np.concatenate(
                    [
                        mw.get_endeff_pos(),  # the hand body, as DP3
                        mw._get_site_pos("rightEndEffector"),
                        mw._get_site_pos("leftEndEffector"),
                    ]
                ).astype(np.float32)
            elif mode == "state":
                parts = [raw[:_STATE_DIM]] + ([raw[_GOAL_SLICE]] if self.include_goal else [])
                out[mode] = np.concatenate(parts).astype(np.float32)
                if self.remove_robot:
                    # zeroed, not dropped: the shape stays that of the robot's own view, as the
                    # cloud keeps its point count, so one encoder reads both views
                    out[mode][_ROBOT_STATE] = 0.0
            elif mode == "pixels":
                out[mode] = self.depth_camera.rgb(mw.data)
            else:
                out[mode] = raw.astype(np.float32)
        return out

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._mw.seed(int(seed))
        raw, _ = self._mw.reset()
        if self.goal_marker and self._camera_modes:
            # Meta-World moves the goal site after its last forward pass: without one, the
            # first frame would draw the marker where the previous episode's goal was.
            mujoco.mj_forward(self._mw.model, self._mw.data)
        self._t, self._success = 0, False
        return self._observe(raw), {"success": np.asarray(False)}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict]:
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        raw, reward, _, _, info = self._mw.step(action)
        self._t += 1
        success_now = bool(info["success"])
        self._success = self._success or success_now
        terminated = self.terminate_on_success and success_now
        truncated = self._t >= self.max_episode_steps and not terminated
        return (
            self._observe(raw),
            float(reward),
            terminated,
            truncated,
            {"success": np.asarray(self._success)},
        )

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None
        self._mw.close()


class _MetaWorldGymWrapper(GymWrapper):
    """:class:`~torchrl.envs.GymWrapper` with a direct step for :class:`MetaWorldGymEnv`.

    The generic step encodes every entry through its spec, normalises the done flags of any gym
    API and runs the info readers; for this env, whose outputs are known (arrays of the spec's
    dtype and shape, Python bools, a float reward, the latched success), that costs about as
    much as Meta-World's own step in state mode. This step builds the same tensordict (same
    keys in the same order, dtypes, shapes and values) directly; frame skip or other info
    readers take the generic step.
    """

    def _set_success_reader(self) -> None:
        self._success_reader = default_info_dict_reader(
            ["success"], spec=Composite(success=Categorical(2, shape=(), dtype=torch.bool))
        )
        self.set_info_dict_reader(self._success_reader)
        # The specs are complete now; reading them through the env's properties every step
        # costs more than the conversions themselves.
        obs_spec = self.observation_spec
        self._obs_layout = {
            key: (obs_spec[key].dtype, obs_spec[key].shape) for key in obs_spec.keys()
        }
        self._step_keys = (self.action_key, self.reward_key, self.reward_spec.dtype)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        readers = self.info_dict_reader
        if self.wrapper_frame_skip != 1 or readers != [getattr(self, "_success_reader", None)]:
            return super()._step(tensordict)
        action_key, reward_key, reward_dtype = self._step_keys
        # As read_action: the action spec is continuous, so to_numpy is detach().cpu().numpy().
        action = tensordict.get(action_key).detach().cpu().numpy()
        obs, reward, terminated, truncated, info = self._env.step(action)
        if "state" in obs:  # GymWrapper's name for it, moved last as read_obs does
            obs["observation"] = obs.pop("state")
        out = {}
        for key, value in obs.items():
            tensor = torch.as_tensor(value)  # shares memory, as spec.encode does
            if (tensor.dtype, tensor.shape) != self._obs_layout[key]:
                tensor = self.observation_spec[key].encode(value, ignore_device=True)
            out[key] = tensor
        out[reward_key] = torch.tensor([reward], dtype=reward_dtype)
        out["truncated"] = torch.tensor([bool(truncated)])
        out["done"] = torch.tensor([bool(terminated or truncated)])
        out["terminated"] = torch.tensor([bool(terminated)])
        out["success"] = torch.as_tensor(info["success"])  # what the success reader writes
        td = TensorDict._new_unsafe(out, batch_size=tensordict.batch_size)
        return td if self.device is None else td.to(self.device)


def make_metaworld_env(
    task: str,
    *,
    obs: str | Sequence[str] = ("point_cloud", "agent_pos"),
    num_points: int = 512,
    camera: str = "corner4",
    image_size: int = 128,
    seed: int | None = 0,
    max_episode_steps: int = MAX_EPISODE_STEPS,
    remove_robot: bool = False,
    terminate_on_success: bool = False,
    include_goal: bool = False,
    goal_marker: bool = False,
    crop_box: Sequence[Sequence[float]] = DEFAULT_CROP_BOX,
    fps_backend: str = "auto",
    device: torch.device | str | None = None,
) -> TransformedEnv:
    """A Meta-World v3 task as a TorchRL environment.

    Observations (any combination, each a key of the same name):

    - ``"point_cloud"``: ``[num_points, 3]`` world-frame cloud (depth render -> unprojection ->
      crop box -> farthest point sampling), optionally without the robot arm;
    - ``"agent_pos"``: ``[9]`` end-effector (hand) xyz and both fingertips' xyz;
    - ``"state"``: ``[18]`` object-centric state (hand, gripper, two objects' pose), ``[21]``
      with the goal position when ``include_goal=True``;
    - ``"pixels"``: ``[image_size, image_size, 3]`` uint8 RGB from the same camera;
    - ``"full_state"``: Meta-World's raw 39-d vector, goal included (what scripted experts read).

    Every step also carries ``"task_id"`` (int64, the index in :data:`ALL_TASKS`), ``"success"`` (bool, true once any step of the episode succeeded) and
    ``"step_count"``. Initial states are random and reproducible: ``seed`` fixes the sequence of
    episodes, and ``env.reset(seed=s)`` gives the initial state of seed ``s``.

    Args:
        task: one of the 50 Meta-World v3 tasks, with or without ``-v3``.

    Keyword Args:
        obs: observation mode(s) out of :data:`OBS_MODES`.
        num_points: points per cloud (> 0).
        camera: Meta-World camera; ``corner4`` is DP3's view.
        image_size: render size in pixels (depth and RGB).
        seed: seed of the episode sequence (``None`` leaves the env unseeded).
        max_episode_steps: horizon, at most 500 (Meta-World's own limit).
        remove_robot: an observation free of the embodiment: the robot's points are dropped
            from the cloud (segmentation-exact) and the hand and gripper entries of ``"state"``
            (its first 4) are zeroed, leaving the objects. ``"agent_pos"``, ``"pixels"`` and
            ``"full_state"`` are unchanged.
        terminate_on_success: end the episode at the first success.
        include_goal: add the goal position to ``"state"``.
        goal_marker: draw the goal site in ``"point_cloud"`` and ``"pixels"`` (the goal visible,
            as in DP3's renders, which draw every site); ``False`` hides every site marker.
            In 8 of the 11 Hard and Very Hard tasks the goal is drawn at random per episode, so
            a policy that cannot see it can only aim at the average goal.
        crop_box: world-frame box kept in the cloud, ``((x0, x1), (y0, y1), (z0, z1))``;
            default :data:`~torchrl_core.envs.WORKSPACE_CROP_BOX` (objects and gripper, not the
            robot's base).
        fps_backend: ``"auto"``, ``"fpsample"``, ``"numpy"`` or ``"torch"``.
        device: device of the output tensors.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_metaworld_env("reach", obs=("point_cloud", "agent_pos"), num_points=64, image_size=64)
        >>> check_env_specs(env)
        >>> td = env.rollout(3)
        >>> td["next", "point_cloud"].shape
        torch.Size([3, 64, 3])
        >>> env.close()
    """
    gym_env = MetaWorldGymEnv(
        task,
        obs=_check_obs_modes(obs),
        num_points=num_points,
        camera=camera,
        image_size=image_size,
        max_episode_steps=max_episode_steps,
        remove_robot=remove_robot,
        terminate_on_success=terminate_on_success,
        include_goal=include_goal,
        goal_marker=goal_marker,
        crop_box=crop_box,
        fps_backend=fps_backend,
    )
    base = _MetaWorldGymWrapper(gym_env, device=device)
    base._set_success_reader()
    # Every step says which task it is (a constant, shape [] like the datasets' entry), so
    # multi-task pipelines (goal prototypes, batched envs over several tasks) need no bookkeeping.
    primer = TensorDictPrimer(
        task_id=Unbounded((), dtype=torch.int64), default_value=task_id(gym_env.task)
    )
    env = TransformedEnv(base, Compose(StepCounter(), primer))
    if "state" in gym_env.obs_modes:
        # GymWrapper renames a "state" entry to "observation" (gym's convention); name it back.
        env.append_transform(RenameTransform(in_keys=["observation"], out_keys=["state"]))
    if seed is not None:
        env.set_seed(seed)
    return env
