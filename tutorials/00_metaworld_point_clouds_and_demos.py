# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: -all
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
# ---

# %% [markdown]
# # Meta-World point clouds and action-free demonstrations
#
# **What you will learn**
#
# - how to build a Meta-World v3 task as a TorchRL environment with point-cloud observations;
# - what the cloud looks like with and without the robot arm;
# - how to generate robot, action-free and failed demonstrations and load them as a TorchRL replay buffer.
#
# Everything runs on a laptop CPU in about a minute. Open it in Jupyter, or run it as a script
# with `python tutorials/00_metaworld_point_clouds_and_demos.py` (figures also go to
# `outputs/tutorial_00/`).

# %% [markdown]
# Import `torchrl_core` first: it picks MuJoCo's headless OpenGL backend (OSMesa) before anything
# imports mujoco.

# %%
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
from torchrl.data import SliceSampler
from torchrl.envs.utils import check_env_specs

import torchrl_core  # noqa: F401
from torchrl_core.data import (
    DemoDataset,
    DemoSpec,
    ObservationConfig,
    ScriptedDemonstrator,
    generate_demo_dataset,
)
from torchrl_core.envs import TASK_INSTRUCTIONS, make_metaworld_env

OUT = Path("outputs/tutorial_00")
OUT.mkdir(parents=True, exist_ok=True)

# %% [markdown]
# ## An environment with point clouds
# `make_metaworld_env` returns a `TransformedEnv`. We ask for the point cloud, the 9-d agent
# position and Meta-World's raw state (which the scripted expert reads). The initial state is random
# and reproducible: `reset(seed=s)` always gives the same one.

# %%
task = "drawer-open"
env = make_metaworld_env(task, obs=("point_cloud", "agent_pos", "full_state"), num_points=512)
check_env_specs(env)
expert = ScriptedDemonstrator(task)
traj = env.rollout(300, expert, auto_reset=False, tensordict=env.reset(seed=0))
print(
    f"{TASK_INSTRUCTIONS[task + '-v3']!r}: {traj.shape[0]} steps, success={bool(traj['next', 'success'][-1])}"
)

# %% [markdown]
# ## The same frame with and without the robot
# `remove_robot=True` drops the arm's points (exact, from the segmentation the depth pass draws
# anyway): the observation then shows the outcome, not the embodiment.

# %%
no_robot = make_metaworld_env(task, obs=("point_cloud",), num_points=512, remove_robot=True)
clouds = {
    "with robot": env.reset(seed=0)["point_cloud"],
    "robot removed": no_robot.reset(seed=0)["point_cloud"],
}
fig = plt.figure(figsize=(10, 4.5))
for i, (title, cloud) in enumerate(clouds.items()):
    ax = fig.add_subplot(1, 2, i + 1, projection="3d")
    ax.scatter(cloud[:, 0], cloud[:, 1], cloud[:, 2], s=2, c=cloud[:, 2], cmap="viridis")
    ax.set_title(f"{task}, {title}")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.view_init(elev=25, azim=-60)
fig.tight_layout()
fig.savefig(OUT / "point_clouds.png", dpi=120)
env.close()
no_robot.close()

# %% [markdown]
# ## Generating demonstrations
# Three kinds, each from its own range of seeds: robot demos (with actions), action-free demos (no
# actions; here from a *perturbed* demonstrator and without the arm, a different "embodiment"), and
# failed demos (a demonstrator that stops half-way). Two episodes each keep the tutorial fast.

# %%
obs = ObservationConfig(obs=("point_cloud", "agent_pos"), num_points=256)
visual = ObservationConfig(obs=("point_cloud", "agent_pos"), num_points=256, remove_robot=True)
root = Path(tempfile.mkdtemp())
paths = {
    kind: generate_demo_dataset(
        DemoSpec(task, kind, 2, observation=obs if kind == "robot" else visual), root / kind
    )
    for kind in ("robot", "action_free", "failed")
}

# %% [markdown]
# ## Loading them back
# `DemoDataset` is a TorchRL replay buffer over the memory-mapped data. With a `SliceSampler` it
# yields windows of consecutive steps that never cross an episode boundary.

# %%
for path in paths.values():
    ds = DemoDataset(path, batch_size=4 * 8, sampler=SliceSampler(slice_len=8, traj_key="episode"))
    window = ds.sample().reshape(4, 8)
    print(
        f"{ds}\n  sampled {tuple(window.batch_size)} windows, action stored: {'action' in window.keys()}"
    )

# %% [markdown]
# ## Conclusion
# You built a point-cloud Meta-World environment, saw what robot removal does, and generated the three
# kinds of demonstrations CORE learns from. `torchrl-core generate --help` does the same at scale.
#
# **Further reading**: `docs/demonstrations.md` (the on-disk format and keys) and the CORE paper's
# Method section.
