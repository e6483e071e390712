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
# # Bring your own demonstrations
#
# CORE learns its outcome encoder from **action-free** demonstrations: observations only. So any
# recording of a task being done (by another robot, a person, another controller) can serve, once
# it is in CORE's on-disk format (`docs/demonstrations.md`).
#
# **What you will learn**
#
# - how to write episodes you recorded yourself (a list of dicts of arrays) as a CORE action-free
#   dataset with `write_action_free_dataset`, and what it checks;
# - how to read a dataset in LeRobot's layout (`meta/info.json` + `data/chunk-*/*.parquet`) with
#   `load_lerobot_episodes`, without LeRobot installed, and convert it;
# - how to check that the result loads as a `DemoDataset` and trains Stage I (and Stage II).
#
# It takes about a minute on a laptop CPU (no GPU, no download). Figures are shown inline and
# saved to `outputs/tutorial_05/`.

# %% [markdown]
# We use TorchRL's `SliceSampler` to read windows of the converted data, and the library's
# converters from `torchrl_core.data`.

# %%
import importlib.util
import json
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from torchrl.data import SliceSampler

import torchrl_core  # noqa: F401  (picks MuJoCo's headless GL backend)
from torchrl_core.data import (
    DemoDataset,
    DemonstratorConfig,
    ScriptedDemonstrator,
    find_demo_datasets,
    load_lerobot_episodes,
    read_metadata,
    write_action_free_dataset,
)
from torchrl_core.envs import make_metaworld_env, resolve_task_name
from torchrl_core.modules import load_outcome_encoder
from torchrl_core.pipeline import OutcomeTrainingConfig, build_prototype_bank, train_outcome_encoder

OUT = Path("outputs/tutorial_05")
OUT.mkdir(parents=True, exist_ok=True)
WORK = Path(tempfile.mkdtemp())
CORE_ROOT = WORK / "core_demos"  # converted datasets: <root>/<source>/<task>/<kind>

# %% [markdown]
# ## Parameters
# Tiny by default. **For a real run**: ~50 successful episodes per task (and ~10 failed ones),
# `STAGE1_STEPS = 2000` or more, and, for point clouds, `obs_keys=["point_cloud"]` with the
# same number of points in every frame (see the notes at the end).

# %%
TASK = "drawer-open"
NUM_RECORDED = 4  # part (a): episodes "recorded" as plain arrays
NUM_LEROBOT_SUCCESS, NUM_LEROBOT_FAILED = 4, 2  # part (b): a tiny LeRobot-layout dataset
STAGE1_STEPS = 150  # a few seconds with the state encoder
MAX_STEPS = 300

# %% [markdown]
# ## A stand-in recorder
# We have no other robot here, so Meta-World plays the part of the outside world. A *perturbed*
# demonstrator (slower than the expert, with noisy motion: it reaches the same outcome along other
# paths) and a *stopped* one (which gives up half-way: failures) are rolled out, and we keep only
# what an outside recorder would have: the 18-d object-centric `state` of every frame, and whether
# the task was done. `full_state` is what the scripted demonstrators read; it is not recorded.
# The seeds are our own range, away from the library's demo and evaluation seeds.

# %%
env = make_metaworld_env(TASK, obs=("state", "full_state"), terminate_on_success=True)
demonstrators = {
    "perturbed": ScriptedDemonstrator(TASK, DemonstratorConfig(kind="perturbed")),
    "stopped": ScriptedDemonstrator(TASK, DemonstratorConfig(kind="stopped")),
}


def record(kind, seed):
    """One episode as a TorchRL rollout (root = step t, "next" = step t + 1)."""
    demonstrator = demonstrators[kind]
    demonstrator.reset(seed)
    with torch.no_grad():
        return env.rollout(
            demonstrator.horizon(MAX_STEPS),
            demonstrator,
            auto_reset=False,
            tensordict=env.reset(seed=seed),
            break_when_any_done=True,
        )


# %% [markdown]
# ## (a) Episodes you recorded yourself
# The input `write_action_free_dataset` expects is the simplest there is: a list of episodes, each
# a dict of arrays (numpy, torch or lists) whose first dimension is time, `T` frames. We turn each
# rollout into exactly that, `{"state": [T, 18], "success": [T]}`, as if it came from another
# system. (A TorchRL rollout can also be passed as it is: its `L + 1` observations are read.)

