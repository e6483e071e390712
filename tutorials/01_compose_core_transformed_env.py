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
# # Compose CORE into a TransformedEnv
#
# **What you will learn**
#
# - how CORE's two conditioning vectors enter a TorchRL environment as *transforms*:
#   `OutcomeEmbeddingTransform` writes the outcome embedding `z_t = f_phi(O_t)` of every
#   observation, `GoalPrototypeTransform` appends the task's goal prototype `z_goal`;
# - how each transform changes the observation spec (the keys `z_t` / `z_goal` and their shapes),
#   and how `check_env_specs` verifies the result;
# - where the goal prototype comes from: terminal embeddings of action-free demos, clustered
#   (paper, equation 5);
# - that the same transforms work unchanged on a batched `SerialEnv`.
#
# It takes about a minute on a laptop CPU (no GPU, no download). Figures are shown inline and
# saved to `outputs/tutorial_01/`.

# %% [markdown]
# Import `torchrl_core` first: it picks MuJoCo's headless OpenGL backend before anything imports
# mujoco. We use TorchRL's own `TransformedEnv`, `Compose`, `SerialEnv` and `check_env_specs`.

# %%
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

import torchrl_core  # noqa: F401
from torchrl_core.data import (
    DemoDataset,
    DemoSpec,
    ObservationConfig,
    ScriptedDemonstrator,
    generate_demo_dataset,
)
from torchrl_core.envs import make_metaworld_env, task_id
from torchrl_core.modules import load_outcome_encoder
from torchrl_core.pipeline import (
    OutcomeTrainingConfig,
    build_prototype_bank,
    terminal_embeddings,
    train_outcome_encoder,
)
from torchrl_core.prototypes import build_goal_prototype
from torchrl_core.transforms import GoalPrototypeTransform, OutcomeEmbeddingTransform

torch.manual_seed(0)
OUT = Path("outputs/tutorial_01")
OUT.mkdir(parents=True, exist_ok=True)
WORK = Path(tempfile.mkdtemp())  # demos, the encoder run and the bank go here

# %% [markdown]
# ## Parameters
# Tiny by default so that the notebook runs in about a minute. **For a real run**, generate ~50
# action-free demos (`NUM_DEMOS = 50`), train Stage I for minutes rather than seconds
# (`STAGE1_STEPS = 2000`, or use `torchrl-core train-encoder --scale cpu --max-minutes 5`), and keep
# the library's prototype defaults (`NUM_CLUSTERS, TOP_K = 8, 3`).

# %%
TASK = "drawer-open"
NUM_POINTS = 128  # points per cloud: the env, the demos and the encoder all use this size
NUM_DEMOS = 4  # action-free demos generated for Stage I and the prototype
STAGE1_STEPS = 40  # Stage-I gradient steps (seconds on a CPU); 2000+ for a real encoder
NUM_CLUSTERS, TOP_K = 3, 2  # K-Means clusters and how many of the biggest to average
ROLLOUT_STEPS = 150

# %% [markdown]
# ## A tiny outcome encoder
# CORE's transforms need a frozen Stage-I encoder `f_phi`. Tutorial 00 explains the demos; here
# we generate a few action-free demos of the task (observations only, no actions) and train the
# `cpu` preset (a small PointNet) for a few seconds with the pipeline's Stage-I loop. **This
# encoder is barely trained**: it is enough to show the plumbing, not to judge CORE. Every number
# below that depends on it is noise at this scale.

# %%
observation = ObservationConfig(obs=("point_cloud",), num_points=NUM_POINTS)
action_free = generate_demo_dataset(
    DemoSpec(TASK, "action_free", NUM_DEMOS, observation=observation),
    WORK / "demos" / TASK / "action_free",
    progress=False,
)
result = train_outcome_encoder(
    OutcomeTrainingConfig(
        data=[str(action_free)],
        out=str(WORK / "encoder"),
        preset="cpu",
        obs_key="point_cloud",
        max_steps=STAGE1_STEPS,
        batch_size=16,
        logger="",  # no logger for a tutorial; "csv" or "tensorboard" in a real run
    ),
    progress=False,
)
encoder, encoder_config, _ = load_outcome_encoder(result.encoder_path)
print(f"{result.steps} Stage-I steps in {result.seconds:.1f} s; embed_dim = {encoder.embed_dim}")
print(
    "held-out diagnostics (noise at this scale):",
    {
        k: round(v, 3)
        for k, v in result.diagnostics.items()
        if k in ("terminal_retrieval_top1", "ttg_mae", "terminal_auroc") and v is not None
    },
)

