"""The ``torchrl-core`` command line."""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import sys
from collections.abc import Sequence

import torchrl_core

_DESCRIPTION = """\
torchrl-core: CORE (Common Outcome Regularities from action-free demonstrations) on TorchRL.

Subcommands:
  generate   generate Meta-World demonstrations (robot, action-free, failed) to disk
  train-encoder
             Stage I: train the outcome encoder on action-free (and failed) demos
  build-prototypes
             Stage II: build each task's goal prototype from its action-free demos
  train-policy
             Stage III: train a DP3- or MP1-style chunk policy (plain, +TEXT, +CORE, ablations)
  evaluate   success rate of a trained policy on evaluation seeds disjoint from every demo
  study      run a study (tasks x methods x seeds x settings), resumable, with a report
  quickstart the whole pipeline on a small embedded setting (~10 min on 2 CPU cores)
  info       describe a demonstration dataset (or every dataset under a folder)
  tasks      list the 50 Meta-World v3 tasks, their difficulty group and instruction

Run `torchrl-core <subcommand> --help` for the options of each.
"""


_DEVICE_HELP = "device: cpu, cuda, cuda:N or mps"


def _add_device(p: argparse.ArgumentParser, default: str | None, what: str) -> None:
    p.add_argument("--device", default=default, help=f"{_DEVICE_HELP} ({what})")


def _add_generate(sub: argparse._SubParsersAction) -> None:
    from torchrl_core.data import DEMONSTRATORS, GENERATION_BACKENDS
    from torchrl_core.envs import OBS_MODES

    p = sub.add_parser(
        "generate",
        help="generate Meta-World demonstrations to disk",
        description=(
            "Roll out Meta-World's scripted experts and write one dataset per task and kind to "
            "OUT/<task>/<kind> (TorchRL memory-mapped TensorDicts, loadable with "
            "torchrl_core.data.DemoDataset). Kinds: robot demos (observations + actions), "
            "action-free demos (observations only, seeds disjoint from the robot demos, "
            "optionally from another 'embodiment'), failed demos (episodes that do not "
            "succeed). Nothing on disk is replaced without --overwrite; an interrupted run "
            "leaves no partial dataset."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--tasks",
        nargs="+",
        default=["drawer-open"],
        help="Meta-World tasks, with or without -v3, or a group: easy, medium, hard, very_hard, all",
    )
    p.add_argument(
        "--robot-demos", type=int, default=10, help="robot demos per task (observations + actions)"
    )
    p.add_argument(
        "--action-free-demos",
        type=int,
        default=50,
        help="action-free demos per task (observations only)",
    )
    p.add_argument(
        "--failed-demos", type=int, default=10, help="failed demos per task (observations only)"
    )
    p.add_argument(
        "--obs",
        nargs="+",
        default=["point_cloud", "agent_pos", "state"],
        choices=OBS_MODES,
        help="observation modes to store",
    )
    p.add_argument("--num-points", type=int, default=512, help="points per cloud")
    p.add_argument(
        "--camera", default="corner4", help="Meta-World camera for point clouds and pixels"
    )
    p.add_argument("--image-size", type=int, default=128, help="render size in pixels")
    p.add_argument("--include-goal", action="store_true", help="add the goal position to 'state'")
    p.add_argument(
        "--goal-marker",
        action="store_true",
        help="draw the goal site in point clouds and pixels (the goal visible, as in DP3's renders)",
    )
    p.add_argument(
        "--crop",
        choices=("workspace", "table"),
        default="workspace",
        help="point-cloud crop box: workspace (objects and gripper) or table (the whole table and "
        "the robot's base, the crop before the point-cloud gate)",
    )
    p.add_argument("--max-episode-steps", type=int, default=300, help="episode horizon (<= 500)")
    p.add_argument(
        "--action-free-demonstrator",
        default="expert",
        choices=DEMONSTRATORS[:2],
        help="who performs the action-free demos: the expert, or a perturbed (slower, noisy) expert whose motion differs",
    )
    p.add_argument(
        "--action-free-remove-robot",
        action="store_true",
        help="remove the robot from the action-free and failed demos (embodiment-free observations): its points from the clouds, its hand and gripper entries from the state (zeroed)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="base seed; each kind draws from its own disjoint seed range",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes (or Ray actors with --backend ray), one env each (default: 1 "
        f"with --backend serial, else min(2, cores) = {min(2, os.cpu_count() or 1)})",
    )
    p.add_argument(
        "--backend",
        default=None,
        choices=GENERATION_BACKENDS,
        help="where the episodes run: serial (this process, --workers 1), processes (spawned "
        "worker processes) or ray (Ray actors; pip install 'torchrl-core[ray]'); the datasets "
        "do not depend on it (default: serial for --workers 1, processes otherwise)",
    )
    p.add_argument("--out", default="data/demos", help="output root")
    p.add_argument("--overwrite", action="store_true", help="replace existing datasets")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep existing datasets made with the same settings (e.g. after an interruption) and generate the rest",
    )
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(func=_cmd_generate)


