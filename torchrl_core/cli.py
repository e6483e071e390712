"""The ``torchrl-core`` command line, generated from the config dataclasses.

Each subcommand is a dataclass below; ``train-encoder`` and ``train-policy`` embed the library's
:class:`~torchrl_core.pipeline.OutcomeTrainingConfig` and
:class:`~torchrl_core.pipeline.PolicyTrainingConfig` whole, so every field is an option with the
library's default and the field's docstring as its help (one source: a new field is a new
option). `tyro <https://brentyi.github.io/tyro/>`_ turns the dataclasses into the parser: it reads
the per-field docstrings, flattens nested configs, makes ``--x/--no-x`` for booleans and keeps
subcommands typed. (draccus binds a YAML ``--config_path`` workflow that the study configs,
TOML with ``--set`` overrides, do not need; jsonargparse is heavier and wants its own config
format.)
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import io
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import tyro
from tyro.constructors import ConstructorRegistry, PrimitiveConstructorSpec, PrimitiveTypeInfo

import torchrl_core
from torchrl_core._validation import check_int
from torchrl_core.data import ObservationConfig
from torchrl_core.errors import InputError, OutputExistsError, RunError, TorchRLCoreError
from torchrl_core.pipeline.outcome_training import TRAINING_PRESETS, OutcomeTrainingConfig
from torchrl_core.pipeline.policy_training import PolicyTrainingConfig

__all__ = ["COMMANDS", "help_text", "main", "parse"]

_DESCRIPTION = """\
torchrl-core: CORE (Common Outcome Regularities from action-free demonstrations) on TorchRL.
Run `torchrl-core <subcommand> --help` for the options of each; `torchrl-core --debug
<subcommand> ...` raises an error with its traceback instead of the one-line message."""

# One option per dataclass field, without the nested config's prefix (--lr, not --config.lr).
_FLAT = tyro.conf.arg(name="")


def _json_dicts() -> ConstructorRegistry:
    """``dict`` fields (an encoder's or a policy's size overrides) are read as one JSON value."""
    registry = ConstructorRegistry()

    @registry.primitive_rule
    def _json(info: PrimitiveTypeInfo) -> PrimitiveConstructorSpec | None:
        if info.type_origin is not dict:
            return None
        return PrimitiveConstructorSpec(
            nargs=1,
            metavar="JSON",
            instance_from_str=lambda args: json.loads(args[0]),
            is_instance=lambda value: isinstance(value, dict),
            str_from_instance=lambda value: [json.dumps(value)],
        )

    return registry


def _default(fn: Callable[..., Any], name: str) -> Any:
    """The default of ``fn``'s parameter ``name``: options of a command that wraps a library
    function take its defaults, never a copy of them."""
    return inspect.signature(fn).parameters[name].default


def _expand_tasks(names: Sequence[str]) -> list[str]:
    from torchrl_core.tasks import ALL_TASKS, TASK_GROUPS, resolve_task_name

    tasks: list[str] = []
    for name in names:
        if name == "all":
            tasks += ALL_TASKS
        elif name in TASK_GROUPS:
            tasks += TASK_GROUPS[name]
        else:
            tasks.append(resolve_task_name(name))
    return list(dict.fromkeys(tasks))


@dataclass
class Generate:
    """Roll out Meta-World's scripted experts and write one dataset per task and kind to
    OUT/<task>/<kind> (TorchRL memory-mapped TensorDicts, loadable with
    torchrl_core.data.DemoDataset): robot demos (observations + actions), action-free demos
    (observations only, seeds disjoint from the robot demos), failed demos (episodes that do not
    succeed). Nothing on disk is replaced without --overwrite; an interrupted run leaves no
    partial dataset.

    Attributes:
        tasks: Meta-World tasks, with or without -v3, or a group: easy, medium, hard,
            very_hard, all.
        robot_demos: robot demos per task (observations + actions).
        action_free_demos: action-free demos per task (observations only).
        failed_demos: failed demos per task (observations only).
        observation: what the datasets store; --remove-robot applies to the action-free and
            failed demos only (the robot demos keep the robot).
        action_free_demonstrator: who performs the action-free demos: the expert, or a
            perturbed (slower, noisy) expert whose motion differs.
        max_episode_steps: episode horizon (<= 500).
        seed: base seed; each kind draws from its own disjoint seed range.
        workers: worker processes (or Ray actors with --backend ray), one env each; default:
            1 with --backend serial, else min(2, cores).
        backend: where the episodes run: serial (this process), processes (spawned worker
            processes) or ray (Ray actors; pip install 'torchrl-core[ray]'); the datasets do not
            depend on it. Default: serial for one worker, processes otherwise.
        out: output root.
        overwrite: replace existing datasets.
        resume: keep existing datasets made with the same settings (e.g. after an
            interruption) and generate the rest.
        progress: show progress bars.
    """

    tasks: list[str] = field(default_factory=lambda: ["drawer-open"])
    robot_demos: int = 10
    action_free_demos: int = 50
    failed_demos: int = 10
    observation: Annotated[ObservationConfig, _FLAT] = field(default_factory=ObservationConfig)
    action_free_demonstrator: Literal["expert", "perturbed"] = "expert"
    max_episode_steps: int = 300
    seed: int = 0
    workers: int | None = None
    backend: Literal["serial", "processes", "ray"] | None = None
    out: str = "data/demos"
    overwrite: bool = False
    resume: bool = False
    progress: bool = True

    def _check(self) -> None:
        # in run(), not __post_init__: tyro would box an error raised while it builds the
        # command, where the library's own errors get the one-line report
        for name in ("robot_demos", "action_free_demos", "failed_demos", "seed"):
            check_int(getattr(self, name), name, minimum=0)
        check_int(self.max_episode_steps, "max_episode_steps", minimum=1)
        if self.workers is not None:
            check_int(self.workers, "workers", minimum=1)

    def run(self) -> int:
        self._check()
        from torchrl_core.data import DemonstratorConfig, generate_task_datasets

        workers = self.workers
        if workers is None:
            workers = 1 if self.backend == "serial" else min(2, os.cpu_count() or 1)
        robot_view = dataclasses.replace(self.observation, remove_robot=False)
        counts = {
            "robot": self.robot_demos,
            "action_free": self.action_free_demos,
            "failed": self.failed_demos,
        }
        for task in _expand_tasks(self.tasks):
            paths = generate_task_datasets(
                task,
                self.out,
                counts,
                observation=robot_view,
                action_free_observation=self.observation,
                demonstrators={
                    "action_free": DemonstratorConfig(kind=self.action_free_demonstrator)
                },
                seed=self.seed,
                max_episode_steps=self.max_episode_steps,
                workers=workers,
                backend=self.backend,
                overwrite=self.overwrite,
                resume=self.resume,
                progress=self.progress,
            )
            for kind, path in paths.items():
                print(f"{task:<28} {kind:<12} -> {path}")
        return 0


def _encoder_config(scale: str = "cpu") -> OutcomeTrainingConfig:
    return OutcomeTrainingConfig(data=["data/demos"], out="runs/encoder", **TRAINING_PRESETS[scale])


@dataclass
class TrainEncoder:
    """Stage I: train CORE's outcome encoder f_phi on the action-free and failed datasets under
    --data (robot demos are never read): symmetric terminal InfoNCE + time-to-goal regression +
    terminal classification (paper, eq. 1-4). Writes OUT/encoder/ (the encoder alone, heads
    kept in its extra), OUT/diagnostics.json and OUT/embeddings.png (held-out demos),
    checkpoints (--resume) and TorchRL logs (CSV by default). Under torchrun (torchrun
    --nproc_per_node=N -m torchrl_core.cli train-encoder ...) the N processes train one encoder
    with DDP: --batch-size is the global batch (a multiple of N), the InfoNCE is over all of it,
    and rank 0 writes OUT.

    Attributes:
        scale: the defaults of --preset, --obs-key, --num-points and --num-negatives
            (torchrl_core.pipeline.TRAINING_PRESETS): cpu (small PointNet, 128 points, M=8),
            paper (DP3 widths, 512 points, M=16) or state (MLP on 'state'); an option given
            explicitly wins. `--scale paper --help` shows that scale's defaults.
        config: the run's settings.
        resume: continue the run in --out from its checkpoint.
        overwrite: replace the run in --out.
        progress: show the progress bar.
    """

    config: Annotated[OutcomeTrainingConfig, _FLAT] = field(default_factory=_encoder_config)
    scale: Literal["cpu", "paper", "state"] = "cpu"
    resume: bool = False
    overwrite: bool = False
    progress: bool = True

    def run(self) -> int:
        from torchrl_core.pipeline import train_outcome_encoder

        result = train_outcome_encoder(
            self.config, resume=self.resume, overwrite=self.overwrite, progress=self.progress
        )
        if os.environ.get("RANK", "0") != "0":  # under torchrun: rank 0 reports for all
            return 0
        diag = result.diagnostics
        print(f"encoder      -> {result.encoder_path}")
        print(
            f"steps {result.steps} in {result.seconds:.0f} s "
            f"({result.samples_per_second:.1f} samples/s)"
        )
        for key in ("terminal_retrieval_top1", "ttg_mae", "terminal_auroc"):
            value = diag.get(key)
            print(f"{key:<24} {'n/a' if value is None else f'{value:.3f}'}")
        print(f"embeddings   -> {diag.get('plot')}")
        return 0


def _prototype_default(name: str) -> Any:
    from torchrl_core.pipeline.goal_prototypes import build_prototype_bank

    return _default(build_prototype_bank, name)


@dataclass
class BuildPrototypes:
    """Stage II: encode the successful terminal windows of each task's action-free demos under
    --data with the frozen Stage-I encoder, cluster them with K-Means, keep the Top-K clusters
    by cardinality and average their centres (paper, eq. 5). Writes one file, loadable with
    torchrl_core.prototypes.GoalPrototypeBank.load, that records the encoder's fingerprint.

    Attributes:
        encoder: the Stage-I encoder checkpoint.
        data: dataset folders or roots.
        out: the output file.
        tasks: only these tasks; unset: every task found.
        method: topk: eq. 5; mean: the mean of all terminal embeddings; random: one of them.
        num_clusters: K-Means clusters.
        top_k: clusters kept, by cardinality.
        obs_key: the observation to encode; unset: the encoder's Stage-I setting.
        window: w, the terminal window; unset: Stage I's.
        num_points: points per cloud, a prefix of the stored FPS order; unset: Stage I's.
        seed: the K-Means seed (and the draw of 'random').
        overwrite: replace an existing --out file.
    """

    encoder: str = "runs/encoder/encoder"
    data: list[str] = field(default_factory=lambda: ["data/demos"])
    out: str = "runs/prototypes"
    tasks: list[str] | None = None
    method: Literal["topk", "mean", "random"] = _prototype_default("method")
    num_clusters: int = _prototype_default("num_clusters")
    top_k: int = _prototype_default("top_k")
    obs_key: str | None = None
    window: int | None = None
    num_points: int | None = None
    seed: int = _prototype_default("seed")
    overwrite: bool = False

    def _check(self) -> None:
        check_int(self.num_clusters, "num_clusters", minimum=1)
        check_int(self.top_k, "top_k", minimum=1)
        check_int(self.seed, "seed", minimum=0)
        for name in ("window", "num_points"):
            if getattr(self, name) is not None:
                check_int(getattr(self, name), name, minimum=1)

    def run(self) -> int:
        self._check()
        from torchrl_core.data import DEFAULT_TERMINAL_WINDOW
        from torchrl_core.modules import load_outcome_encoder
        from torchrl_core.pipeline import build_prototype_bank

        if os.path.exists(self.out) and not self.overwrite:
            raise OutputExistsError(f"{self.out} already exists; pass --overwrite to replace it.")
        encoder, config, extra = load_outcome_encoder(self.encoder)
        encoder.eval().requires_grad_(False)
        stage1 = extra.get("stage1") or {}
        obs_key = self.obs_key or stage1.get("obs_key") or config.obs_key
        window = self.window if self.window is not None else stage1.get("window")
        window = DEFAULT_TERMINAL_WINDOW if window is None else window
        num_points = self.num_points if self.num_points is not None else stage1.get("num_points")
        bank = build_prototype_bank(
            encoder,
            self.data,
            obs_key=obs_key,
            method=self.method,
            num_clusters=self.num_clusters,
            top_k=self.top_k,
            window=window,
            seed=self.seed,
            encoder_path=self.encoder,
            num_points=num_points,
            tasks=_expand_tasks(self.tasks) if self.tasks else None,
        )
        path = bank.save(self.out, overwrite=self.overwrite)
        print(
            f"encoder {bank.encoder_fingerprint} ({self.encoder}), obs_key={obs_key}, w={window}, "
            f"num_points={num_points}, method={self.method}"
        )
        for task in bank.tasks:
            info = bank.metadata["tasks"][task]
            line = f"{task:<28} {info['num_embeddings']:>6} terminal embeddings"
            if self.method == "topk":
                sizes = ",".join(map(str, info["cluster_sizes"]))
                selected = ",".join(map(str, info["selected_sizes"]))
                line += (
                    f"  K={info['num_clusters']} clusters (sizes {sizes})"
                    f"  top-{info['top_k']} sizes {selected}"
                )
            print(line)
        print(f"prototypes ({len(bank)} tasks, D={bank.dim}) -> {path}")
        return 0


@dataclass
class TrainPolicy:
    """Stage III: train a DP3-style (diffusion, 10 DDIM steps), MP1-style (MeanFlow, 1 step) or
    FlowPolicy-style (consistency flow, 1 step) action-chunk policy on robot demos, conditioned on nothing (--goal none), a text embedding
    (text), CORE's [z_t; z_goal] (core) or an ablation. Several --tasks train one multi-task
    policy. Writes OUT/policy/ (self-contained), OUT/checkpoint/ (resumable with --resume),
    OUT/evaluations.json and TorchRL logs. With --encoder, --goal-dim is the encoder's.

    Attributes:
        config: the run's settings.
        resume: continue the run in --out.
        overwrite: replace the run in --out.
        progress: show the progress bar.
    """

    config: Annotated[PolicyTrainingConfig, _FLAT] = field(
        default_factory=lambda: PolicyTrainingConfig(data=["data/demos"], out="runs/policy")
    )
    resume: bool = False
    overwrite: bool = False
    progress: bool = True

    def run(self) -> int:
        from torchrl_core.modules import load_outcome_encoder
        from torchrl_core.pipeline.policy_training import train_policy

        if self.config.encoder:  # z_t's size (and z_goal's, for the prototype methods)
            self.config.policy.goal_dim = load_outcome_encoder(self.config.encoder)[1].embed_dim
        result = train_policy(
            self.config, resume=self.resume, overwrite=self.overwrite, progress=self.progress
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


def _evaluate_default(name: str) -> Any:
    from torchrl_core.pipeline.policy_training import PolicyBundle

    return _default(PolicyBundle.evaluate, name)


@dataclass
class Evaluate:
    """Roll out a policy folder from `torchrl-core train-policy` on each of its tasks (or --tasks),
    on evaluation seeds disjoint from every demo seed; success = any step succeeded. Prints the
    success rate with a 95% Wilson interval per task.

    Attributes:
        policy: a policy folder.
        tasks: tasks; default: the policy's.
        episodes: episodes per task.
        envs: envs stepped together.
        backend: where the envs run (same results): this process, one process per env (TorchRL
            ParallelEnv), or --workers Ray actors (needs `pip install ray`).
        workers: Ray actors (default 1).
        max_retries: re-runs of a round whose env crashed, before its episodes count as failed.
        max_steps: the episode limit.
        seed: the seed of the policy's sampling noise.
        device: where the policy runs (cpu, cuda, cuda:N or mps); the envs step on the CPU.
        json: also write the results to this JSON file.
        record_video: record the first N episodes of each task as mp4 files (needs PyAV:
            the `video` extra); the same episodes, replayed: the results do not change.
        video_dir: where the videos go (VIDEO_DIR/videos/<task>_<episode>.mp4); default: the
            policy folder's parent.
        progress: show the progress bar.
    """

    policy: tyro.conf.Positional[str]
    tasks: list[str] | None = None
    episodes: int = 100
    envs: int = _evaluate_default("num_envs")
    backend: Literal["serial", "processes", "ray"] = _evaluate_default("backend")
    workers: int | None = None
    max_retries: int = _evaluate_default("max_retries")
    max_steps: int = _evaluate_default("max_steps")
    seed: int = _evaluate_default("noise_seed")
    device: str = "cpu"
    json: str | None = None
    record_video: int = 0
    video_dir: str | None = None
    progress: bool = True

    def _check(self) -> None:
        for name in ("episodes", "envs", "max_steps"):
            check_int(getattr(self, name), name, minimum=1)
        for name in ("max_retries", "seed", "record_video"):
            check_int(getattr(self, name), name, minimum=0)
        if self.workers is not None:
            check_int(self.workers, "workers", minimum=1)

    def run(self) -> int:
        self._check()
        from torchrl_core.persistence import atomic_write_text
        from torchrl_core.pipeline._device import resolve_device
        from torchrl_core.pipeline.policy_training import load_policy
        from torchrl_core.pipeline.results import wilson_interval

        # garbage where a policy folder should be is refused by its checksum, naming the file
        bundle = load_policy(self.policy, map_location=resolve_device(self.device))
        results = {}
        for task in self.tasks or bundle.tasks:
            res = bundle.evaluate(
                task,
                self.episodes,
                num_envs=self.envs,
                max_steps=self.max_steps,
                noise_seed=self.seed,
                backend=self.backend,
                workers=self.workers,
                max_retries=self.max_retries,
                progress=self.progress,
                **self._video_kwargs(),
            )
            lo, hi = wilson_interval(res.successes, res.episodes)
            results[task] = res.to_dict() | {"wilson_95": [lo, hi]}
            faults = (
                f"  ({len(res.faults)} env faults, {len(res.errors)} episodes failed on them)"
                if res.faults
                else ""
            )
            print(
                f"{task:<28} {res.successes:>4}/{res.episodes:<4} {res.success_rate:6.1%}  "
                f"[{lo:.1%}, {hi:.1%}]  {res.episodes_per_second:.2f} episodes/s{faults}"
            )
            for video in res.videos:
                print(f"  video of episode {video['episode']}: {video.get('path')}")
        if self.json:
            atomic_write_text(self.json, json.dumps(results, indent=2))
        return 0

    def _video_kwargs(self) -> dict:
        if not self.record_video:
            return {}
        folder = self.video_dir or os.path.dirname(os.path.abspath(self.policy))
        return {"record_video": self.record_video, "video_dir": folder}


def _print_study(result: dict) -> None:
    from torchrl_core.pipeline.results import markdown_tables, summarise

    print(markdown_tables(summarise(result["cells"]), protocol="final"))
    print(
        f"cells {result['done']}/{result['total']}; seconds by stage: "
        + (", ".join(f"{k} {v:.0f}" for k, v in result["seconds"].items()) or "none recorded")
    )
    print(f"report       -> {result['report']['report']}")


def _executor_options(items: Sequence[str]) -> dict[str, Any]:
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise InputError(f"--executor-option expects KEY=VALUE, got {item!r}.")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


@dataclass
class Study:
    """Run every cell (setting x method x task set x seed) of a study: demos, Stage I, Stage II
    (shared between the cells that use them), Stage III and the final evaluation. Finished cells
    are skipped on a rerun, so an interrupted study resumes. Writes OUT/report/report.md (both
    protocols' tables), results.json and training_curves.png. An ablation may share the main
    study's OUT: it reuses the demos, encoders and identical cells, and writes
    OUT/report-<name>/.

    Attributes:
        config: a shipped config name, or a TOML (or JSON) file.
        set: change one setting of the config (repeatable), e.g. --set stage3.epochs=5 --set
            'seeds=[0, 1]'; the value is read as a TOML value, else as a string.
        out: the study folder; default: runs/<config name>.
        max_cells: stop after this many cells.
        only: run only these methods' cells.
        only_settings: run only these settings' cells (e.g. untrained); with --only, the
            cells of both.
        finished_only: run nothing: report the cells already finished (e.g. while others
            still run).
        device: overrides the config's device (cpu, cuda, cuda:N or mps); a study may resume
            on another one.
        executor: run the cells as jobs: processes (this machine, --executor-option
            max_workers=N), local or slurm (submitit; job files in OUT/jobs); none: one by one
            here.
        executor_option: an executor parameter KEY=VALUE (repeatable; submitit's, e.g.
            slurm_partition=gpu, timeout_min=600, gpus_per_node=1); VALUE is read as JSON when
            it parses.
        progress: show progress bars.
    """

    config: str
    set: Annotated[list[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    out: str | None = None
    max_cells: int | None = None
    only: list[str] | None = None
    only_settings: list[str] | None = None
    finished_only: bool = False
    device: str | None = None
    executor: Literal["none", "processes", "local", "slurm"] = "none"
    executor_option: Annotated[list[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    progress: bool = True

    def _check(self) -> None:
        if self.max_cells is not None:
            check_int(self.max_cells, "max_cells", minimum=1)

    def run(self) -> int:
        self._check()
        from torchrl_core.pipeline._device import check_device_name
        from torchrl_core.pipeline.study import load_study_config, run_study

        cfg = load_study_config(self.config, self.set)
        if self.device is not None:
            cfg.device = check_device_name(self.device)
        out = self.out or os.path.join("runs", cfg.name)
        unknown = sorted(set(self.only or ()) - set(cfg.methods))
        if unknown:  # before run_study creates the study folder
            raise InputError(f"--only: methods {unknown} are not in the study's {cfg.methods}.")
        names = [setting.name for setting in cfg.settings]
        unknown = sorted(set(self.only_settings or ()) - set(names))
        if unknown:
            raise InputError(f"--only-settings: settings {unknown} are not in the study's {names}.")
        result = run_study(
            cfg,
            out,
            progress=self.progress,
            max_cells=self.max_cells,
            only_methods=self.only,
            only_settings=self.only_settings,
            executor=self._executor(out),
            finished_only=self.finished_only,
        )
        _print_study(result)
        return 0

    def _executor(self, out: str) -> Any:
        if self.executor == "none":
            if self.executor_option:
                raise InputError("--executor-option needs --executor processes, local or slurm.")
            return None
        from torchrl_core.pipeline.study_executors import make_study_executor

        folder = None if self.executor == "processes" else os.path.join(out, "jobs")
        try:
            return make_study_executor(
                self.executor, folder, **_executor_options(self.executor_option)
            )
        except ImportError as err:  # submitit missing: the message says what to install
            raise RunError(str(err)) from err


@dataclass
class Quickstart:
    """The whole pipeline on a small embedded setting: demos for three Meta-World tasks, Stage
    I, Stage II, and three DP3-style policies (the backbone alone, +TEXT and +CORE), each
    evaluated on episodes disjoint from the demos; prints the success table and writes a report
    folder (markdown, PNG, JSON). About 10 minutes on 2 CPU cores, no download, no GPU.
    Rerunning resumes.

    Attributes:
        out: the output folder.
        progress: show progress bars.
    """

    out: str = "runs/quickstart"
    progress: bool = True

    def run(self) -> int:
        from torchrl_core.pipeline.study import load_study_config, run_study

        start = time.perf_counter()
        result = run_study(load_study_config("quickstart"), self.out, progress=self.progress)
        _print_study(result)
        print(f"quickstart wall time {time.perf_counter() - start:.0f} s")
        return 0


@dataclass
class Info:
    """Print the metadata summary of a dataset folder, or of every dataset under a folder.

    Attributes:
        path: a dataset folder or a root holding several.
        json: print the full metadata as JSON.
    """

    path: tyro.conf.Positional[str]
    json: bool = False

    def run(self) -> int:
        from torchrl_core.data import DatasetFormatError, find_demo_datasets, read_metadata

        # A dataset folder, or a root holding several; with neither, read_metadata says why.
        paths = find_demo_datasets(self.path)
        if not paths:
            read_metadata(self.path)
            raise DatasetFormatError(f"{self.path} holds no torchrl_core demo dataset.")
        for path in paths:
            meta = read_metadata(path)
            if self.json:
                print(json.dumps({"path": str(path), **meta}, indent=2))
            else:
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
    for key, fmt in (("attempts", "{} attempts"), ("seconds", "{} s"), ("source", "source={}")):
        if meta.get(key) not in (None, ""):
            parts.append(fmt.format(meta[key]))
    return ", ".join(parts)


@dataclass
class Tasks:
    """List the 50 Meta-World v3 tasks with their difficulty group (Seo et al. 2022) and
    instruction.

    Attributes:
        group: only this group.
    """

    group: Literal["easy", "medium", "hard", "very_hard"] | None = None

    def run(self) -> int:
        from torchrl_core.tasks import ALL_TASKS, TASK_INSTRUCTIONS, task_group

        for task in ALL_TASKS:
            group = task_group(task)
            if self.group in (None, group):
                print(f"{task:<28} {group:<10} {TASK_INSTRUCTIONS[task]}")
        return 0


#: The subcommands by name, each a dataclass with a ``run() -> int`` method.
COMMANDS: dict[str, type] = {
    "generate": Generate,
    "train-encoder": TrainEncoder,
    "build-prototypes": BuildPrototypes,
    "train-policy": TrainPolicy,
    "evaluate": Evaluate,
    "study": Study,
    "quickstart": Quickstart,
    "info": Info,
    "tasks": Tasks,
}

#: what an interrupted command leaves behind, by command (the interrupt message names it)
_INTERRUPTED_LEAVES = {
    "generate": "the datasets finished before the interrupt are kept, no partial one is left; "
    "--resume generates the rest",
    "train-encoder": "the last checkpoint (OUT/checkpoint/) is intact; --resume continues from it",
    "train-policy": "the last checkpoint (OUT/checkpoint/) is intact; --resume continues from it",
    "build-prototypes": "no prototype file was written",
    "evaluate": "nothing was written",
    "study": "the finished cells are kept (OUT/cells/*/result.json) and a running cell's last "
    "checkpoint is intact; the same command resumes",
    "quickstart": "the finished cells and a running cell's last checkpoint are kept; the same "
    "command resumes",
}


def _defaults(command: str, argv: Sequence[str]) -> Any:
    """The instance whose values the options default to (``train-encoder --scale``'s)."""
    if command != "train-encoder":
        return None
    scale = "cpu"
    for i, arg in enumerate(argv):
        if arg == "--scale" and i + 1 < len(argv):
            scale = argv[i + 1]
        elif arg.startswith("--scale="):
            scale = arg.split("=", 1)[1]
    if scale not in TRAINING_PRESETS:
        return None  # the parser refuses it, listing the accepted scales
    return TrainEncoder(config=_encoder_config(scale), scale=scale)  # type: ignore[arg-type]


def parse(argv: Sequence[str]) -> Any:
    """The subcommand's dataclass built from ``argv`` (``[command, *options]``); usage errors
    exit with status 2 after tyro's message."""
    command, rest = argv[0], list(argv[1:])
    default = _defaults(command, rest)
    kwargs = {} if default is None else {"default": default}
    if command == "study":  # the shipped configs, listed from the package
        from torchrl_core.pipeline.study import SHIPPED_STUDIES

        doc = inspect.cleandoc(Study.__doc__ or "").split("Attributes:")[0].strip()
        kwargs["description"] = f"{doc} Shipped configs: {', '.join(SHIPPED_STUDIES)}."
    return tyro.cli(
        COMMANDS[command],
        prog=f"torchrl-core {command}",
        args=rest,
        config=(tyro.conf.OmitArgPrefixes,),
        registry=_json_dicts(),
        **kwargs,
    )


#: one line per subcommand, for ``torchrl-core --help``
_SUMMARIES = {
    "generate": "generate Meta-World demonstrations (robot, action-free, failed) to disk",
    "train-encoder": "Stage I: train the outcome encoder on action-free (and failed) demos",
    "build-prototypes": "Stage II: build each task's goal prototype from its action-free demos",
    "train-policy": "Stage III: train a DP3-, MP1- or FlowPolicy-style chunk policy (+TEXT, +CORE...)",
    "evaluate": "success rate of a trained policy on seeds disjoint from every demo",
    "study": "run a study (tasks x methods x seeds x settings), resumable, with a report",
    "quickstart": "the whole pipeline on a small embedded setting (~10 min on 2 CPU cores)",
    "info": "describe a demonstration dataset (or every dataset under a folder)",
    "tasks": "list the 50 Meta-World v3 tasks, their difficulty group and instruction",
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [f"  {name:<{width}}  {_SUMMARIES[name]}" for name in COMMANDS]
    return (
        "usage: torchrl-core [--version] [--debug] <subcommand> [options]\n\n"
        f"{_DESCRIPTION}\n\nSubcommands:\n" + "\n".join(lines)
    )


def help_text(command: str) -> str:
    """The ``--help`` text of one subcommand, as the terminal shows it (the docs include it).

    Examples:
        >>> "--weight-decay" in help_text("train-policy")
        True
    """
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        parse([command, "--help"])
    return out.getvalue()


def _one_line(err: BaseException) -> str:
    """The error's message on one line (an ``UnknownKeyError``'s ``str`` has no quotes)."""
    return " ".join(str(err).split()) or type(err).__name__


# Reported on one line: what the library raises on purpose (a message that names the argument,
# file or key and what it accepts) and the OS's errors for a missing, unreadable or unwritable
# file. Anything else is a bug and keeps its traceback.
_INPUT_ERRORS = (TorchRLCoreError, OSError)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``torchrl-core``; returns the exit status.

    Bad input (an unknown task, an out-of-range option, a missing or unreadable file, a missing
    optional dependency) gives exit status 2 and a one-line ``torchrl-core <command>: error:
    ...`` on stderr, never a traceback (``--debug`` raises it with its traceback instead); usage
    errors (an unknown option, a value of the wrong type) are tyro's, with status 2. An
    interrupt (Ctrl-C) gives exit status 130 and says what the command left on disk.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = False
    while args and args[0] in ("--debug", "--version"):
        if args.pop(0) == "--version":
            print(torchrl_core.__version__)
            return 0
        debug = True
    if not args or args[0] in ("-h", "--help"):
        print(_usage(), file=sys.stdout if args else sys.stderr)
        return 0 if args else 2
    command = args[0]
    if command not in COMMANDS:
        print(
            f"torchrl-core: error: unknown subcommand {command!r}; accepted: "
            f"{', '.join(COMMANDS)}.",
            file=sys.stderr,
        )
        return 2
    try:
        return parse(args).run()
    except _INPUT_ERRORS as err:
        if debug:
            raise
        print(f"torchrl-core {command}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if debug:
            raise
        left = _INTERRUPTED_LEAVES.get(command, "nothing was written")
        print(f"torchrl-core {command}: interrupted; {left}.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