# %% [markdown]
# ## The goal prototype, from terminal embeddings
# Stage II embeds the *terminal window* (last `w = 5` observations) of every successful
# action-free demo with the frozen encoder, runs K-Means on those embeddings, keeps the `TOP_K`
# biggest clusters and averages their centres (equation 5). `terminal_embeddings` and
# `build_goal_prototype` are the two steps; `build_prototype_bank` does both for every task
# and records how the prototype was made (and which encoder it belongs to).

# %%
z_terminal = terminal_embeddings(encoder, DemoDataset(action_free), obs_key="point_cloud")
z_goal = build_goal_prototype(z_terminal, num_clusters=NUM_CLUSTERS, top_k=TOP_K)
bank = build_prototype_bank(
    encoder,
    action_free,
    obs_key="point_cloud",
    num_clusters=NUM_CLUSTERS,
    top_k=TOP_K,
    encoder_path=result.encoder_path,
)
print(f"{z_terminal.shape[0]} terminal embeddings -> z_goal of shape {tuple(z_goal.shape)}")
print(bank)
print("bank prototype == build_goal_prototype:", torch.allclose(bank[TASK], z_goal, atol=1e-5))

# %% [markdown]
# ## The base environment and its observation spec
# `make_metaworld_env` already is a `TransformedEnv` (a step counter and a `task_id` primer).
# We ask for the point cloud, the agent position and Meta-World's raw state (`full_state`, which
# only the scripted expert reads). Note the keys before adding anything.


# %%
def show_spec(env, title):
    """Prints each observation key with its shape and dtype."""
    print(title)
    for key, spec in env.observation_spec.items(True, True):
        print(f"  {str(key):14s} {str(tuple(spec.shape)):12s} {spec.dtype}")


env = make_metaworld_env(
    TASK, obs=("point_cloud", "agent_pos", "full_state"), num_points=NUM_POINTS, seed=0
)
show_spec(env, "base env:")

# %% [markdown]
# ## Step 1: `z_t`, the outcome embedding of each observation
# `OutcomeEmbeddingTransform` freezes the encoder (eval mode, no gradients) and runs it on
# `point_cloud` at every reset and step. It registers `z_t` in the observation spec as an
# `Unbounded([D])` float32 entry; building the spec runs the encoder once on a zero cloud, so a
# mismatched encoder fails here rather than mid-rollout.

# %%
env.append_transform(OutcomeEmbeddingTransform(encoder, in_keys=["point_cloud"], out_keys=["z_t"]))
show_spec(env, "after OutcomeEmbeddingTransform:")

# %% [markdown]
# ## Step 2: `z_goal`, the task's goal prototype
# `GoalPrototypeTransform` reads each entry's `task_id` and writes that task's prototype as
# `z_goal`, constant over the episode. It accepts a bank, a `{task_id: tensor}` dict or a single
# tensor. The policy's condition is then `g_t = [z_t; z_goal]` (paper, equation 6).

# %%
env.append_transform(GoalPrototypeTransform(bank))
show_spec(env, "after GoalPrototypeTransform:")
print("transforms, in order:", [type(t).__name__ for t in env.transform])

# %% [markdown]
# ## Check the specs, then roll out
# `check_env_specs` runs a short rollout and compares every entry with the declared specs (keys,
# shapes, dtypes): it is the test to run after composing transforms. Then we roll out the
# scripted expert (which solves the task) and, for comparison, random actions, from the same
# initial state. In both, `z_t` changes at each step while `z_goal` stays fixed.

# %%
check_env_specs(env)
expert = ScriptedDemonstrator(TASK)
with torch.no_grad():
    rollouts = {
        "scripted expert": env.rollout(
            ROLLOUT_STEPS, expert, tensordict=env.reset(seed=10_000_000)
        ),
        "random actions": env.rollout(ROLLOUT_STEPS, tensordict=env.reset(seed=10_000_000)),
    }
