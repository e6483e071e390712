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
# # Reuse `TerminalNCELoss` and the auxiliary losses inside another TorchRL agent
#
# CORE's Stage-I losses are ordinary TorchRL `LossModule`s. Nothing ties them to CORE's own
# training loop: any agent whose observation encoder you can hand them can add them as an
# auxiliary representation loss. Here the agent is TorchRL's own behaviour cloning
# (`torchrl.objectives.BCLoss`) on a Meta-World task, and its encoder is shared with a CORE head:
#
# $$\mathcal{L} = \mathcal{L}_{BC} + \lambda_{NCE}\,\mathcal{L}_{NCE} + \lambda_{ttg}\,\mathcal{L}_{ttg}$$
#
# **What you will learn**
#
# - how to share one observation encoder between a TorchRL agent and CORE's `TerminalNCELoss` and
#   `TimeToGoalLoss`;
# - how `set_keys` points the CORE losses at the agent's observation key;
# - how to turn the episodes of a TorchRL `Collector` (stored in a `ReplayBuffer`) into CORE's
#   terminal contrastive batches with the library's sampler;
# - what to expect at a tiny budget: the wiring works and the auxiliary terms train, but this run
#   says nothing about whether they help the agent.
#
# It runs in about a minute on a laptop CPU (a few thousand environment frames, state
# observations). Figures go inline and to `outputs/tutorial_04/`.

# %% [markdown]
# Import `torchrl_core` first: it picks MuJoCo's headless OpenGL backend before mujoco is imported.

# %%
import time
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MLP
from torchrl.objectives import BCLoss

import torchrl_core  # noqa: F401
from torchrl_core.data import ScriptedDemonstrator, make_terminal_contrastive_buffer
from torchrl_core.envs import make_metaworld_env
from torchrl_core.modules import OutcomeEncoder, OutcomeHeads, StateEncoder
from torchrl_core.objectives import TerminalNCELoss, TimeToGoalLoss

OUT = Path("outputs/tutorial_04")
OUT.mkdir(parents=True, exist_ok=True)
torch.manual_seed(0)

# %% [markdown]
# ## Parameters
# Tiny on purpose. For a real run: `TOTAL_FRAMES` in the tens of thousands, `UPDATES_PER_ROUND`
# around 100, more held-out and evaluation episodes, several seeds, and, to match CORE's setting,
# point clouds instead of states (`OBS_KEY = "point_cloud"` with a `PointNetEncoder` backbone).

# %%
TASK = "drawer-open"
OBS_KEY = "state"  # the agent's observation: Meta-World's 18-d object-centric state
TOTAL_FRAMES = 2_000  # expert frames collected for training (~22 episodes of ~90 steps)
EPISODES_PER_ROUND = 2  # whole episodes the collector yields between two rounds of updates
UPDATES_PER_ROUND = 25
BC_BATCH = 128
CORE_BATCH = 64  # anchor / positive rows per CORE batch
NUM_NEGATIVES = 8  # M
NUM_STEP_FRAMES = 4  # frames per row for the time-to-goal head
LAMBDA_NCE, LAMBDA_TTG = 0.1, 0.1
HELD_OUT_EPISODES = 4  # never trained on: terminal retrieval is measured on them
EVAL_EPISODES = 3  # closed-loop rollouts of each trained actor (a sanity check, not a result)
MAX_EPISODE_STEPS = 200

# %% [markdown]
# ## Why Meta-World and behaviour cloning
# The terminal InfoNCE contrasts the *last* frames of successful episodes (the outcome) with
# other frames. That needs episodes that end *because the task is done*: Meta-World with
# `terminate_on_success=True` ends each episode at its first success. dm_control tasks, by
# contrast, only end at their time limit, so their last frames are not outcomes. An online RL
# agent (SAC, TD3, PPO) trained for a few thousand frames would almost never succeed, leaving no
# successful terminal frames to contrast; behaviour cloning from the library's scripted expert
# gives successful episodes from the first one. The agent reads `"state"` only; the expert reads
# Meta-World's raw vector `"full_state"` (which includes the goal).