# %%
recorded = []
for seed in range(5_000_000, 5_000_000 + NUM_RECORDED):
    traj = record("perturbed", seed)
    recorded.append(
        {
            "state": torch.cat([traj["state"], traj["next", "state"][-1:]]).numpy(),
            "success": torch.cat([traj["success"], traj["next", "success"][-1:]]).numpy(),
        }
    )
print(
    f"{len(recorded)} episodes; the first: "
    + ", ".join(f"{k} {v.shape} {v.dtype}" for k, v in recorded[0].items())
)

# %% [markdown]
# Writing them: `task` must be one of the Meta-World tasks (task ids, goal prototypes and
# evaluation are keyed by them), `obs_keys` says which arrays are observations (nothing else is
# kept: actions are never written), and the per-frame `success` flags are checked against the kind
# (`action_free` episodes must succeed; each is cut at its first success, so that its length is
# the time to the goal, which Stage I regresses). The write is atomic: a hidden temporary folder
# renamed into place when complete.

# %%
recorded_path = write_action_free_dataset(
    recorded,
    CORE_ROOT / "recorded" / resolve_task_name(TASK) / "action_free",
    task=TASK,
    obs_keys=["state"],
    source={"recorder": "tutorial 05, perturbed demonstrator", "fps": 80},
)
ds = DemoDataset(recorded_path)
print(ds)
meta = read_metadata(recorded_path)
print({k: meta[k] for k in ("kind", "episode_lengths", "observation", "demonstrator", "source")})

# %% [markdown]
# Bad input fails with a message that says what is wrong, before anything is written. Three
# common mistakes: a missing key, episodes whose frames differ in shape, and a "successful" demo
# that never succeeds.

# %%
mistakes = {
    "missing key": [{"pos": np.zeros((10, 18))}],
    "ragged frames": [recorded[0], {"state": np.zeros((10, 17))}],
    "never succeeds": [{"state": np.zeros((10, 18)), "success": np.zeros(10, dtype=bool)}],
}
for what, episodes in mistakes.items():
    try:
        write_action_free_dataset(episodes, WORK / "bad", task=TASK, obs_keys=["state"])
    except (KeyError, ValueError) as err:
        print(f"{what}: {type(err).__name__}: {err}")

# %% [markdown]
# ## (b) A dataset in LeRobot's layout
# LeRobot stores a dataset as `meta/info.json` (version, fps, the `features` and a `data_path`
# template) and tables of frames: in version 2.x one parquet file per episode,
# `data/chunk-000/episode_000000.parquet`; in 3.x several episodes per file. Each row is one frame:
# `observation.state`, `action`, `episode_index`, `frame_index`, `timestamp`, `task_index`,
# `next.done`, and often `next.success`. LeRobot is not installed here (and nothing can be
# downloaded), so we **build a tiny dataset in that layout ourselves**, from more stand-in
# recordings, successes and failures mixed as in a real recording session.
#
# Parquet needs `pyarrow`. If it is missing, we store the same tables as `.npz` files (and say so
# in `info.json`'s `data_path`) and hand `load_lerobot_episodes` a reader for them: everything
# else (the layout, the grouping by episode, the checks) is the same code path.

# %%
HAVE_PYARROW = importlib.util.find_spec("pyarrow") is not None
print(
    "pyarrow installed:", HAVE_PYARROW, "-> tables stored as", "parquet" if HAVE_PYARROW else "npz"
)


def write_table(path, columns):
    if HAVE_PYARROW:
        import pyarrow as pa
        import pyarrow.parquet as pq

        # A [T, D] array becomes a list column, as LeRobot stores vectors.
        pq.write_table(
            pa.table({k: list(v) if v.ndim > 1 else v for k, v in columns.items()}), path
        )
    else:
        np.savez(path, **columns)


def read_npz_table(path, columns):
    """The `read_table` hook: (path, columns) -> {column: array}."""
    with np.load(path) as table:
        return {c: table[c] for c in columns if c in table.files}