def _expand_tasks(names: Sequence[str]) -> list[str]:
    from torchrl_core.envs import ALL_TASKS, TASK_GROUPS, resolve_task_name

    tasks: list[str] = []
    for name in names:
        if name == "all":
            tasks += ALL_TASKS
        elif name in TASK_GROUPS:
            tasks += TASK_GROUPS[name]
        else:
            tasks.append(resolve_task_name(name))
    return list(dict.fromkeys(tasks))


def _cmd_generate(args: argparse.Namespace) -> int:
    from torchrl_core.data import DemonstratorConfig, ObservationConfig, generate_task_datasets
    from torchrl_core.envs import TABLE_CROP_BOX, WORKSPACE_CROP_BOX

    for flag in ("robot_demos", "action_free_demos", "failed_demos"):
        if getattr(args, flag) < 0:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 0.")
    workers = args.workers
    if workers is None:
        workers = 1 if args.backend == "serial" else min(2, os.cpu_count() or 1)
    tasks = _expand_tasks(args.tasks)
    obs_kwargs = dict(
        obs=tuple(args.obs),
        num_points=args.num_points,
        camera=args.camera,
        image_size=args.image_size,
        include_goal=args.include_goal,
        goal_marker=args.goal_marker,
        crop_box=WORKSPACE_CROP_BOX if args.crop == "workspace" else TABLE_CROP_BOX,
    )
    observation = ObservationConfig(**obs_kwargs)
    visual = ObservationConfig(**obs_kwargs, remove_robot=args.action_free_remove_robot)
    counts = {
        "robot": args.robot_demos,
        "action_free": args.action_free_demos,
        "failed": args.failed_demos,
    }
    for task in tasks:
        paths = generate_task_datasets(
            task,
            args.out,
            counts,
            observation=observation,
            action_free_observation=visual,
            demonstrators={"action_free": DemonstratorConfig(kind=args.action_free_demonstrator)},
            seed=args.seed,
            max_episode_steps=args.max_episode_steps,
            workers=workers,
            backend=args.backend,
            overwrite=args.overwrite,
            resume=args.resume,
            progress=not args.no_progress,
        )
        for kind, path in paths.items():
            print(f"{task:<28} {kind:<12} -> {path}")
    return 0


def _add_train_encoder(sub: argparse._SubParsersAction) -> None:
    from torchrl_core.pipeline import TRAINING_PRESETS, OutcomeTrainingConfig

    d = OutcomeTrainingConfig(data=[], out="")
    p = sub.add_parser(
        "train-encoder",
        help="Stage I: train the outcome encoder",
        description=(
            "Train CORE's outcome encoder f_phi (Stage I) on the action-free and failed datasets "
            "under --data (robot demos are never read): symmetric terminal InfoNCE + time-to-goal "
            "regression + terminal classification (paper, eq. 1-4). Writes OUT/encoder.pt (the "
            "encoder alone, heads kept in its extra), OUT/diagnostics.json and "
            "OUT/embeddings.png (held-out demos), checkpoints (resume with --resume) and "
            "TorchRL logs (CSV by default). Under torchrun (torchrun --nproc_per_node=N -m "
            "torchrl_core.cli train-encoder ...) the N processes train one encoder with DDP: "
            "--batch-size is the global batch (a multiple of N), the InfoNCE is over all of it, "
            "and rank 0 writes OUT."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--data", nargs="+", default=["data/demos"], help="dataset folders or roots")
    p.add_argument("--out", default="runs/encoder", help="run folder")
    p.add_argument("--tasks", nargs="+", default=None, help="only these tasks (default: all found)")
    p.add_argument(
        "--preset",
        default="cpu",
        choices=sorted(TRAINING_PRESETS),
        help="scale: cpu (small PointNet, 128 points, M=8), paper (DP3 widths, 512 points, "
        "M=16) or state (MLP on 'state')",
    )
    p.add_argument(
        "--obs-key", default=None, help="observation the encoder reads (default: the preset's)"
    )
    p.add_argument(
        "--num-points",
        type=int,
        default=None,
        help="points per cloud, a prefix of the stored FPS order (default: the preset's)",
    )
    p.add_argument("--window", type=int, default=d.window, help="w, the terminal window")
    p.add_argument(
        "--num-negatives",
        type=int,
        default=None,
        help="M, negatives per anchor (default: preset's)",
    )
    p.add_argument(
        "--num-step-frames",
        type=int,
        default=d.num_step_frames,
        help="K frames per sample for the auxiliary heads",
    )
    p.add_argument(
        "--no-in-batch-negatives",
        action="store_true",
        help="do not contrast against other tasks' samples in the batch",
    )
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--steps", type=int, default=d.max_steps, help="gradient steps")
    p.add_argument("--minutes", type=float, default=None, help="wall-clock budget (stops earlier)")
    p.add_argument(
        "--checkpoint-every", type=int, default=d.checkpoint_every, help="steps between checkpoints"
    )
    p.add_argument("--temperature", type=float, default=d.temperature, help="tau_c")
    p.add_argument("--lambda-nce", type=float, default=d.lambda_nce)
    p.add_argument("--lambda-ttg", type=float, default=d.lambda_ttg, help="0 removes L_ttg")
    p.add_argument("--lambda-term", type=float, default=d.lambda_term, help="0 removes L_term")
    p.add_argument(
        "--eval-fraction",
        type=float,
        default=d.eval_fraction,
        help="demos held out for diagnostics",
    )
    p.add_argument(
        "--logger",
        default=d.logger,
        help="TorchRL logger: csv, tensorboard, wandb, mlflow ('' for none)",
    )
    p.add_argument("--seed", type=int, default=d.seed)
    _add_device(p, d.device, "the encoder and each batch; a resumed run may change it")
    p.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its checkpoint"
    )
    p.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=_cmd_train_encoder)


