"""Generation of Meta-World demonstrations: robot demos, action-free demos and failed demos.

Each episode is one ``env.rollout`` of a :class:`ScriptedDemonstrator` from the initial state of
its own seed. The three kinds draw their seeds from disjoint ranges (:data:`SEED_OFFSETS`), so an
action-free demo never replays a robot demo's initial state (the authors' release overlaps the
two). An episode is kept when its outcome matches its kind (success for ``robot`` and
``action_free``, failure for ``failed``); the next seed is tried otherwise. Seeds are consumed in
order and kept in order, so the dataset is the same whatever the number of workers.

Where the episodes run is one switch, ``backend`` (:data:`GENERATION_BACKENDS`):

* ``"serial"``: one env in this process (the default for ``workers=1``);
* ``"processes"``: ``workers`` spawned processes, one env each (the default for ``workers > 1``);
* ``"ray"``: ``workers`` Ray actors, one env each (Ray is an optional dependency,
  ``pip install "torchrl-core[ray]"``); an actor that dies is replaced and its seed re-run.

Every backend hands out seeds in order, keeps a window of them in flight and accepts the results
in seed order, so the kept episodes are bitwise the ones the serial backend keeps.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing as mp
import os
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl import torchrl_logger
from tqdm.auto import tqdm

from torchrl_core._ray import _import_ray, ordered_actor_map
from torchrl_core._validation import check_int
from torchrl_core.data.dataset import (
    DEMO_KINDS,
    _episode_bounds,
    package_versions,
    read_metadata,
    verify_demo_dataset,
    write_demo_dataset,
)
from torchrl_core.data.demonstrators import DemonstratorConfig, ScriptedDemonstrator
from torchrl_core.envs.metaworld import (
    MAX_EPISODE_STEPS,
    METAWORLD_CAMERAS,
    _check_obs_modes,
    make_metaworld_env,
)
from torchrl_core.envs.point_cloud import DEFAULT_CROP_BOX, FPS_BACKENDS, CropBox, check_crop_box
from torchrl_core.errors import InputError, InputTypeError, OutputExistsError, RunError
from torchrl_core.tasks import resolve_task_name, task_id

__all__ = [
    "GENERATION_BACKENDS",
    "SOURCE_SEED_STRIDE",
    "ActionFreeSource",
    "SEED_OFFSETS",
    "DemoSpec",
    "ObservationConfig",
    "check_generation_backend",
    "default_dataset_path",
    "generate_demo_dataset",
    "generate_demos",
    "generate_task_datasets",
]

SEED_OFFSETS = {"robot": 0, "action_free": 1_000_000, "failed": 2_000_000, "eval": 10_000_000}
"""Where each kind's seeds start (added to the user's base seed). ``eval`` is reserved for
evaluation episodes, so no evaluation episode starts where a demonstration did."""

_DEFAULT_DEMONSTRATOR = {"robot": "expert", "action_free": "expert", "failed": "stopped"}

GENERATION_BACKENDS: tuple[str, ...] = ("serial", "processes", "ray")
"""Where demo generation runs (see the module docstring): same episodes, different placement."""


def check_generation_backend(backend: str | None, workers: int) -> str:
    """Validates a generation backend choice; returns the backend that will run.

    ``None`` keeps the historical rule: ``"serial"`` for ``workers=1``, ``"processes"`` otherwise.
    ``"serial"`` runs in this process, so it takes ``workers=1`` only; ``"processes"`` and
    ``"ray"`` run ``workers`` processes or Ray actors (``workers=1`` included).

    Args:
        backend: one of :data:`GENERATION_BACKENDS`, or ``None``.
        workers: processes or actors, an integer >= 1.

    Returns:
        The backend name.

    Raises:
        ValueError: an unknown backend (the message lists the accepted ones), ``workers`` not a
            positive integer, or ``"serial"`` with ``workers > 1``.

    Examples:
        >>> check_generation_backend(None, 1), check_generation_backend(None, 2)
        ('serial', 'processes')
        >>> check_generation_backend("ray", 1)
        'ray'
        >>> check_generation_backend("threads", 2)
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: unknown generation backend 'threads'; accepted values: ['serial', 'processes', 'ray'].
        >>> check_generation_backend("serial", 2)
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: the serial generation backend runs in this process (workers=1), got workers=2; use backend='processes' or 'ray' for more workers.
    """
    check_int(workers, "workers", minimum=1)
    if backend is None:
        return "serial" if workers == 1 else "processes"
    if backend not in GENERATION_BACKENDS:
        raise InputError(
            f"unknown generation backend {backend!r}; accepted values: {list(GENERATION_BACKENDS)}."
        )
    if backend == "serial" and workers != 1:
        raise InputError(
            f"the serial generation backend runs in this process (workers=1), got "
            f"workers={workers}; use backend='processes' or 'ray' for more workers."
        )
    return backend


@dataclass
class ObservationConfig:
    """Observation settings of a dataset (the :func:`make_metaworld_env` arguments).

    Validated at construction, so that bad settings fail before any worker starts.

    Attributes:
        obs: observation modes to store (:data:`~torchrl_core.envs.OBS_MODES`).
        num_points: points per cloud, farthest-point sampled (a prefix keeps the FPS order).
        camera: Meta-World camera for point clouds and pixels.
        image_size: render size in pixels.
        remove_robot: remove the robot from the observations (embodiment-free demos): its
            points from the clouds, its hand and gripper entries from ``state`` (zeroed).
        include_goal: add the goal position to ``state``.
        goal_marker: draw the goal site in point clouds and pixels (the goal visible, as in
            DP3's renders).
        crop_box: the point-cloud crop: ``"workspace"`` (objects and gripper), ``"table"``
            (the whole table and the robot's base, the crop before the point-cloud gate), or
            ``((x0, x1), (y0, y1), (z0, z1))`` in metres; stored as the box.
        fps_backend: farthest point sampling's implementation (:data:`FPS_BACKENDS`).

    Examples:
        >>> cfg = ObservationConfig(obs=("state",))
        >>> cfg.obs, cfg.num_points
        (('state',), 512)
        >>> cfg.env_kwargs()["obs"]  # the demonstrators read the raw state
        ('state', 'full_state')
        >>> ObservationConfig(camera="top")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: Unknown camera 'top'; Meta-World has: topview, corner, ...
    """

    obs: tuple[str, ...] = ("point_cloud", "agent_pos", "state")
    num_points: int = 512
    camera: str = "corner4"
    image_size: int = 128
    remove_robot: bool = False
    include_goal: bool = False
    goal_marker: bool = False
    crop_box: CropBox = DEFAULT_CROP_BOX
    fps_backend: str = "auto"

    def __post_init__(self) -> None:
        # Validated here, in the parent process, so bad input fails before workers start.
        self.obs = _check_obs_modes(self.obs)
        self.crop_box = check_crop_box(self.crop_box)
        if not isinstance(self.num_points, int) or self.num_points <= 0:
            raise InputError(f"num_points must be a positive integer, got {self.num_points!r}.")
        if not isinstance(self.image_size, int) or self.image_size <= 0:
            raise InputError(f"image_size must be a positive integer, got {self.image_size!r}.")
        if self.camera not in METAWORLD_CAMERAS:
            raise InputError(
                f"Unknown camera {self.camera!r}; Meta-World has: {', '.join(METAWORLD_CAMERAS)}."
            )
        if self.fps_backend not in FPS_BACKENDS:
            raise InputError(
                f"Unknown FPS backend {self.fps_backend!r}; accepted: {', '.join(FPS_BACKENDS)}."
            )

    def env_kwargs(self) -> dict[str, Any]:
        kw = self.__dict__.copy()
        # The demonstrators read the raw state; it is dropped again unless asked for.
        kw["obs"] = tuple(dict.fromkeys((*self.obs, "full_state")))
        return kw


@dataclass
class DemoSpec:
    """What to generate for one task and one kind of demonstration.

    Attributes:
        task: Meta-World task.
        kind: ``"robot"`` (observations + actions), ``"action_free"`` (observations only) or
            ``"failed"`` (observations only, episodes that do not succeed).
        num_episodes: episodes to keep.
        seed: base seed; episode seeds start at ``seed + SEED_OFFSETS[kind]``.
        observation: observation settings.
        demonstrator: demonstrator config (default: the expert, or ``stopped`` for failed demos).
        max_episode_steps: horizon of one episode (<= 500).
        max_attempts: give up after this many seeds (default ``3 * num_episodes + 10``).

    Examples:
        >>> spec = DemoSpec("reach", "failed", 4)
        >>> spec.task, spec.demonstrator.kind, spec.max_attempts
        ('reach-v3', 'stopped', 22)
        >>> spec.first_seed == SEED_OFFSETS["failed"]  # failed demos get their own seeds
        True
        >>> DemoSpec("reach", "expert", 4)
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: Unknown demo kind 'expert'; accepted: robot, action_free, failed.
    """

    task: str
    kind: str
    num_episodes: int
    seed: int = 0
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    demonstrator: DemonstratorConfig | None = None
    max_episode_steps: int = 300
    max_attempts: int | None = None

    def __post_init__(self) -> None:
        self.task = resolve_task_name(self.task)
        if self.kind not in DEMO_KINDS:
            raise InputError(f"Unknown demo kind {self.kind!r}; accepted: {', '.join(DEMO_KINDS)}.")
        if not isinstance(self.num_episodes, int) or self.num_episodes < 0:
            raise InputError(f"num_episodes must be an integer >= 0, got {self.num_episodes!r}.")
        if not 0 < self.max_episode_steps <= MAX_EPISODE_STEPS:
            raise InputError(
                f"max_episode_steps must be in [1, {MAX_EPISODE_STEPS}], got {self.max_episode_steps}."
            )
        if self.demonstrator is None:
            self.demonstrator = DemonstratorConfig(kind=_DEFAULT_DEMONSTRATOR[self.kind])
        if self.max_attempts is None:
            self.max_attempts = 3 * self.num_episodes + 10

    @property
    def first_seed(self) -> int:
        return self.seed + SEED_OFFSETS[self.kind]


class _EpisodeWorker:
    """Holds one env and one demonstrator; rolls out the episode of a given seed."""

    def __init__(self, spec: DemoSpec) -> None:
        self.spec = spec
        self.env = make_metaworld_env(
            spec.task,
            seed=None,
            max_episode_steps=spec.max_episode_steps,
            terminate_on_success=spec.kind != "failed",
            **spec.observation.env_kwargs(),
        )
        self.demonstrator = ScriptedDemonstrator(spec.task, spec.demonstrator)

    def __call__(self, seed: int) -> tuple[int, bool, TensorDictBase | None]:
        spec = self.spec
        self.demonstrator.reset(seed)
        with torch.no_grad():
            traj = self.env.rollout(
                self.demonstrator.horizon(spec.max_episode_steps),
                self.demonstrator,
                auto_reset=False,
                tensordict=self.env.reset(seed=seed),
                break_when_any_done=True,
            )
        success = bool(traj["next", "success"][-1])
        keep = success == (spec.kind != "failed")
        return seed, success, (traj if keep else None)

    def close(self) -> None:
        self.env.close()


_WORKER: _EpisodeWorker | None = None


def _init_process(spec: DemoSpec) -> None:
    global _WORKER
    torch.set_num_threads(1)  # one process per core: intra-op threads would only contend
    _WORKER = _EpisodeWorker(spec)


def _run_in_process(seed: int) -> tuple[int, bool, TensorDictBase | None]:
    assert _WORKER is not None, "worker process not initialised"
    return _WORKER(seed)


class _RayEpisodeActor:
    """The body of a Ray actor: builds its episode worker once, then rolls out the seeds it gets."""

    def __init__(self, spec: DemoSpec, worker_cls: type[_EpisodeWorker]) -> None:
        torch.set_num_threads(1)  # one actor per CPU: intra-op threads would only contend
        self.worker = worker_cls(spec)

    def pid(self) -> int:
        return os.getpid()

    def run(self, seed: int) -> tuple[int, bool, TensorDictBase | None]:
        return self.worker(seed)


def _finalize_episode(
    traj: TensorDictBase, spec: DemoSpec, index: int, seed: int
) -> TensorDictBase:
    """Adds the per-episode labels and drops what this kind of demo must not carry."""
    n = traj.shape[0]
    traj = traj.clone()
    traj.set("episode", torch.full((n,), index, dtype=torch.int64))
    traj.set("seed", torch.full((n,), seed, dtype=torch.int64))
    traj.set("task_id", torch.full((n,), task_id(spec.task), dtype=torch.int64))
    traj.set("episode_success", torch.full((n,), spec.kind != "failed", dtype=torch.bool))
    traj.set("episode_length", torch.full((n,), n, dtype=torch.int64))
    drop = [] if "full_state" in spec.observation.obs else ["full_state", ("next", "full_state")]
    if spec.kind != "robot":
        drop += ["action", ("next", "reward")]
    return traj.exclude(*drop)


def generate_demos(
    spec: DemoSpec,
    *,
    workers: int = 1,
    backend: str | None = None,
    progress: bool = True,
    max_retries: int = 2,
    ray_init_kwargs: dict[str, Any] | None = None,
    ray_actor_options: dict[str, Any] | None = None,
) -> tuple[TensorDictBase, dict[str, Any]]:
    """Generates the episodes of ``spec``.

    The episodes do not depend on ``backend`` or ``workers``: seeds are tried in order and the
    results accepted in seed order whatever runs them, so every backend keeps the episodes (and
    rejects the seeds) that the serial one does, bitwise.

    Args:
        spec: what to generate.

    Keyword Args:
        workers: processes or Ray actors to use (one environment each).
        backend: ``"serial"`` (this process; ``workers`` must be 1), ``"processes"``
            (``workers`` spawned processes) or ``"ray"`` (``workers`` Ray actors); ``None``:
            ``"serial"`` for ``workers=1``, ``"processes"`` otherwise (see
            :func:`check_generation_backend`).
        progress: show a tqdm progress bar.
        max_retries: ``"ray"``: times a seed is re-run on a fresh actor after the actor running
            it died (its process killed, out of memory) before generation fails.
        ray_init_kwargs: ``"ray"``: arguments of ``ray.init`` when no Ray runtime is running
            yet (one already connected to, e.g. a cluster, is used as it is).
        ray_actor_options: ``"ray"``: options of each actor for ``ray.remote`` (default
            ``{"num_cpus": 1}``).

    Returns:
        ``(episodes, info)``: the ``[num_steps]`` TensorDict of concatenated episodes and a dict
        with the kept and rejected seeds, the attempt count, the wall time, the backend and its
        worker count, and (``"ray"``) the actor restarts.

    Raises:
        ValueError: an unknown backend, ``workers < 1``, ``backend="serial"`` with
            ``workers > 1``, or a negative ``max_retries``.
        ImportError: ``backend="ray"`` without Ray installed (the message says how to install it).
        RuntimeError: fewer than ``num_episodes`` episodes matched their kind within
            ``max_attempts`` seeds; or (``"ray"``) a seed's actor died more than
            ``max_retries`` times, or an actor could not be built.

    Examples:
        >>> spec = DemoSpec("reach", "robot", 2, observation=ObservationConfig(obs=("state",)))
        >>> episodes, info = generate_demos(spec, progress=False)
        >>> episodes["episode"].unique().tolist(), info["seeds"], info["backend"]
        ([0, 1], [0, 1], 'serial')
        >>> generate_demos(spec, backend="threads")
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: unknown generation backend 'threads'; accepted values: ['serial', 'processes', 'ray'].
    """
    backend = check_generation_backend(backend, workers)
    check_int(max_retries, "max_retries", minimum=0)
    start = time.perf_counter()
    restarts: list[dict[str, Any]] = []
    kept: list[TensorDictBase] = []
    seeds: list[int] = []
    rejected: list[int] = []
    bar = tqdm(
        total=spec.num_episodes,
        desc=f"{spec.task} {spec.kind}",
        unit="ep",
        disable=not progress or spec.num_episodes == 0,
    )

    def accept(result: tuple[int, bool, TensorDictBase | None]) -> None:
        seed, _, traj = result
        if traj is None:
            rejected.append(seed)
        else:
            kept.append(_finalize_episode(traj, spec, len(kept), seed))
            seeds.append(seed)
        bar.set_postfix(tried=len(kept) + len(rejected), refresh=False)
        bar.update(len(kept) - bar.n)

    candidates = iter(range(spec.first_seed, spec.first_seed + spec.max_attempts))
    try:
        if spec.num_episodes == 0:
            pass
        elif backend == "serial":
            worker = _EpisodeWorker(spec)
            try:
                for seed in candidates:
                    accept(worker(seed))
                    if len(kept) == spec.num_episodes:
                        break
            finally:
                worker.close()
        elif backend == "processes":
            _generate_parallel(spec, workers, candidates, accept, lambda: len(kept))
        else:
            _generate_ray(
                spec,
                workers,
                candidates,
                accept,
                lambda: len(kept),
                restarts,
                max_retries=max_retries,
                ray_init_kwargs=ray_init_kwargs,
                ray_actor_options=ray_actor_options,
            )
    finally:
        bar.close()
    if len(kept) < spec.num_episodes:
        raise RunError(
            f"Only {len(kept)} of {spec.num_episodes} {spec.kind} episodes of {spec.task} "
            f"matched their kind in {spec.max_attempts} seeds; raise max_attempts or change "
            "the demonstrator."
        )
    info = {
        "seeds": seeds,
        "rejected_seeds": rejected,
        "attempts": len(seeds) + len(rejected),
        "seconds": round(time.perf_counter() - start, 2),
        "backend": backend,
        "workers": workers,
    }
    if backend == "ray":
        info["actor_restarts"] = restarts
    episodes = torch.cat(kept) if kept else TensorDict({}, batch_size=[0])
    return episodes, info


def _generate_parallel(spec, workers, candidates, accept, num_kept) -> None:
    # Keep a window of seeds in flight but consume results in seed order, so the kept set is
    # exactly what a single process would keep.
    ctx = mp.get_context("spawn")  # fork would copy this process's OpenGL/threads state
    with ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_init_process, initargs=(spec,)
    ) as pool:
        window: deque[Future] = deque()
        try:
            while True:
                while len(window) < 2 * workers:
                    seed = next(candidates, None)
                    if seed is None:
                        break
                    window.append(pool.submit(_run_in_process, seed))
                if not window:
                    return
                accept(window.popleft().result())
                if num_kept() == spec.num_episodes:
                    return
        finally:
            for fut in window:
                fut.cancel()


def _generate_ray(
    spec: DemoSpec,
    workers: int,
    candidates,
    accept,
    num_kept,
    restarts: list[dict[str, Any]],
    *,
    max_retries: int,
    ray_init_kwargs: dict[str, Any] | None,
    ray_actor_options: dict[str, Any] | None,
) -> None:
    # The window of _generate_parallel over Ray actors (ordered_actor_map: dead actors are
    # replaced and their seeds re-run, results accepted in seed order).
    ray = _import_ray("demo generation with backend='ray'", "backend='serial' or 'processes'")
    options = {"num_cpus": 1, **(ray_actor_options or {})}
    if not ray.is_initialized():
        # a local runtime with at least a CPU per actor: with fewer, actors would wait forever
        # (more actors than cores oversubscribe them, as workers > cores processes do)
        need = math.ceil(workers * float(options["num_cpus"]))
        ray.init(
            **{
                "include_dashboard": False,
                "logging_level": "WARNING",
                "num_cpus": max(os.cpu_count() or 1, need),
                **(ray_init_kwargs or {}),
            }
        )
    remote_actor = ray.remote(**options)(_RayEpisodeActor)
    name = f"demo generation (ray) of {spec.task} {spec.kind}"

    def on_retry(seed: int, idx: int, attempt: int, reason: str) -> None:
        restarts.append({"seed": seed, "attempt": attempt, "reason": reason})
        torchrl_logger.warning(
            f"{name}: actor {idx} died running seed {seed} ({reason}); starting a new "
            f"one and re-running its seeds (retry {attempt} of {max_retries})"
        )

    def give_up(seed: int, reason: str, err: BaseException) -> None:
        raise RunError(
            f"{name}: the actor running seed {seed} died {max_retries + 1} time(s) "
            f"(max_retries={max_retries}); last: {reason}"
        ) from err

    # the worker class is looked up here and handed to the actors, so that they build exactly
    # the class this process sees (a test injects faults with a subclass)
    results = ordered_actor_map(
        ray,
        remote_actor,
        (spec, _EpisodeWorker),
        candidates,
        workers=workers,
        max_retries=max_retries,
        name=name,
        ready="pid",
        give_up=give_up,
        on_retry=on_retry,
    )
    # results in seed order, as one process would keep them; closing the map kills the actors
    with contextlib.closing(results):
        for _, result in results:
            accept(result)
            if num_kept() == spec.num_episodes:
                return


def generate_demo_dataset(
    spec: DemoSpec,
    path: str | os.PathLike,
    *,
    workers: int = 1,
    backend: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Generates the episodes of ``spec`` and writes them as a dataset folder at ``path``.

    The target is checked before any work starts, and written atomically at the end. The
    metadata records the settings, the kept and rejected seeds, the episode boundaries and
    the package versions.

    Args:
        spec: what to generate.
        path: the dataset folder to create.

    Keyword Args:
        workers, backend, progress: as in :func:`generate_demos`.
        overwrite: replace an existing dataset at ``path`` (see :func:`write_demo_dataset`).

    Returns:
        The dataset path; load it with :class:`~torchrl_core.data.DemoDataset`.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is false.
        RuntimeError: as in :func:`generate_demos`.

    Examples:
        One action-free demo of reach, state observations only:

        >>> import shutil, tempfile
        >>> from pathlib import Path
        >>> from torchrl_core.data import DemoDataset
        >>> root = Path(tempfile.mkdtemp())
        >>> spec = DemoSpec("reach", "action_free", 1, observation=ObservationConfig(obs=("state",)))
        >>> ds = DemoDataset(generate_demo_dataset(spec, root / "demos", progress=False))
        >>> ds.kind, ds.num_episodes, ds.metadata["seeds"]
        ('action_free', 1, [1000000])
        >>> "action" in ds.data.keys(), bool(ds.data["next", "success"][-1])  # no actions; success
        (False, True)
        >>> shutil.rmtree(root)
    """
    path = Path(path)
    check_generation_backend(backend, workers)
    if path.exists() and not overwrite:
        raise OutputExistsError(
            f"{path} already exists; pass overwrite=True (CLI: --overwrite) to replace it."
        )
    episodes, info = generate_demos(spec, workers=workers, backend=backend, progress=progress)
    starts, lengths = _episode_bounds(episodes["episode"]) if episodes.numel() else ([], [])
    metadata = {
        "task_id": task_id(spec.task),
        "num_steps": int(episodes.shape[0]),
        "episode_starts": starts,
        "episode_lengths": lengths,
        "seed_offset": SEED_OFFSETS[spec.kind],
        **_settings(spec),
        "terminate_on_success": spec.kind != "failed",
        "has_actions": spec.kind == "robot",
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "versions": package_versions(),
        **info,
    }
    torchrl_logger.info(
        f"{spec.task} {spec.kind}: kept {spec.num_episodes} of {info['attempts']} episodes "
        f"in {info['seconds']} s"
    )
    return write_demo_dataset(path, episodes, metadata, overwrite=overwrite)


def _settings(spec: DemoSpec) -> dict[str, Any]:
    """The metadata entries that decide a dataset's content, JSON-normalised."""
    return json.loads(
        json.dumps(
            {
                "task": spec.task,
                "kind": spec.kind,
                "num_episodes": spec.num_episodes,
                "base_seed": spec.seed,
                "max_episode_steps": spec.max_episode_steps,
                "observation": spec.observation.__dict__,
                "demonstrator": spec.demonstrator.to_dict(),
            }
        )
    )


def _check_same_settings(spec: DemoSpec, path: Path) -> None:
    meta = read_metadata(path)
    wanted = _settings(spec)
    differ = [k for k, v in wanted.items() if meta.get(k) != v]
    if differ:
        raise OutputExistsError(
            f"{path} exists but was generated with other settings (differs in: "
            f"{', '.join(differ)}); pass overwrite=True (CLI: --overwrite) to regenerate it."
        )
    verify_demo_dataset(path)  # a damaged dataset is refused, not kept


def default_dataset_path(root: str | os.PathLike, task: str, kind: str) -> Path:
    """``<root>/<task>/<kind>``: where the CLI puts each dataset (``task`` in its ``-v3`` name).

    Examples:
        >>> default_dataset_path("data/demos", "drawer-open", "robot").as_posix()
        'data/demos/drawer-open-v3/robot'
    """
    return Path(root) / resolve_task_name(task) / kind


SOURCE_SEED_STRIDE = 100_000
"""Seed distance between the action-free sources of one task: source ``i`` (``i = 1`` the main
``action_free`` dataset, ``i >= 2`` an :class:`ActionFreeSource`) starts at
``seed + SEED_OFFSETS["action_free"] + (i - 1) * SOURCE_SEED_STRIDE``, so no two sources share
an episode and all stay inside the action-free seed range."""


@dataclass(frozen=True)
class ActionFreeSource:
    """A further source of action-free demos of a task, beside the main ``action_free`` one.

    A *mixed* action-free set (e.g. half robot views, half robot-removed views, as the paper's
    robot / human / mixed source study) is the main source plus one of these. Stage I and
    Stage II read every ``action_free`` dataset of a task, whatever its folder.

    Attributes:
        num_episodes: episodes to keep (>= 0).
        demonstrator: its demonstrator (default: the expert).
        observation: its observation settings (default: those of the main action-free demos),
            e.g. ``remove_robot=True`` for an embodiment-free view.

    Examples:
        >>> src = ActionFreeSource(25, observation=ObservationConfig(obs=("state",)))
        >>> src.num_episodes, src.demonstrator
        (25, None)
        >>> ActionFreeSource(-1)
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: ActionFreeSource.num_episodes must be an integer >= 0, got -1.
    """

    num_episodes: int
    demonstrator: DemonstratorConfig | None = None
    observation: ObservationConfig | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.num_episodes, int) or self.num_episodes < 0:
            raise InputError(
                f"ActionFreeSource.num_episodes must be an integer >= 0, got {self.num_episodes!r}."
            )


def _extra_source_specs(
    task: str,
    sources: Sequence[ActionFreeSource],
    main: DemoSpec | None,
    visual: ObservationConfig,
    seed: int,
    max_episode_steps: int,
) -> dict[str, DemoSpec]:
    """``action_free_<i>`` -> the spec of source ``i`` (``i >= 2``), seeds checked disjoint."""
    # every source must start below the failed demos' seeds
    most = (SEED_OFFSETS["failed"] - SEED_OFFSETS["action_free"]) // SOURCE_SEED_STRIDE - 1
    if len(sources) > most:
        raise InputError(f"at most {most} extra action-free sources, got {len(sources)}.")
    specs = {}
    for i, src in enumerate(sources, start=2):
        if not isinstance(src, ActionFreeSource):
            raise InputTypeError(
                f"extra_action_free must hold ActionFreeSource items, got {type(src).__name__}."
            )
        if src.num_episodes == 0:
            continue
        specs[f"action_free_{i}"] = DemoSpec(
            task,
            "action_free",
            src.num_episodes,
            seed=seed + (i - 1) * SOURCE_SEED_STRIDE,
            observation=src.observation or visual,
            demonstrator=src.demonstrator,
            max_episode_steps=max_episode_steps,
        )
    for spec in [main, *specs.values()] if specs else []:
        if spec is not None and spec.max_attempts > SOURCE_SEED_STRIDE:
            raise InputError(
                f"{spec.task}: {spec.num_episodes} action-free episodes may draw "
                f"{spec.max_attempts} seeds, more than the {SOURCE_SEED_STRIDE} between two "
                "sources; use fewer episodes per source."
            )
    return specs


def generate_task_datasets(
    task: str,
    root: str | os.PathLike,
    counts: dict[str, int],
    *,
    observation: ObservationConfig | None = None,
    demonstrators: dict[str, DemonstratorConfig] | None = None,
    action_free_observation: ObservationConfig | None = None,
    extra_action_free: Sequence[ActionFreeSource] = (),
    seed: int = 0,
    max_episode_steps: int = 300,
    workers: int = 1,
    backend: str | None = None,
    overwrite: bool = False,
    resume: bool = False,
    progress: bool = True,
) -> dict[str, Path]:
    """Generates the robot, action-free and failed datasets of one task under ``root``.

    Args:
        task: Meta-World task.
        root: output root; datasets go to ``<root>/<task>/<kind>``.
        counts: episodes per kind, e.g. ``{"robot": 10, "action_free": 50, "failed": 10}``.

    Keyword Args:
        observation: observation settings of the robot demos (and of the others by default).
        demonstrators: demonstrator per kind (defaults: expert, expert, stopped).
        action_free_observation: observation settings of the action-free and failed demos
            (e.g. ``remove_robot=True`` for an embodiment-free view).
        extra_action_free: further action-free sources (a mixed set), written to
            ``<root>/<task>/action_free_2``, ``action_free_3``, ... on seeds disjoint from the
            main source's (:data:`SOURCE_SEED_STRIDE`).
        seed, max_episode_steps, workers, backend, overwrite, progress: as in
            :func:`generate_demo_dataset`.
        resume: keep the datasets that already exist with the same settings and generate the
            others (after an interruption); an existing dataset with other settings is an error.

    Returns:
        kind -> dataset path, for the kinds with a positive count (``action_free_<i>`` for
        the extra action-free sources).

    Raises:
        FileExistsError: a dataset to generate exists already (checked before generating
            anything) and neither ``overwrite`` nor ``resume`` is set, or, with ``resume``, it
            was generated with other settings.

    Examples:
        One robot demo and one failed demo of reach:

        >>> import shutil, tempfile
        >>> from pathlib import Path
        >>> from torchrl_core.data import DemoDataset
        >>> root = Path(tempfile.mkdtemp())
        >>> obs = ObservationConfig(obs=("state",))
        >>> paths = generate_task_datasets("reach", root, {"robot": 1, "failed": 1},
        ...                                observation=obs, max_episode_steps=100, progress=False)
        >>> {kind: path.relative_to(root).as_posix() for kind, path in paths.items()}
        {'robot': 'reach-v3/robot', 'failed': 'reach-v3/failed'}
        >>> robot, failed = DemoDataset(paths["robot"]), DemoDataset(paths["failed"])
        >>> "action" in robot.data.keys(), "action" in failed.data.keys()
        (True, False)
        >>> bool(robot.data["next", "success"].any()), bool(failed.data["next", "success"].any())
        (True, False)

        Running it again keeps complete datasets with ``resume=True`` (nothing is generated):

        >>> generate_task_datasets("reach", root, {"robot": 1, "failed": 1}, observation=obs,
        ...                        max_episode_steps=100, progress=False, resume=True) == paths
        True
        >>> shutil.rmtree(root)
    """
    check_generation_backend(backend, workers)  # before anything is generated
    observation = observation or ObservationConfig()
    visual = action_free_observation or observation
    demonstrators = demonstrators or {}
    specs = {
        kind: DemoSpec(
            task,
            kind,
            n,
            seed=seed,
            observation=observation if kind == "robot" else visual,
            demonstrator=demonstrators.get(kind),
            max_episode_steps=max_episode_steps,
        )
        for kind, n in counts.items()
        if n > 0
    }
    # keyed by folder name: the extra sources are action-free datasets in folders of their own
    specs |= _extra_source_specs(
        task, extra_action_free, specs.get("action_free"), visual, seed, max_episode_steps
    )
    paths = {kind: default_dataset_path(root, task, kind) for kind in specs}
    todo = dict(specs)
    if resume:
        # Keep what an earlier (possibly interrupted) run completed with the same settings.
        for kind, spec in specs.items():
            if paths[kind].exists() and not overwrite:
                _check_same_settings(spec, paths[kind])
                todo.pop(kind)
                torchrl_logger.info(f"{paths[kind]} is complete with these settings: kept")
    clash = [str(paths[k]) for k in todo if paths[k].exists()]
    if clash and not overwrite:
        # Refuse before generating anything, rather than after minutes of work.
        raise OutputExistsError(
            f"{', '.join(clash)} already exist(s); pass overwrite=True (CLI: --overwrite), or "
            "resume=True (CLI: --resume) to keep complete datasets generated with the same settings."
        )
    for kind, spec in todo.items():
        generate_demo_dataset(
            spec,
            paths[kind],
            workers=workers,
            backend=backend,
            overwrite=overwrite,
            progress=progress,
        )
    return paths