# %%
def make_env(seed: int):
    return make_metaworld_env(
        TASK,
        obs=(OBS_KEY, "full_state"),
        terminate_on_success=True,
        max_episode_steps=MAX_EPISODE_STEPS,
        seed=seed,
    )


env = make_env(seed=0)
check_env_specs(env)
expert = ScriptedDemonstrator(TASK)
action_dim = env.action_spec.shape[-1]
obs_dim = env.observation_spec[OBS_KEY].shape[-1]
print(f"{TASK}: {OBS_KEY} {obs_dim}-d, action {action_dim}-d")

# %% [markdown]
# ## The agent and its shared encoder
# One `StateEncoder` backbone is shared by two heads:
#
# - the actor: backbone -> MLP -> `"action"` (tanh), trained by TorchRL's `BCLoss` (mean squared
#   error to the expert's action);
# - CORE's head: `OutcomeEncoder(backbone)` adds a linear projection and L2 normalisation, giving
#   the outcome embedding `z` that `TerminalNCELoss` contrasts; `OutcomeHeads.time_to_goal` on `z`
#   is trained by `TimeToGoalLoss`.
#
# The CORE losses hold the encoder itself (not a functional copy), and `BCLoss` keeps references
# to the actor's own parameters, so one optimizer over all three losses trains one backbone with
# the gradients of all three. `nn.ModuleList(...).parameters()` lists each shared parameter once.
#
# The CORE losses read point clouds at `("anchor", "point_cloud")` and so on by default; the
# agent's observation is `"state"`, so we point them there with `set_keys`. That is the whole
# adaptation. We build two agents from the same seed: one with the auxiliary terms and one with
# `lambda = 0` (behaviour cloning alone, the CORE losses only *measured*), trained on the same data.


# %%
def make_agent(lambda_nce: float, lambda_ttg: float, seed: int = 0) -> dict:
    torch.manual_seed(seed)
    backbone = StateEncoder(in_dim=obs_dim, hidden_dims=(64, 64), out_dim=64)
    action_head = nn.Sequential(
        MLP(in_features=backbone.out_dim, out_features=action_dim, num_cells=[64]), nn.Tanh()
    )
    actor = TensorDictSequential(
        TensorDictModule(backbone, in_keys=[OBS_KEY], out_keys=["features"]),
        TensorDictModule(action_head, in_keys=["features"], out_keys=["action"]),
    )
    with warnings.catch_warnings():
        # TorchRL 0.14.1's BCLoss warns about its own missing class annotation; harmless.
        warnings.filterwarnings("ignore", message="The name target_actor_network_params")
        bc_loss = BCLoss(actor)

    outcome_encoder = OutcomeEncoder(backbone, embed_dim=32)  # shares `backbone`
    heads = OutcomeHeads(embed_dim=32, hidden=32)
    nce_loss = TerminalNCELoss(outcome_encoder, temperature=0.1)
    nce_loss.set_keys(
        anchor=("anchor", OBS_KEY),
        positive=("positive", OBS_KEY),
        negatives=("negatives", OBS_KEY),
    )  # shorthand: nce_loss.set_observation_key(OBS_KEY)
    ttg_loss = TimeToGoalLoss(outcome_encoder, heads.time_to_goal)
    ttg_loss.set_keys(observation=("step", OBS_KEY))

    params = nn.ModuleList([bc_loss, nce_loss, ttg_loss]).parameters()  # deduplicated
    return {
        "actor": actor,
        "bc": bc_loss,
        "nce": nce_loss,
        "ttg": ttg_loss,
        "lambda_nce": lambda_nce,
        "lambda_ttg": lambda_ttg,
        "optim": torch.optim.Adam(params, lr=1e-3),
        "log": {k: [] for k in ("frames", "bc", "nce", "ttg", "eval_acc", "eval_ttg_mae")},
    }