def _cmd_train_encoder(args: argparse.Namespace) -> int:
    from torchrl_core.pipeline import TRAINING_PRESETS, OutcomeTrainingConfig, train_outcome_encoder

    preset = TRAINING_PRESETS[args.preset]
    obs_key = args.obs_key or preset["obs_key"]
    num_points = args.num_points if args.num_points is not None else preset["num_points"]
    cfg = OutcomeTrainingConfig(
        data=args.data,
        out=args.out,
        tasks=args.tasks,
        obs_key=obs_key,
        preset=preset["preset"],
        num_points=num_points if obs_key == "point_cloud" else None,
        window=args.window,
        num_negatives=args.num_negatives or preset["num_negatives"],
        num_step_frames=args.num_step_frames,
        in_batch_negatives=not args.no_in_batch_negatives,
        batch_size=args.batch_size,
        lr=args.lr,
        max_steps=args.steps,
        max_minutes=args.minutes,
        checkpoint_every=args.checkpoint_every,
        temperature=args.temperature,
        lambda_nce=args.lambda_nce,
        lambda_ttg=args.lambda_ttg,
        lambda_term=args.lambda_term,
        eval_fraction=args.eval_fraction,
        logger=args.logger,
        seed=args.seed,
        device=args.device,
    )
    result = train_outcome_encoder(
        cfg, resume=args.resume, overwrite=args.overwrite, progress=not args.no_progress
    )
    if os.environ.get("RANK", "0") != "0":  # under torchrun: rank 0 reports for all
        return 0
    diag = result.diagnostics
    print(f"encoder      -> {result.encoder_path}")
    print(
        f"steps {result.steps} in {result.seconds:.0f} s ({result.samples_per_second:.1f} samples/s)"
    )
    for key in ("terminal_retrieval_top1", "ttg_mae", "terminal_auroc"):
        value = diag.get(key)
        print(f"{key:<24} {'n/a' if value is None else f'{value:.3f}'}")
    print(f"embeddings   -> {diag.get('plot')}")
    return 0