ext = "parquet" if HAVE_PYARROW else "npz"
lerobot_root = WORK / "my_lerobot_dataset"
(lerobot_root / "meta").mkdir(parents=True)
(lerobot_root / "data" / "chunk-000").mkdir(parents=True)
kinds = ["perturbed"] * NUM_LEROBOT_SUCCESS + ["stopped"] * NUM_LEROBOT_FAILED
index = 0
for episode_index, kind in enumerate(kinds):
    traj = record(kind, 6_000_000 + episode_index)
    n = traj.shape[0]  # LeRobot keeps one row per (observation, action) pair
    write_table(
        lerobot_root / "data" / "chunk-000" / f"episode_{episode_index:06d}.{ext}",
        {
            "observation.state": traj["state"].numpy(),
            "action": traj["action"].numpy(),
            "timestamp": np.arange(n, dtype=np.float32) / 80,
            "frame_index": np.arange(n),
            "episode_index": np.full(n, episode_index),
            "index": np.arange(index, index + n),
            "task_index": np.zeros(n, dtype=np.int64),
            "next.done": traj["next", "done"].flatten().numpy(),
            "next.success": traj["next", "success"].numpy(),
        },
    )
    index += n
vector = {"dtype": "float32", "names": None}
info = {
    "codebase_version": "v2.1",
    "robot_type": "sawyer (Meta-World stand-in)",
    "fps": 80,
    "total_episodes": len(kinds),
    "total_frames": index,
    "chunks_size": 1000,
    "data_path": f"data/chunk-{{episode_chunk:03d}}/episode_{{episode_index:06d}}.{ext}",
    "features": {
        "observation.state": {**vector, "shape": [18]},
        "action": {**vector, "shape": [4]},
        **{
            k: {"dtype": "int64", "shape": [1], "names": None}
            for k in ("frame_index", "episode_index", "index", "task_index")
        },
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "next.success": {"dtype": "bool", "shape": [1], "names": None},
    },
}
(lerobot_root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
(lerobot_root / "meta" / "tasks.jsonl").write_text(
    json.dumps({"task_index": 0, "task": "open the drawer"}) + "\n"
)
print("\n".join(str(p.relative_to(lerobot_root)) for p in sorted(lerobot_root.rglob("*.*"))))

# %% [markdown]
# ## Convert it
# `load_lerobot_episodes` reads `info.json`, finds the tables through its `data_path` template,
# groups rows by `episode_index` and orders them by `frame_index` (checking that no frame is
# missing or repeated). `keys` renames columns: CORE's encoders read `"state"` (or
# `"point_cloud"`). LeRobot's `next.success` of frame `i` says that the step *from* frame `i`
# succeeded; the returned per-frame `success` is shifted accordingly.
#
# A LeRobot dataset mixes successes and failures; CORE keeps them apart: successes are the
# action-free demos, failures the failed demos (Stage I's hard negatives).

# %%
episodes = load_lerobot_episodes(
    lerobot_root,
    keys={"observation.state": "state"},
    read_table=None if HAVE_PYARROW else read_npz_table,
)
succeeded = [ep for ep in episodes if ep["success"].any()]
failed = [ep for ep in episodes if not ep["success"].any()]
print(f"{len(episodes)} episodes read: {len(succeeded)} successful, {len(failed)} failed")
source = {
    "format": "lerobot",
    "codebase_version": info["codebase_version"],
    "root": str(lerobot_root),
}
converted = {
    kind: write_action_free_dataset(
        eps,
        CORE_ROOT / "lerobot" / resolve_task_name(TASK) / kind,
        task=TASK,
        obs_keys=["state"],
        kind=kind,
        source={**source, "episode_index": [int(ep["episode_index"]) for ep in eps]},
    )
    for kind, eps in (("action_free", succeeded), ("failed", failed))
}

# %% [markdown]
# ## Check: the converted data load like generated demos
# `find_demo_datasets` sees all three datasets (two sources of action-free demos, one of failed
# ones). `DemoDataset` is a TorchRL replay buffer over the memory-mapped data; with a
# `SliceSampler` it yields windows of consecutive steps inside one episode.

# %%
for path in find_demo_datasets(CORE_ROOT):
    ds = DemoDataset(path, batch_size=4 * 5, sampler=SliceSampler(slice_len=5, traj_key="episode"))
    windows = ds.sample().reshape(4, 5)
    print(f"{ds}\n  windows {tuple(windows.batch_size)}, state {tuple(windows['state'].shape)}")

# %% [markdown]
# ## Stage I on the converted data
# The proof that the data are usable: a short Stage-I run with the pipeline's training loop, the
# `state` preset (an MLP on the 18-d state) and every dataset under `CORE_ROOT`. Stage I reads the
# action-free and failed datasets and never looks for actions. The last 20% of each task's
# successful and failed demos are held out for the diagnostics. **With a few demos and 150 steps the numbers are noise**;
# they show that training runs, not how good the encoder is.

# %%
result = train_outcome_encoder(
    OutcomeTrainingConfig(
        data=[str(CORE_ROOT)],
        out=str(WORK / "encoder"),
        preset="state",
        obs_key="state",
        max_steps=STAGE1_STEPS,
        batch_size=32,
        log_every=5,
        logger="csv",
    ),
    progress=False,
)
print(
    f"{result.steps} steps in {result.seconds:.1f} s on {result.diagnostics['train_frames']} frames"
)
print(
    {
        k: v
        for k, v in result.diagnostics.items()
        if k in ("terminal_retrieval_top1", "ttg_mae", "terminal_auroc")
    }
)

# %% [markdown]
# Stage II works on them too: the goal prototype of the task, from the terminal embeddings of both
# action-free datasets (the failed one is skipped).

# %%
encoder, _, _ = load_outcome_encoder(result.encoder_path)
bank = build_prototype_bank(encoder, CORE_ROOT, obs_key="state", num_clusters=3, top_k=2)
print(bank, bank.metadata["tasks"][resolve_task_name(TASK)]["num_episodes"], "episodes")

# %% [markdown]
# ## Plots
# Left: the Stage-I loss (from the CSV logger). Right: the cosine similarity between each
# converted episode's embeddings and the goal prototype, over normalised time. With a trained
# encoder, successful episodes end near the goal and failed ones do not. This is **not an
# evaluation**: these are mostly the training episodes themselves (only the last 20% were held
# out), the prototype was built from them, and the scale is tiny. It shows that the
# converted data flow through Stage I and II, nothing more.

# %%
scalars = next((WORK / "encoder" / "logs").rglob("loss_total.csv"))
loss = np.loadtxt(scalars, delimiter=",", ndmin=2)
fig, (ax_loss, ax_cos) = plt.subplots(1, 2, figsize=(11, 4))
ax_loss.plot(loss[:, 0], loss[:, 1])
ax_loss.set_xlabel("step")
ax_loss.set_ylabel("Stage-I loss (total)")
ax_loss.set_title("Stage I on converted demos")
z_goal = bank[TASK]
for path in find_demo_datasets(CORE_ROOT):
    ds = DemoDataset(path)
    color = (
        "tab:red"
        if ds.kind == "failed"
        else ("tab:blue" if "lerobot" in str(path) else "tab:green")
    )
    for episode in ds.episodes():
        states = torch.cat([episode["state"], episode["next", "state"][-1:]])
        with torch.no_grad():
            cosine = encoder(states) @ z_goal
        ax_cos.plot(np.linspace(0, 1, len(cosine)), cosine, color=color, alpha=0.7)
for color, label in (
    ("tab:green", "(a) recorded, success"),
    ("tab:blue", "(b) LeRobot, success"),
    ("tab:red", "(b) LeRobot, failed"),
):
    ax_cos.plot([], [], color=color, label=label)
ax_cos.set_xlabel("normalised time in episode")
ax_cos.set_ylabel("cos(f_phi(O_t), z_goal)")
ax_cos.set_title(f"{TASK}: converted episodes vs goal prototype")
ax_cos.legend()
fig.tight_layout()
fig.savefig(OUT / "stage1_on_converted_demos.png", dpi=120)
plt.show()
env.close()

# %% [markdown]
# ## Conclusion
# Observation-only episodes from anywhere become CORE datasets with two functions:
# `write_action_free_dataset` (a list of dicts of `[T, ...]` arrays, or TorchRL rollouts) and
# `load_lerobot_episodes` (LeRobot's 2.x / 3.x layout, pyarrow for parquet). The converted data
# load as `DemoDataset`s and train Stage I and Stage II like generated demos; the CLI takes them
# too (`torchrl-core train-encoder --data <root>`).
#
# **Notes for real data**
# - *Task names*: the task must be one of the 50 Meta-World tasks for now; task ids, prototypes
#   and evaluation are keyed by them.
# - *Point clouds*: every frame needs the same number of points, and the cloud should be made the
#   way the policy will see it at evaluation (world frame, crop box, farthest point sampling:
#   `torchrl_core.envs` exposes the functions), or `z_t` at evaluation will not match training.
# - *Episode ends*: successful demos should end at the goal (the time-to-goal target assumes it);
#   keep per-frame success flags and leave `stop_at_success=True`.
#
# **Further reading**: `docs/demonstrations.md` (the on-disk format), `docs/stage1_outcome_encoder.md`,
# and the CORE paper's Stage I.