agents = {
    "BC": make_agent(0.0, 0.0),
    f"BC + CORE (lambda={LAMBDA_NCE})": make_agent(LAMBDA_NCE, LAMBDA_TTG),
}
example = next(iter(agents.values()))
print("BCLoss reads:         ", example["bc"].in_keys)
print("TerminalNCELoss reads:", example["nce"].in_keys)
print("TimeToGoalLoss reads: ", example["ttg"].in_keys)
shared = {id(p) for p in example["actor"][0].parameters()}
print(
    "backbone tensors trained by NCE:", len(shared & {id(p) for p in example["nce"].parameters()})
)

# %% [markdown]
# ## From collector episodes to CORE's batches
# `Collector(..., trajs_per_batch=n, traj_format="cat")` yields `n` *complete* episodes, flat and
# contiguous, each delimited by `("collector", "traj_ids")`; an episode that straddles two
# internal polls is held back until it ends. The complete episodes go into an ordinary
# `ReplayBuffer`: `BCLoss` samples `(state, action)` rows from it.
#
# For CORE we use the library's `make_terminal_contrastive_buffer`, because the collected data
# *are* demonstrations in its sense: complete episodes of one task with a success flag. It reads
# the keys of `DemoDataset` (`"episode"`, `"task_id"`, `"episode_success"`), so
# `as_demo_episodes` adds the two that the collector names differently (the env already writes
# `"task_id"`). Its sampler indexes the frames when it is built (terminal windows, negative
# pools), so we rebuild it after each new batch of episodes: a few milliseconds at this size.
# Episodes that end without success (here: hitting `MAX_EPISODE_STEPS`) would become failed
# terminals, the sampler's `failed_terminal` negatives, with no extra code.


# %%
def as_demo_episodes(batch: TensorDict) -> TensorDict:
    """Adds the per-episode labels `build_outcome_frames` reads to complete collector episodes."""
    traj_ids = batch["collector", "traj_ids"]
    _, inverse = torch.unique_consecutive(traj_ids, return_inverse=True)
    # success is latched by the env: an episode succeeded if its last step is a success
    last = torch.zeros(int(inverse.max()) + 1, dtype=torch.long).scatter_reduce(
        0, inverse, torch.arange(len(traj_ids)), "amax"
    )
    batch["episode"] = traj_ids
    batch["episode_success"] = batch["next", "success"][last][inverse]
    return batch


def collect(seed: int, episodes_per_batch: int, total_frames: int) -> Collector:
    return Collector(
        lambda: make_env(seed),
        expert,
        frames_per_batch=50,  # polling granularity: yields are whole episodes
        total_frames=total_frames,
        trajs_per_batch=episodes_per_batch,
        traj_format="cat",
        auto_register_policy_transforms=False,  # the expert needs no recurrent-state transforms
    )


def core_buffer(episodes: TensorDict, batch_size: int, seed: int = 0) -> ReplayBuffer:
    return make_terminal_contrastive_buffer(
        [episodes],
        obs_key=OBS_KEY,
        batch_size=batch_size,
        num_negatives=NUM_NEGATIVES,
        num_step_frames=NUM_STEP_FRAMES,
        seed=seed,
    )


# %% [markdown]
# ### A held-out set, encoded the same way
# A few episodes from another seed range, never trained on. One fixed CORE batch from them
# measures *terminal retrieval*: the fraction of anchors (and positives) whose positive, a
# terminal frame of another held-out episode, scores higher than all `M` negatives
# (`nce_accuracy`), plus the time-to-goal error (`ttg_mae`).

# %%
held_out_collector = collect(
    seed=10_000, episodes_per_batch=HELD_OUT_EPISODES, total_frames=MAX_EPISODE_STEPS * 10
)
held_out = as_demo_episodes(next(iter(held_out_collector)))
held_out_collector.shutdown()
eval_batch = core_buffer(held_out, batch_size=256, seed=1).sample()
print(
    f"held out: {HELD_OUT_EPISODES} episodes, {held_out.shape[0]} frames, "
    f"success {held_out['episode_success'].float().mean():.0%}"
)
print("CORE batch:", {str(k): tuple(v.shape) for k, v in eval_batch.items(True, True)})