def _add_build_prototypes(sub: argparse._SubParsersAction) -> None:
    from torchrl_core.prototypes import PROTOTYPE_METHODS

    p = sub.add_parser(
        "build-prototypes",
        help="Stage II: build the goal prototypes",
        description=(
            "Build CORE's goal prototypes (Stage II): encode the successful terminal windows of "
            "each task's action-free demos under --data with the frozen Stage-I encoder, "
            "cluster them with K-Means, keep the Top-K clusters by cardinality and average "
            "their centres (paper, eq. 5). Writes one file, loadable with "
            "torchrl_core.prototypes.GoalPrototypeBank.load, that records the encoder's "
            "fingerprint. --obs-key, --window and --num-points default to the encoder's Stage-I "
            "settings."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--encoder", default="runs/encoder/encoder.pt", help="Stage-I encoder checkpoint"
    )
    p.add_argument("--data", nargs="+", default=["data/demos"], help="dataset folders or roots")
    p.add_argument("--out", default="runs/prototypes.pt", help="output file")
    p.add_argument(
        "--tasks", nargs="+", default=None, help="only these tasks; unset: every task found"
    )
    p.add_argument(
        "--method",
        default="topk",
        choices=PROTOTYPE_METHODS,
        help="topk: eq. 5; mean: mean of all terminal embeddings; random: one of them",
    )
    p.add_argument("--num-clusters", type=int, default=8, help="K-Means clusters")
    p.add_argument("--top-k", type=int, default=3, help="clusters kept, by cardinality")
    p.add_argument("--obs-key", default=None, help="observation to encode; unset: the encoder's")
    p.add_argument(
        "--window", type=int, default=None, help="w, the terminal window; unset: Stage I's"
    )
    p.add_argument(
        "--num-points",
        type=int,
        default=None,
        help="points per cloud, prefix of the stored FPS order; unset: Stage I's",
    )
    p.add_argument("--seed", type=int, default=0, help="K-Means seed (and the draw of 'random')")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.set_defaults(func=_cmd_build_prototypes)


def _cmd_build_prototypes(args: argparse.Namespace) -> int:
    from torchrl_core.data import DEFAULT_TERMINAL_WINDOW
    from torchrl_core.modules import load_outcome_encoder
    from torchrl_core.pipeline import build_prototype_bank

    if os.path.exists(args.out) and not args.overwrite:
        raise FileExistsError(f"{args.out} already exists; pass --overwrite to replace it.")
    encoder, config, extra = load_outcome_encoder(args.encoder)
    encoder.eval().requires_grad_(False)
    stage1 = extra.get("stage1") or {}
    obs_key = args.obs_key or stage1.get("obs_key") or config.obs_key
    window = args.window if args.window is not None else stage1.get("window")
    window = DEFAULT_TERMINAL_WINDOW if window is None else window
    num_points = args.num_points if args.num_points is not None else stage1.get("num_points")
    bank = build_prototype_bank(
        encoder,
        args.data,
        obs_key=obs_key,
        method=args.method,
        num_clusters=args.num_clusters,
        top_k=args.top_k,
        window=window,
        seed=args.seed,
        encoder_path=args.encoder,
        num_points=num_points,
        tasks=_expand_tasks(args.tasks) if args.tasks else None,
    )
    path = bank.save(args.out, overwrite=args.overwrite)
    print(
        f"encoder {bank.encoder_fingerprint} ({args.encoder}), obs_key={obs_key}, w={window}, "
        f"num_points={num_points}, method={args.method}"
    )
    for task in bank.tasks:
        info = bank.metadata["tasks"][task]
        line = f"{task:<28} {info['num_embeddings']:>6} terminal embeddings"
        if args.method == "topk":
            sizes = ",".join(map(str, info["cluster_sizes"]))
            line += (
                f"  K={info['num_clusters']} clusters (sizes {sizes})"
                f"  top-{info['top_k']} sizes {','.join(map(str, info['selected_sizes']))}"
            )
        print(line)
    print(f"prototypes ({len(bank)} tasks, D={bank.dim}) -> {path}")
    return 0


def _add_train_policy(sub: argparse._SubParsersAction) -> None:
    from torchrl_core.pipeline.policy_training import PolicyTrainingConfig
    from torchrl_core.policies import BACKBONE_NAMES, GOAL_METHODS, OBSERVATIONS, POLICY_PRESETS

    d = PolicyTrainingConfig.__dataclass_fields__
    p = sub.add_parser(
        "train-policy",
        help="Stage III: train a goal-conditioned chunk policy",
        description=(
            "Train a DP3-style (diffusion, 10 DDIM steps) or MP1-style (MeanFlow, 1 step) "
            "action-chunk policy on robot demos, conditioned on nothing (--goal none), a text "
            "embedding (text), CORE's [z_t; z_goal] (core) or an ablation. Several --tasks train "
            "one multi-task policy. Writes OUT/policy.pt (self-contained), OUT/checkpoint.pt "
            "(resumable with --resume), OUT/evaluations.json and TorchRL logs."
        ),
    )
    p.add_argument("--data", nargs="+", default=["data/demos"], help="dataset folders or roots")
    p.add_argument("--out", default="runs/policy", help="run folder")
    p.add_argument("--tasks", nargs="+", default=None, help="tasks (default: every task found)")
    p.add_argument("--backbone", choices=BACKBONE_NAMES, default="dp3")
    p.add_argument("--goal", choices=list(GOAL_METHODS), default="none", help="goal method")
    p.add_argument("--obs", choices=list(OBSERVATIONS), default="point_cloud")
    p.add_argument("--preset", choices=list(POLICY_PRESETS), default="cpu", help="model sizes")
    p.add_argument(
        "--down-dims", type=int, nargs="+", default=None, help="UNet widths (override the preset)"
    )
    p.add_argument(
        "--encoder", default=None, help="Stage-I encoder.pt (goals with z_t / prototype)"
    )
    p.add_argument("--prototypes", default=None, help="Stage-II prototype bank (prototype goals)")
    p.add_argument("--num-points", type=int, default=512, help="points per cloud")
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="H, actions per chunk (default: 4 on point clouds, 16 on state)",
    )
    p.add_argument("--n-obs-steps", type=int, default=2, help="T_o, observation steps")
    p.add_argument(
        "--n-action-steps",
        type=int,
        default=None,
        help="actions executed per chunk (default: 3 on point clouds, 8 on state)",
    )
    p.add_argument(
        "--dispersive-weight", type=float, default=0.0, help="MP1's dispersive term (mp1 only)"
    )
    p.add_argument(
        "--no-cloud-normalization",
        action="store_true",
        help="feed world coordinates to the PointNet instead of per-axis [-1, 1] (an ablation)",
    )
    p.add_argument("--max-demos", type=int, default=None, help="robot demos per task (first N)")
    p.add_argument("--epochs", type=int, default=d["epochs"].default)
    p.add_argument("--minutes", type=float, default=None, help="wall-clock budget (stops earlier)")
    p.add_argument("--batch-size", type=int, default=d["batch_size"].default)
    p.add_argument("--lr", type=float, default=d["lr"].default)
    p.add_argument("--no-ema", action="store_true", help="evaluate and save the raw weights")
    p.add_argument(
        "--eval-every", type=int, default=10, help="epochs between evaluations (0: none)"
    )
    p.add_argument("--eval-episodes", type=int, default=d["eval_episodes"].default)
    p.add_argument("--eval-envs", type=int, default=d["eval_envs"].default)
    p.add_argument("--eval-max-steps", type=int, default=d["eval_max_steps"].default)
    p.add_argument("--checkpoint-every", type=int, default=d["checkpoint_every"].default)
    p.add_argument("--logger", default="csv", help="TorchRL logger: csv, tensorboard, wandb, ''")
    p.add_argument("--seed", type=int, default=0)
    _add_device(
        p,
        d["device"].default,
        "the policy, the encoder and each batch; the evaluation envs step on the CPU",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=_cmd_train_policy)


