"""Environment factories: Meta-World v3 with point clouds and dm_control (the task table is
:mod:`torchrl_core.tasks`, re-exported here)."""

from __future__ import annotations

import torchrl_core.envs._gl  # noqa: F401  (must run before mujoco is imported)
from torchrl_core.envs.dm_control import DMC_OBS_MODES, make_dmcontrol_env
from torchrl_core.envs.metaworld import (
    MAX_EPISODE_STEPS,
    METAWORLD_CAMERAS,
    OBS_MODES,
    MetaWorldGymEnv,
    make_metaworld_env,
)
from torchrl_core.envs.point_cloud import (
    CROP_BOXES,
    DEFAULT_CROP_BOX,
    TABLE_CROP_BOX,
    WORKSPACE_CROP_BOX,
    CropBox,
    DepthCamera,
    crop_points,
    farthest_point_sample,
    unproject_depth,
)
from torchrl_core.tasks import (  # the task table, re-exported beside the envs that run it
    ALL_TASKS,
    TASK_GROUPS,
    TASK_INSTRUCTIONS,
    resolve_task_name,
    task_group,
    task_id,
)

__all__ = [
    "ALL_TASKS",
    "CROP_BOXES",
    "DEFAULT_CROP_BOX",
    "CropBox",
    "DMC_OBS_MODES",
    "MAX_EPISODE_STEPS",
    "METAWORLD_CAMERAS",
    "OBS_MODES",
    "TASK_GROUPS",
    "TASK_INSTRUCTIONS",
    "TABLE_CROP_BOX",
    "WORKSPACE_CROP_BOX",
    "DepthCamera",
    "MetaWorldGymEnv",
    "crop_points",
    "farthest_point_sample",
    "make_dmcontrol_env",
    "make_metaworld_env",
    "resolve_task_name",
    "task_group",
    "task_id",
    "unproject_depth",
]