# %% [markdown]
# ## Training
# One collection loop feeds both agents the same data. After each yield of whole episodes the
# replay buffer grows, the CORE buffer is rebuilt, and each agent takes `UPDATES_PER_ROUND`
# gradient steps on `loss_bc + lambda_nce * loss_nce + lambda_ttg * loss_ttg`. With `lambda = 0`
# the CORE losses are still computed (under `no_grad`) so that both agents are monitored alike.


# %%
def update(agent: dict, bc_batch: TensorDict, core_batch: TensorDict) -> dict:
    use_core = agent["lambda_nce"] > 0 or agent["lambda_ttg"] > 0
    loss_bc = agent["bc"](bc_batch)["loss_bc"]
    with torch.set_grad_enabled(use_core):
        nce, ttg = agent["nce"](core_batch), agent["ttg"](core_batch)
    loss = loss_bc
    if use_core:
        loss = loss + agent["lambda_nce"] * nce["loss_nce"] + agent["lambda_ttg"] * ttg["loss_ttg"]
    agent["optim"].zero_grad()
    loss.backward()
    agent["optim"].step()
    return {"bc": loss_bc.item(), "nce": nce["loss_nce"].item(), "ttg": ttg["loss_ttg"].item()}


@torch.no_grad()
def evaluate_core(agent: dict) -> tuple[float, float]:
    return (
        agent["nce"](eval_batch)["nce_accuracy"].item(),
        agent["ttg"](eval_batch)["ttg_mae"].item(),
    )


replay_buffer = ReplayBuffer(
    storage=LazyTensorStorage(TOTAL_FRAMES + 2 * MAX_EPISODE_STEPS),  # no wrap-around: see below
    sampler=RandomSampler(),
    batch_size=BC_BATCH,
)
start, frames = time.perf_counter(), 0
collector = collect(seed=0, episodes_per_batch=EPISODES_PER_ROUND, total_frames=TOTAL_FRAMES)
for episodes in collector:
    replay_buffer.extend(as_demo_episodes(episodes))
    frames += episodes.shape[0]
    core_rb = core_buffer(replay_buffer[:], CORE_BATCH, seed=frames)
    for _ in range(UPDATES_PER_ROUND):
        bc_batch, core_batch = replay_buffer.sample(), core_rb.sample()
        for agent in agents.values():
            metrics = update(agent, bc_batch, core_batch)
            for name, value in metrics.items():
                agent["log"][name].append(value)
    for agent in agents.values():
        acc, mae = evaluate_core(agent)
        agent["log"]["frames"].append(frames)
        agent["log"]["eval_acc"].append(acc)
        agent["log"]["eval_ttg_mae"].append(mae)
collector.shutdown()
print(f"{frames} frames, {len(replay_buffer)} stored, {time.perf_counter() - start:.1f} s")
for name, agent in agents.items():
    log = agent["log"]
    last = slice(-UPDATES_PER_ROUND, None)  # mean over the last round of updates
    print(
        f"{name:>24}: loss_bc {sum(log['bc'][last]) / UPDATES_PER_ROUND:.4f}  "
        f"loss_nce {sum(log['nce'][last]) / UPDATES_PER_ROUND:.3f}  "
        f"held-out retrieval {log['eval_acc'][-1]:.2f}  "
        f"held-out ttg MAE {log['eval_ttg_mae'][-1]:.3f}"
    )

# %% [markdown]
# `replay_buffer[:]` returns the stored rows in insertion order only while the storage has not
# wrapped around, which is why the capacity exceeds the frames collected: the CORE frames must
# keep each episode contiguous. For a long run with a bounded buffer, rebuild the CORE buffer
# from the episodes you keep (e.g. a `SliceSampler` over `"episode"`, or a list of recent ones).