def _cmd_train_policy(args: argparse.Namespace) -> int:
    from torchrl_core.pipeline.policy_training import PolicyTrainingConfig, train_policy
    from torchrl_core.policies import PolicyConfig

    policy = PolicyConfig(
        backbone=args.backbone,
        goal=args.goal,
        obs=args.obs,
        preset=args.preset,
        horizon=args.horizon,
        n_obs_steps=args.n_obs_steps,
        n_action_steps=args.n_action_steps,
        num_points=args.num_points,
        dispersive_weight=args.dispersive_weight,
        cloud_normalization=not args.no_cloud_normalization,
        overrides={"down_dims": tuple(args.down_dims)} if args.down_dims else {},
    )
    if args.encoder:  # z_t's size (and z_goal's, for the prototype methods)
        from torchrl_core.modules import load_outcome_encoder

        policy.goal_dim = load_outcome_encoder(args.encoder)[1].embed_dim
    cfg = PolicyTrainingConfig(
        data=args.data,
        out=args.out,
        tasks=args.tasks,
        policy=policy,
        encoder=args.encoder,
        prototypes=args.prototypes,
        max_demos=args.max_demos,
        epochs=args.epochs,
        max_minutes=args.minutes,
        batch_size=args.batch_size,
        lr=args.lr,
        ema=not args.no_ema,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        eval_envs=args.eval_envs,
        eval_max_steps=args.eval_max_steps,
        checkpoint_every=args.checkpoint_every,
        logger=args.logger,
        seed=args.seed,
        device=args.device,
    )
    result = train_policy(
        cfg, resume=args.resume, overwrite=args.overwrite, progress=not args.no_progress
    )
    if os.environ.get("RANK", "0") != "0":  # under torchrun: rank 0 reports for all
        return 0
    print(f"policy       -> {result.policy_path}")
    print(
        f"steps {result.steps} ({result.epochs} epochs) in {result.seconds:.0f} s "
        f"({result.iterations_per_second:.1f} it/s)"
    )
    for record in result.evaluations:
        rates = ", ".join(
            f"{task} {r['successes']}/{r['episodes']}" for task, r in record["tasks"].items()
        )
        print(f"epoch {record['epoch']:>5}: success {record['success_rate']:.2f} ({rates})")
    return 0


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="success rate of a trained policy",
        description=(
            "Roll out a policy.pt from `torchrl-core train-policy` on each of its tasks (or "
            "--tasks), on evaluation seeds disjoint from every demo seed; success = any step "
            "succeeded. Prints the success rate with a 95% Wilson interval per task."
        ),
    )
    p.add_argument("policy", help="a policy.pt")
    p.add_argument("--tasks", nargs="+", default=None, help="tasks (default: the policy's)")
    p.add_argument("--episodes", type=int, default=100, help="episodes per task")
    p.add_argument("--envs", type=int, default=4, help="envs stepped together")
    p.add_argument("--parallel", action="store_true", help="same as --backend parallel")
    p.add_argument(
        "--backend",
        choices=["serial", "parallel", "ray"],
        default="serial",
        help="where the envs run (same results): this process, one process per env (TorchRL "
        "ParallelEnv), or --workers Ray actors (needs `pip install ray`)",
    )
    p.add_argument(
        "--workers", type=int, default=None, help="worker processes (ray: actors; default 1)"
    )
    p.add_argument(
        "--max-retries",
        type=int,
        default=2,
        help="re-runs of a round whose env crashed, before its episodes count as failed",
    )
    p.add_argument("--max-steps", type=int, default=300, help="episode limit")
    p.add_argument("--seed", type=int, default=0, help="seed of the policy's sampling noise")
    _add_device(p, "cpu", "the policy; the envs step on the CPU")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=_cmd_evaluate)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from torchrl_core.pipeline._device import resolve_device
    from torchrl_core.pipeline.policy_training import load_policy
    from torchrl_core.pipeline.results import wilson_interval

    try:
        bundle = load_policy(args.policy, map_location=resolve_device(args.device))
    except (pickle.UnpicklingError, EOFError) as err:  # garbage where a policy.pt should be
        raise ValueError(f"{args.policy!r} is not a readable policy file: {err}") from err
    tasks = args.tasks or bundle.tasks
    results = {}
    for task in tasks:
        res = bundle.evaluate(
            task,
            args.episodes,
            num_envs=args.envs,
            max_steps=args.max_steps,
            noise_seed=args.seed,
            backend="parallel" if args.parallel else args.backend,
            workers=args.workers,
            max_retries=args.max_retries,
            progress=not args.no_progress,
        )
        lo, hi = wilson_interval(res.successes, res.episodes)
        results[task] = res.to_dict() | {"wilson_95": [lo, hi]}
        print(
            f"{task:<28} {res.successes:>4}/{res.episodes:<4} {res.success_rate:6.1%}  "
            f"[{lo:.1%}, {hi:.1%}]  {res.episodes_per_second:.2f} episodes/s"
            + (
                f"  ({len(res.faults)} env faults, {len(res.errors)} episodes failed on them)"
                if res.faults
                else ""
            )
        )
    if args.json:
        from torchrl_core._io import atomic_write_text

        atomic_write_text(args.json, json.dumps(results, indent=2))
    return 0