for name, traj in rollouts.items():
    print(
        f"{name}: {traj.shape[0]} steps, success={bool(traj['next', 'success'].any())}, "
        f"z_t {tuple(traj['next', 'z_t'].shape)}, z_goal {tuple(traj['next', 'z_goal'].shape)}"
    )
traj = rollouts["scripted expert"]
assert torch.equal(traj["next", "z_goal"][0], traj["next", "z_goal"][-1])

# %% [markdown]
# ## How close is `z_t` to `z_goal` along the rollout?
# Both vectors are unit norm, so their dot product is the cosine similarity. With a trained
# encoder, the expert's curve should climb towards the goal as the drawer opens (the dashed line
# marks its first success), and random actions' should not. When we ran this notebook it did,
# but this is one episode of one task with a few-second encoder trained on a handful of demos:
# **an illustration of the keys, not a measurement**. Rerun with the real-run parameters before
# reading anything into it. The right panel is the last cloud of the expert's rollout.

# %%
fig = plt.figure(figsize=(11, 4))
ax = fig.add_subplot(1, 2, 1)
for name, traj in rollouts.items():
    cosine = (traj["next", "z_t"] * traj["next", "z_goal"]).sum(-1)
    ax.plot(cosine, label=name)
first_success = int(rollouts["scripted expert"]["next", "success"].float().argmax())
ax.axvline(first_success, color="grey", linestyle="--", label="expert's first success")
ax.set_xlabel("step")
ax.set_ylabel("cos(z_t, z_goal)")
ax.set_title(f"{TASK}: outcome embedding vs goal prototype")
ax.legend()
cloud = rollouts["scripted expert"]["next", "point_cloud"][-1]
ax3d = fig.add_subplot(1, 2, 2, projection="3d")
ax3d.scatter(cloud[:, 0], cloud[:, 1], cloud[:, 2], s=3, c=cloud[:, 2], cmap="viridis")
ax3d.set_title(f"last observation ({NUM_POINTS} points)")
ax3d.view_init(elev=25, azim=-60)
fig.tight_layout()
fig.savefig(OUT / "cosine_to_goal.png", dpi=120)
plt.show()
env.close()

# %% [markdown]
# ## The same transforms on a batched environment
# A `SerialEnv` steps several envs as one batch `[N]` (a `ParallelEnv` would use one process each).
# Putting the CORE transforms *around* the batched env encodes all `N` clouds in one encoder call;
# the specs gain a leading `[N]`. `torchrl_core.pipeline.make_policy_env` builds exactly this for
# Stage III, plus an `InitTracker` and `CatFrames` observation history.


# %%
def make_env(seed):
    return make_metaworld_env(
        TASK, obs=("point_cloud", "agent_pos"), num_points=NUM_POINTS, seed=seed
    )


batched = TransformedEnv(
    SerialEnv(2, [lambda: make_env(0), lambda: make_env(1)]),
    Compose(OutcomeEmbeddingTransform(encoder), GoalPrototypeTransform(bank)),
)
check_env_specs(batched)
show_spec(batched, "SerialEnv(2) + CORE transforms:")
with torch.no_grad():
    short = batched.rollout(5)
print(
    "rollout",
    tuple(short.batch_size),
    "z_t",
    tuple(short["next", "z_t"].shape),
    "z_goal",
    tuple(short["next", "z_goal"].shape),
    "task_id",
    short["task_id"][:, 0].tolist(),
    "=",
    task_id(TASK),
)
batched.close()

# %% [markdown]
# ## Conclusion
# CORE enters TorchRL as two ordinary transforms: `OutcomeEmbeddingTransform` (`z_t`, every step)
# and `GoalPrototypeTransform` (`z_goal`, per task), composed in a `TransformedEnv`, single or
# batched, with specs that `check_env_specs` accepts. The same `OutcomeEmbeddingTransform` also
# runs as a replay-buffer transform, at sample time or at write time to cache `z_t`.
#
# **Further reading**: `docs/stage2_and_transforms.md` (the transforms and the bank),
# `docs/stage1_outcome_encoder.md` (training a real encoder), `docs/stage3_policies.md`
# (`make_policy_env` and the policies that read `[z_t; z_goal]`), and the CORE paper's
# equations 5-6.