# %% [markdown]
# ## Curves
# Left: the agent's own loss. Middle: the terminal InfoNCE on the training batches (dotted:
# `log(1 + M)`, the loss of embeddings that cannot tell frames apart). Right: terminal retrieval on
# the held-out episodes, once per round (dotted: chance, `1 / (1 + M)`).
#
# How to read them: with `lambda > 0` the InfoNCE falls within a few dozen updates. With
# `lambda = 0` the projection is never trained, yet its InfoNCE also falls, later: behaviour
# cloning alone shapes the shared backbone so that terminal states stand apart (on this task the
# 18-d state shows the drawer's position, which is the outcome). So on states held-out retrieval
# is high for both agents and says little about CORE; with point clouds and many tasks it is a
# harder test. The BC curves stay close; in our runs the auxiliary agent's ended a little higher
# (its backbone also serves the CORE terms). One seed at this size cannot tell whether that is a
# cost or noise.

# %%
fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
for name, agent in agents.items():
    log = agent["log"]
    axes[0].plot(log["bc"], label=name)
    axes[1].plot(log["nce"], label=name)
    axes[2].plot(log["frames"], log["eval_acc"], marker="o", label=name)
axes[0].set(title="BC loss (train)", xlabel="update", ylabel="MSE", yscale="log")
axes[1].set(title="terminal InfoNCE (train)", xlabel="update", ylabel="loss_nce")
axes[1].axhline(torch.log(torch.tensor(1.0 + NUM_NEGATIVES)).item(), color="gray", ls=":")
axes[2].set(
    title=f"held-out terminal retrieval (top-1 of 1 + {NUM_NEGATIVES})",
    xlabel="frames collected",
    ylabel="accuracy",
    ylim=(0, 1.05),
)
axes[2].axhline(1 / (1 + NUM_NEGATIVES), color="gray", ls=":", label="chance")
axes[2].legend(fontsize=8)
fig.tight_layout()
fig.savefig(OUT / "losses_and_retrieval.png", dpi=120)

# %% [markdown]
# ## The actors are ordinary TorchRL policies
# Each actor runs in the environment as is. A handful of closed-loop episodes is a sanity check
# of the wiring, not a measurement: with this few episodes a success rate is noise, and this run
# was never meant to show a gain from the auxiliary losses.

# %%
eval_env = make_env(seed=20_000)
for name, agent in agents.items():
    successes = 0
    with torch.no_grad():
        for _ in range(EVAL_EPISODES):
            rollout = eval_env.rollout(MAX_EPISODE_STEPS, agent["actor"])
            successes += bool(rollout["next", "success"][-1])
    print(f"{name:>24}: {successes}/{EVAL_EPISODES} successful episodes")
eval_env.close()
env.close()

# %% [markdown]
# ## Conclusion
# The CORE losses plugged into a stock TorchRL agent with a few lines: hand them the agent's
# encoder (here its backbone under a small projection), `set_keys` to the agent's observation
# key, and add their `loss_*` entries to the agent's loss. The auxiliary terms train through the
# shared backbone (the InfoNCE falls fast and the time-to-goal error drops, which the `lambda = 0`
# agent's untrained head cannot do), while the BC loss stays close to behaviour cloning alone. At
# this budget that is all the run shows: the wiring, not a performance gain. Whether CORE's terms
# help an agent needs far more data, point-cloud observations, harder or several tasks, many
# evaluation episodes and several seeds.
#
# Where reuse needs glue (none of it in the losses' keys, which are all configurable):
#
# - the losses call `encoder(observation)` on *one* tensor. An agent whose encoder reads several
#   entries (a point cloud plus `"agent_pos"`, say) cannot be handed over as is: compute the
#   embeddings yourself and write them at the losses' `*_embedding` keys (`("anchor", "z")`,
#   `("positive", "z")`, `("negatives", "z")`, `("step", "z")`), which they read instead of
#   encoding;
# - `build_outcome_frames` reads fixed names (`"episode"`, `"task_id"`, `"episode_success"`), so
#   collector episodes need the two labels `as_demo_episodes` adds;
# - `TerminalContrastiveSampler` indexes its frames once, when built: with a growing replay buffer
#   it is rebuilt per round (cheap here), and its frames must keep episodes contiguous.
#
# **Further reading**: `docs/stage1_outcome_encoder.md` (the samples, modules and losses),
# `torchrl_core.objectives.OutcomeRepresentationLoss` (all three terms, paper Eq. 4), and the CORE
# paper's Stage I.