def _add_study(sub: argparse._SubParsersAction) -> None:
    from torchrl_core.pipeline.study import SHIPPED_STUDIES

    p = sub.add_parser(
        "study",
        help="run a study and write its report",
        description=(
            "Run every cell (setting x method x task set x seed) of a study: demos, Stage I, "
            "Stage II (shared between the cells that use them), Stage III and the final "
            "evaluation. Finished cells are skipped on a rerun, so an interrupted study resumes. "
            "Writes OUT/report/report.md (both protocols' tables), results.json and "
            "training_curves.png. An ablation may share the main study's OUT: it reuses the "
            "demos, encoders and identical cells, and writes OUT/report-<name>/. "
            f"Shipped configs: {', '.join(SHIPPED_STUDIES)}."
        ),
    )
    p.add_argument(
        "--config", required=True, help="a shipped config name, or a TOML (or JSON) file"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="change one setting of the config (repeatable), e.g. --set stage3.epochs=5 "
        "--set 'seeds=[0, 1]'; VALUE is read as a TOML value, else as a string",
    )
    p.add_argument("--out", default=None, help="study folder (default: runs/<config name>)")
    p.add_argument("--max-cells", type=int, default=None, help="stop after this many cells")
    p.add_argument("--only", nargs="+", default=None, help="run only these methods' cells")
    p.add_argument(
        "--finished-only",
        action="store_true",
        help="run nothing: report the cells already finished (e.g. while others still run)",
    )
    _add_device(p, None, "overrides the config's 'device'; a study may resume on another one")
    p.add_argument(
        "--executor",
        choices=["none", "processes", "local", "slurm"],
        default="none",
        help="run the cells as jobs: processes (this machine, --executor-option "
        "max_workers=N), local or slurm (submitit; job files in OUT/jobs); none: one by one here",
    )
    p.add_argument(
        "--executor-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an executor parameter (repeatable; submitit's, e.g. slurm_partition=gpu, "
        "timeout_min=600, gpus_per_node=1); VALUE is read as JSON when it parses",
    )
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(func=_cmd_study)


def _executor_options(items: list[str]) -> dict:
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--executor-option expects KEY=VALUE, got {item!r}.")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def _print_study(result: dict) -> None:
    from torchrl_core.pipeline.results import markdown_tables, summarise

    summary = summarise(result["cells"])
    print(markdown_tables(summary, protocol="final"))
    print(
        f"cells {result['done']}/{result['total']}; seconds by stage: "
        + (", ".join(f"{k} {v:.0f}" for k, v in result["seconds"].items()) or "none recorded")
    )
    print(f"report       -> {result['report']['report']}")


def _cmd_study(args: argparse.Namespace) -> int:
    from torchrl_core.pipeline.study import load_study_config, run_study

    cfg = load_study_config(args.config, args.overrides)
    if args.device is not None:
        from torchrl_core.pipeline._device import check_device_name

        cfg.device = check_device_name(args.device)
    out = args.out or os.path.join("runs", cfg.name)
    unknown = sorted(set(args.only or ()) - set(cfg.methods))
    if unknown:  # before run_study creates the study folder
        raise ValueError(f"--only: methods {unknown} are not in the study's {cfg.methods}.")
    executor = None
    if args.executor != "none":
        from torchrl_core.pipeline.study_executors import make_study_executor

        folder = None if args.executor == "processes" else os.path.join(out, "jobs")
        options = _executor_options(args.executor_option)
        try:
            executor = make_study_executor(args.executor, folder, **options)
        except ImportError as err:  # submitit missing: the message says what to install
            raise RuntimeError(str(err)) from err
    elif args.executor_option:
        raise ValueError("--executor-option needs --executor processes, local or slurm.")
    result = run_study(
        cfg,
        out,
        progress=not args.no_progress,
        max_cells=args.max_cells,
        only_methods=args.only,
        executor=executor,
        finished_only=args.finished_only,
    )
    _print_study(result)
    return 0


def _add_quickstart(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "quickstart",
        help="the whole pipeline on a small embedded setting",
        description=(
            "Demos for three Meta-World tasks, Stage I, Stage II, and three DP3-style policies "
            "(the backbone alone, +TEXT and +CORE), each evaluated on episodes disjoint from the "
            "demos; prints the success table and writes a report folder (markdown, PNG, JSON). "
            "About 10 minutes on 2 CPU cores, no download, no GPU. Rerunning resumes."
        ),
    )
    p.add_argument("--out", default="runs/quickstart", help="output folder")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(func=_cmd_quickstart)


def _cmd_quickstart(args: argparse.Namespace) -> int:
    import time

    from torchrl_core.pipeline.study import load_study_config, run_study

    start = time.perf_counter()
    result = run_study(load_study_config("quickstart"), args.out, progress=not args.no_progress)
    _print_study(result)
    print(f"quickstart wall time {time.perf_counter() - start:.0f} s")
    return 0


def _add_info(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "info",
        help="describe demonstration datasets",
        description="Print the metadata summary of a dataset folder, or of every dataset under a folder.",
    )
    p.add_argument("path", help="a dataset folder or a root holding several")
    p.add_argument("--json", action="store_true", help="print the full metadata as JSON")
    p.set_defaults(func=_cmd_info)


def _cmd_info(args: argparse.Namespace) -> int:
    from torchrl_core.data import DatasetFormatError, find_demo_datasets, read_metadata

    # A dataset folder, or a root holding several; with neither, read_metadata says why.
    paths = find_demo_datasets(args.path)
    if not paths:
        read_metadata(args.path)
        raise DatasetFormatError(f"{args.path} holds no torchrl_core demo dataset.")
    for path in paths:
        meta = read_metadata(path)
        if args.json:
            print(json.dumps({"path": str(path), **meta}, indent=2))
            continue
        print(_describe_dataset(path, meta))
    return 0


def _describe_dataset(path: str | os.PathLike, meta: dict) -> str:
    """One line per dataset. Only the format's required keys are assumed: datasets written by
    ``write_demo_dataset`` / ``write_action_free_dataset`` may lack the generator's entries."""
    lengths = meta.get("episode_lengths") or []
    mean_len = sum(lengths) / len(lengths) if lengths else 0
    parts = [
        f"{path}: {meta.get('task', '?')} {meta.get('kind', '?')}",
        f"{meta.get('num_episodes', len(lengths))} episodes",
        f"{meta.get('num_steps', sum(lengths))} steps (mean length {mean_len:.0f})",
    ]
    if isinstance(meta.get("observation"), dict) and "obs" in meta["observation"]:
        parts.append(f"obs={meta['observation']['obs']}")
    if isinstance(meta.get("demonstrator"), dict) and "kind" in meta["demonstrator"]:
        parts.append(f"demonstrator={meta['demonstrator']['kind']}")
    if meta.get("seeds"):
        parts.append(f"seeds {meta['seeds'][:1]}..{meta['seeds'][-1:]}")
    if "attempts" in meta:
        parts.append(f"{meta['attempts']} attempts")
    if "seconds" in meta:
        parts.append(f"{meta['seconds']} s")
    if meta.get("source"):
        parts.append(f"source={meta['source']}")
    return ", ".join(parts)


def _add_tasks(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tasks",
        help="list Meta-World tasks",
        description="List the 50 Meta-World v3 tasks with their difficulty group (Seo et al. 2022) and instruction.",
    )
    p.add_argument(
        "--group", choices=["easy", "medium", "hard", "very_hard"], help="only this group"
    )
    p.set_defaults(func=_cmd_tasks)


def _cmd_tasks(args: argparse.Namespace) -> int:
    from torchrl_core.envs import ALL_TASKS, TASK_INSTRUCTIONS, task_group

    for task in ALL_TASKS:
        group = task_group(task)
        if args.group in (None, group):
            print(f"{task:<28} {group:<10} {TASK_INSTRUCTIONS[task]}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``torchrl-core`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="torchrl-core",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=torchrl_core.__version__)
    parser.add_argument(
        "--debug",
        action="store_true",
        help="on an error, raise it with its full traceback instead of the one-line message",
    )
    sub = parser.add_subparsers(dest="command", metavar="<subcommand>")
    _add_generate(sub)
    _add_train_encoder(sub)
    _add_build_prototypes(sub)
    _add_train_policy(sub)
    _add_evaluate(sub)
    _add_study(sub)
    _add_quickstart(sub)
    _add_info(sub)
    _add_tasks(sub)
    return parser


# Numeric options checked before a command starts (argparse only checks their type), so that a
# bad value fails at once with the option's name rather than minutes later inside a job.
_AT_LEAST_ONE = (
    "window",
    "num_negatives",
    "num_step_frames",
    "workers",
    "checkpoint_every",
    "max_demos",
    "episodes",
    "envs",
    "max_steps",
    "num_clusters",
    "top_k",
    "max_cells",
)
_AT_LEAST_ZERO = ("seed", "eval_every")
_POSITIVE_NUMBER = ("lr", "temperature", "minutes")
_NON_NEGATIVE_NUMBER = ("lambda_nce", "lambda_ttg", "lambda_term")


def _check_args(args: argparse.Namespace) -> None:
    """Raises a :class:`ValueError` naming the first option with an out-of-range value."""

    def flag(name: str) -> str:
        return "--" + name.replace("_", "-")

    for name in _AT_LEAST_ONE + _AT_LEAST_ZERO:
        value = getattr(args, name, None)
        low = 1 if name in _AT_LEAST_ONE else 0
        if isinstance(value, int) and value < low:
            raise ValueError(f"{flag(name)} must be an integer >= {low}, got {value}.")
    for name in _POSITIVE_NUMBER + _NON_NEGATIVE_NUMBER:
        value = getattr(args, name, None)
        if value is None:
            continue
        positive = name in _POSITIVE_NUMBER
        if not math.isfinite(value) or value < 0 or (positive and value == 0):
            need = "> 0" if positive else ">= 0"
            raise ValueError(f"{flag(name)} must be a finite number {need}, got {value}.")
    for size in getattr(args, "down_dims", None) or ():
        if size < 1:
            raise ValueError(f"--down-dims must be positive integers, got {args.down_dims}.")


def _one_line(err: BaseException) -> str:
    """The error's message on one line (a KeyError's without the quotes ``str`` adds)."""
    text = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
    return " ".join(str(text).split()) or type(err).__name__


#: what an interrupted command leaves behind, by command (the interrupt message names it)
_INTERRUPTED_LEAVES = {
    "generate": "the datasets finished before the interrupt are kept, no partial one is left; "
    "--resume generates the rest",
    "train-encoder": "the last checkpoint (OUT/checkpoint.pt) is intact; --resume continues from it",
    "train-policy": "the last checkpoint (OUT/checkpoint.pt) is intact; --resume continues from it",
    "build-prototypes": "no prototype file was written",
    "evaluate": "nothing was written",
    "study": "the finished cells are kept (OUT/cells/*/result.json) and a running cell's last "
    "checkpoint is intact; the same command resumes",
    "quickstart": "the finished cells and a running cell's last checkpoint are kept; the same "
    "command resumes",
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``torchrl-core``; returns the exit status.

    Bad input (an unknown task, an out-of-range option, a missing or unreadable file, a missing
    optional dependency) gives exit status 2 and a one-line ``torchrl-core <command>: error:
    ...`` on stderr, never a traceback (``--debug`` raises it with its traceback instead); usage
    errors are argparse's (exit status 2). An interrupt (Ctrl-C) gives exit status 130 and says
    what the command left on disk.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        _check_args(args)
        return args.func(args)
    except (
        ValueError,
        OSError,  # FileExistsError, FileNotFoundError, PermissionError, IsADirectoryError...
        KeyError,
        RuntimeError,
        FloatingPointError,
        EOFError,
        pickle.UnpicklingError,  # a torch file that is not one
        ImportError,  # an optional extra that is not installed
    ) as err:
        if args.debug:
            raise
        print(f"torchrl-core {args.command}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.debug:
            raise
        left = _INTERRUPTED_LEAVES.get(args.command, "nothing was written")
        print(f"torchrl-core {args.command}: interrupted; {left}.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
