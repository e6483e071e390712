"""The study runner: tasks x methods x seeds x settings, from demos to a success table.

A study is a JSON config (:class:`StudyConfig`; shipped ones in ``torchrl_core/configs``). Every
cell (setting, method, task, seed) trains one Stage-III policy and evaluates its final EMA
checkpoint on ``final_episodes`` evaluation episodes; the periodic evaluations during training
give the DP3/MP1 protocol. What cells share is built once and reused:

* demos, per demo settings: ``OUT/demos/<key>/<task>/<kind>``;
* the Stage-I encoder, per (demo settings, Stage-I settings, seed), trained on the action-free
  and failed demos of all the study's tasks: ``OUT/encoders/<key>/seed<k>/encoder``;
* the Stage-II prototype bank, per (encoder, Stage-II settings): ``OUT/prototypes/<key>/``.

Everything is resumable: a finished cell has ``result.json`` (written atomically, last) and is
skipped on a rerun; an interrupted cell resumes from its checkpoint; finished demos, encoders
and banks are kept. Methods are ``<backbone>`` or ``<backbone>+<goal>`` (``dp3``, ``mp1+core``,
``dp3+text``, ``mp1+no_z_t``...; goals in :data:`~torchrl_core.pipeline.GOAL_METHODS`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from torchrl import torchrl_logger
from tqdm.auto import tqdm

from torchrl_core._validation import check_int
from torchrl_core.data import (
    ActionFreeSource,
    DemonstratorConfig,
    ObservationConfig,
    build_outcome_frames,
    check_generation_backend,
    generate_task_datasets,
)
from torchrl_core.data.demonstrators import DEMONSTRATORS
from torchrl_core.envs import TABLE_CROP_BOX, WORKSPACE_CROP_BOX
from torchrl_core.errors import (
    InputError,
    InputFileNotFoundError,
    MissingDependencyError,
    RunError,
)
from torchrl_core.modules import load_outcome_encoder, save_outcome_encoder
from torchrl_core.persistence import (
    ARTIFACT_CONFIG,
    IntegrityError,
    atomic_write_text,
    check_format,
    verify_json_checksum,
    with_json_checksum,
)
from torchrl_core.pipeline._device import check_device_name, resolve_device
from torchrl_core.pipeline._run_dir import CHECKPOINT
from torchrl_core.pipeline.config_files import apply_overrides, parse_config_text
from torchrl_core.pipeline.evaluation import _import_av, check_eval_backend
from torchrl_core.pipeline.goal_prototypes import build_prototype_bank
from torchrl_core.pipeline.outcome_training import (
    OutcomeTrainingConfig,
    find_stage1_datasets,
    train_outcome_encoder,
)
from torchrl_core.pipeline.policy_training import PolicyTrainingConfig, load_policy, train_policy
from torchrl_core.pipeline.results import (
    CellResult,
    faults_section,
    report_header,
    summarise,
    sweep_section,
    videos_section,
    write_report,
)
from torchrl_core.policies.config import (
    BACKBONE_NAMES,
    BACKBONES,
    GOAL_METHODS,
    OBSERVATIONS,
    PolicyConfig,
)
from torchrl_core.tasks import TASK_GROUPS, resolve_task_name

__all__ = [
    "SHIPPED_STUDIES",
    "StudyCell",
    "StudyConfig",
    "StudySetting",
    "load_study_config",
    "parse_method",
    "run_study",
]

#: the shipped study configs (``torchrl_core/configs/<name>.toml``).
SHIPPED_STUDIES = (
    "quickstart",
    "cpu",
    "paper",
    "ablation_losses",
    "ablation_prototypes",
    "ablation_num_demos",
    "ablation_encoder",
    "ablation_source",
    "ablation_source_point_cloud",
    "point_cloud_hard",
    "headline_state",
    "headline_ablations",
    "headline_num_demos",
    "headline_point_cloud",
    "table1_cpu",
)

_DEMO_DEFAULTS: dict[str, Any] = {
    "robot": 10,
    "action_free": 50,
    "failed": 10,
    "action_free_demonstrator": "expert",
    "action_free_remove_robot": False,
    "max_episode_steps": 300,
}
# Demo keys without a default value: part of a setting (hence of fingerprints and demo folder
# names) only where given, so adding one leaves the studies measured before it untouched.
# ``crop``: the point-cloud crop box by name (required of point-cloud studies); ``goal_visible``:
# the goal in the observation (the goal marker drawn in clouds, the goal position in ``state``).
_DEMO_OPTIONAL = ("action_free_extra", "crop", "goal_visible")
#: the crop boxes a study may name (``demos.crop``)
STUDY_CROPS = ("workspace", "table")
_EXTRA_SOURCE_KEYS = {"count", "demonstrator", "remove_robot"}
_STAGE2_DEFAULTS: dict[str, Any] = {"method": "topk", "num_clusters": 8, "top_k": 3}
#: the observations a study may name (``obs``)
STUDY_OBSERVATIONS = ("state", "point_cloud", "pixels")
#: the render size of a study's image demos: DP3's Meta-World images (84x84), cropped to 76x76
#: by the image policies (:data:`~torchrl_core.policies.POLICY_PRESETS`)
PIXEL_IMAGE_SIZE = 84
#: Stage I of each observation (``stage1`` entries replace these)
_STAGE1_BASE: dict[str, dict[str, Any]] = {
    "state": {"preset": "state", "obs_key": "state"},
    "point_cloud": {"preset": "cpu", "obs_key": "point_cloud", "num_points": 128},
    "pixels": {"preset": "image", "obs_key": "pixels"},
}


def _check_extra_sources(value: Any, where: str) -> None:
    """``action_free_extra``: a list of ``{"count", "demonstrator", "remove_robot"}``."""

    accepted = (
        f"a list of {{'count': int >= 0, 'demonstrator': one of {list(DEMONSTRATORS)}, "
        "'remove_robot': bool}"
    )
    if not isinstance(value, list):
        raise InputError(f"{where}: action_free_extra must be {accepted}, got {value!r}.")
    for src in value:
        bad = not isinstance(src, dict) or set(src) - _EXTRA_SOURCE_KEYS or "count" not in src
        if not bad:
            count = src["count"]
            bad = not isinstance(count, int) or isinstance(count, bool) or count < 0
            bad |= src.get("demonstrator", "expert") not in DEMONSTRATORS
            bad |= not isinstance(src.get("remove_robot", False), bool)
        if bad:
            raise InputError(f"{where}: action_free_extra must be {accepted}, got entry {src!r}.")


def parse_method(method: str) -> tuple[str, str]:
    """``"mp1+core"`` -> ``("mp1", "core")``; ``"dp3"`` -> ``("dp3", "none")``.

    Examples:
        >>> parse_method("mp1+core"), parse_method("dp3")
        (('mp1', 'core'), ('dp3', 'none'))
    """
    backbone, _, goal = method.partition("+")
    goal = goal or "none"
    if backbone not in BACKBONE_NAMES or goal not in GOAL_METHODS:
        raise InputError(
            f"unknown method {method!r}: expected <backbone>[+<goal>] with backbone in "
            f"{list(BACKBONE_NAMES)} and goal in {list(GOAL_METHODS)} (e.g. 'dp3+core')."
        )
    return backbone, goal


@dataclass
class StudySetting:
    """A named variation of the study's settings (an ablation row).

    Attributes:
        name: the setting's name (a folder name).
        demos: overrides of :attr:`StudyConfig.demos`.
        stage1: overrides of :attr:`StudyConfig.stage1`; ``{"untrained": true}`` uses a frozen
            randomly initialised encoder (the "generic encoder" ablation).
        stage2: overrides of :attr:`StudyConfig.stage2`.
        stage3: overrides of :attr:`StudyConfig.stage3`.
        label: how the setting is named in the report (default: ``name``).
        methods: run only these of the study's methods in this setting (default: all).

    Examples:
        The "w/o L_ttg" row of a loss ablation, for the CORE method only:

        >>> row = StudySetting(name="no_ttg", stage1={"lambda_ttg": 0.0}, label="w/o L_ttg",
        ...                    methods=["mp1+core"])
        >>> cfg = StudyConfig(name="ablation", tasks=["drawer-open"], methods=["mp1", "mp1+core"],
        ...                   settings=[StudySetting(), row])
        >>> [(s.name, s.methods) for s in cfg.settings]
        [('default', None), ('no_ttg', ['mp1+core'])]

        Settings in a JSON config are dicts, turned into settings by :class:`StudyConfig`:

        >>> StudyConfig(name="ablation", tasks=["drawer-open"], methods=["mp1"],
        ...             settings=[{"name": "few_demos", "demos": {"robot": 3}}]).settings[0]
        StudySetting(name='few_demos', demos={'robot': 3}, stage1={}, stage2={}, stage3={}, label=None, methods=None)
    """

    name: str = "default"
    demos: dict[str, Any] = field(default_factory=dict)
    stage1: dict[str, Any] = field(default_factory=dict)
    stage2: dict[str, Any] = field(default_factory=dict)
    stage3: dict[str, Any] = field(default_factory=dict)
    label: str | None = None
    methods: list[str] | None = None


@dataclass
class StudyConfig:
    """A study: tasks x methods x seeds x settings.

    Attributes:
        name: the study's name.
        description: what it reproduces and at which scale.
        tasks: Meta-World tasks or groups (``easy``, ``medium``, ``hard``, ``very_hard``).
        methods: ``<backbone>[+<goal>]`` (see :func:`parse_method`).
        seeds: training seeds (Stage I and III).
        obs: ``"state"``, ``"point_cloud"`` or ``"pixels"`` (demos, encoder and policy) of the
            methods whose backbone reads it; the others read their own (the image backbone
            ``dp`` reads ``"pixels"``: the paper's image baselines keep their observation), see
            :meth:`method_obs`.
        num_points: points per stored cloud (point_cloud).
        demos: demo counts and sources (``robot``, ``action_free``, ``failed``,
            ``action_free_demonstrator``, ``action_free_remove_robot``, ``max_episode_steps``,
            and ``action_free_extra``: further action-free sources for a mixed set, a list of
            ``{"count", "demonstrator", "remove_robot"}``).
        stage1: :class:`~torchrl_core.pipeline.OutcomeTrainingConfig` fields.
        image_stage1: Stage-I fields of the image cells when the study's :attr:`obs` is not
            ``"pixels"`` (their encoder reads pixels, and takes none of ``stage1``'s sizes).
        stage2: prototype-bank settings (``method``, ``num_clusters``, ``top_k``).
        stage3: :class:`~torchrl_core.pipeline.policy_training.PolicyTrainingConfig` fields, with
            the architecture under ``"policy"`` (:class:`~torchrl_core.pipeline.PolicyConfig`).
        final_episodes: episodes of the final-checkpoint evaluation, per task.
        final_envs: envs stepped together in the final evaluation.
        final_backend: where the final evaluation's envs run, ``"serial"`` (this process),
            ``"processes"`` (TorchRL ``ParallelEnv``: one process per env) or ``"ray"``
            (``final_workers`` Ray actors); the results do not depend on it, so it is not part
            of a cell's fingerprint (:mod:`~torchrl_core.pipeline.evaluation`).
        final_workers: worker processes of the final evaluation (``"ray"``: actors).
        final_videos: rollout videos per cell and task: the first ``final_videos`` episodes of
            the final evaluation (replays of the evaluated episodes, so the results do not
            depend on it), as ``cells/<cell>/final_evaluation/videos/<task>_<episode>.mp4``,
            linked from the report; ``0``: none. Like ``final_backend``, not part of a cell's
            fingerprint nor of a study's identity. Needs PyAV (the ``video`` extra): without
            it the study runs and records none (logged).
        demo_backend: where the demos are generated, ``"processes"`` (2 spawned processes, the
            default), ``"serial"`` (this process) or ``"ray"`` (2 Ray actors); the demos do not
            depend on it, so, like ``final_backend``, it is not part of a study's identity
            (:mod:`~torchrl_core.data.generation`).
        multi_task: one policy over all tasks per (method, seed) instead of one per task.
        cell_tasks: single-task studies only: run the cells of these of :attr:`tasks` only
            (default: all). Stage I and II still read the demos of every task of :attr:`tasks`,
            so a study of a few tasks (Figure 5 on two of the headline's ten) trains the same
            encoders as the study it reuses cells from, rather than encoders that saw only its
            few tasks.
        task_identity: whether every policy, the backbone alone included, reads the one-hot of
            its task (:attr:`~torchrl_core.pipeline.PolicyConfig.task_identity`). Defaults to
            ``multi_task``: in a multi-task study it is what keeps a goal method from winning
            only by telling the tasks apart. ``false`` in a multi-task study reproduces the
            studies measured before it (``cpu``, the ablations); single-task studies need none.
        paired_statistics: the study reports paired intervals over task x seed (and is sized
            for them): it must have at least 2 seeds.
        settings: the ablation rows (default: one ``default`` setting).
        paper_reference: the paper's reported numbers ``{method: {group_or_task: percent}}``.
        device: where Stage I and Stage III train and the policies are evaluated (``"cpu"``,
            ``"cuda"``, ``"cuda:N"``, ``"mps"``; the Meta-World envs always step on the CPU).
            Checked when a run starts, so a ``"cuda"`` config still loads on a CPU-only
            machine; a study may resume on another device (CLI: ``--device``).

    Raises:
        ValueError: no task, method or seed; an unknown task, method or ``obs``; a setting that
            lists methods the study lacks; duplicate setting names; an unknown demo setting.

    Examples:
        Task groups expand to their tasks and task names are resolved:

        >>> cfg = StudyConfig(name="small", tasks=["hard", "drawer-open"], methods=["dp3", "dp3+core"],
        ...                   seeds=[0, 1])
        >>> len(cfg.tasks), cfg.tasks[-1], [s.name for s in cfg.settings]
        (7, 'drawer-open-v3', ['default'])
        >>> StudyConfig(name="typo", tasks=["reach"], methods=["dp3+cor"])  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: unknown method 'dp3+cor': expected <backbone>[+<goal>] with backbone in [...] and goal in [...] (e.g. 'dp3+core').
    """

    name: str
    tasks: list[str]
    methods: list[str]
    description: str = ""
    seeds: list[int] = field(default_factory=lambda: [0])
    obs: str = "state"
    num_points: int = 512
    demos: dict[str, Any] = field(default_factory=dict)
    stage1: dict[str, Any] = field(default_factory=dict)
    image_stage1: dict[str, Any] = field(default_factory=dict)
    stage2: dict[str, Any] = field(default_factory=dict)
    stage3: dict[str, Any] = field(default_factory=dict)
    final_episodes: int = 100
    final_envs: int = 4
    final_backend: str = "serial"
    final_workers: int | None = None
    final_videos: int = 1
    demo_backend: str = "processes"
    multi_task: bool = False
    cell_tasks: list[str] | None = None
    task_identity: bool | None = None
    paired_statistics: bool = False
    settings: list[StudySetting] = field(default_factory=lambda: [StudySetting()])
    paper_reference: dict[str, dict[str, float]] | None = None
    device: str = "cpu"

    def __post_init__(self) -> None:
        self.device = check_device_name(self.device)
        check_eval_backend(self.final_backend, self.final_workers, self.final_envs)
        check_int(self.final_videos, "final_videos", minimum=0)
        check_generation_backend(self.demo_backend, 1)
        tasks: list[str] = []
        for name in self.tasks:
            group = TASK_GROUPS.get(str(name).lower().replace("-", "_"))
            tasks += list(group) if group else [resolve_task_name(name)]
        self.tasks = list(dict.fromkeys(tasks))
        if not self.tasks or not self.methods or not self.seeds:
            raise InputError("a study needs at least one task, one method and one seed.")
        for method in self.methods:
            parse_method(method)
        if self.obs not in STUDY_OBSERVATIONS:
            raise InputError(
                f"unknown obs {self.obs!r}; accepted values: {list(STUDY_OBSERVATIONS)}."
            )
        observations = {self.method_obs(m) for m in self.methods}
        self.settings = [
            s if isinstance(s, StudySetting) else StudySetting(**s) for s in self.settings
        ]
        for s in self.settings:
            extra = set(s.methods or []) - set(self.methods)
            if extra:
                raise InputError(
                    f"setting {s.name!r} lists methods {sorted(extra)} that are not in the "
                    f"study's methods {self.methods}."
                )
        names = [s.name for s in self.settings]
        if len(set(names)) != len(names):
            raise InputError(f"setting names must be unique, got {names}.")
        accepted = sorted([*_DEMO_DEFAULTS, *_DEMO_OPTIONAL])
        unknown = set(self.demos) - set(accepted)
        for s in self.settings:
            unknown |= set(s.demos) - set(accepted)
        if unknown:
            raise InputError(f"unknown demo setting(s) {sorted(unknown)}; accepted: {accepted}.")
        for where, demos in [("demos", self.demos)] + [
            (f"setting {s.name!r}", s.demos) for s in self.settings
        ]:
            if "action_free_extra" in demos:
                _check_extra_sources(demos["action_free_extra"], where)
            if "crop" in demos and demos["crop"] not in STUDY_CROPS:
                raise InputError(
                    f"{where}: unknown crop {demos['crop']!r}; accepted values: "
                    f"{list(STUDY_CROPS)} (WORKSPACE_CROP_BOX / TABLE_CROP_BOX)."
                )
            if "goal_visible" in demos and not isinstance(demos["goal_visible"], bool):
                raise InputError(f"{where}: goal_visible must be true or false.")
            if "crop" in demos and "point_cloud" not in observations:
                raise InputError(
                    f"{where}: crop is a point-cloud setting, and this study's obs is "
                    f"{self.obs!r} (goal_visible is what a state study sets: the goal position "
                    "in state)."
                )
        self._check_design()
        if "point_cloud" in observations and "crop" not in self.demos:
            # no silent default: the crop changed with the point-cloud gate (2026-12-18)
            raise InputError(
                "a point-cloud study must name its crop box in demos.crop: 'workspace' (objects "
                "and gripper; the library's default since the point-cloud gate) or 'table' (the "
                "whole table and the robot's base, the crop of the studies measured before it)."
            )

    def _check_design(self) -> None:
        """Refuses, before any cell runs, a design whose comparisons would not mean what they
        say (issue 20): mixed single- and multi-task cells, identity in a single-task study,
        a goal setting the observation cannot carry, paired intervals from one seed."""
        if self.task_identity is None:
            self.task_identity = self.multi_task
        if self.task_identity and not self.multi_task:
            raise InputError(
                "task_identity is a multi-task setting: a single-task policy sees one task "
                "(set multi_task: true, or drop task_identity)."
            )
        for s in self.settings:
            policy = dict(s.stage3.get("policy", {}))
            for key in ("task_identity", "multi_task"):
                if key in policy or key in s.stage3:
                    raise InputError(
                        f"setting {s.name!r} sets {key}: single- vs multi-task cells and the "
                        "task identity are the study's, the same for all its cells, so that "
                        "its rows compare like with like."
                    )
        for where, stage3 in [("stage3", self.stage3)] + [
            (f"setting {s.name!r} stage3", s.stage3) for s in self.settings
        ]:
            state_dim = stage3.get("policy", {}).get("state_dim")
            if state_dim is not None:
                raise InputError(
                    f"{where} sets policy.state_dim={state_dim}: the study derives it from "
                    "demos.goal_visible (18, or 21 with the goal position), so that the goal "
                    "setting and the observation agree."
                )
        self._check_cell_tasks()
        if self.paired_statistics and len(self.seeds) < 2:
            raise InputError(
                f"paired_statistics needs >= 2 seeds (the seed-to-seed variance is what its "
                f"intervals and power estimate read), got seeds {self.seeds}."
            )

    def _check_cell_tasks(self) -> None:
        if self.cell_tasks is None:
            return
        if self.multi_task:
            raise InputError(
                "cell_tasks is a single-task setting (the cells of some tasks only); a "
                "multi-task study's one cell trains on all its tasks: drop cell_tasks or set "
                "multi_task: false."
            )
        cell_tasks = [resolve_task_name(t) for t in self.cell_tasks]
        outside = [t for t in cell_tasks if t not in self.tasks]
        if not cell_tasks or outside or len(set(cell_tasks)) != len(cell_tasks):
            raise InputError(
                f"cell_tasks must be distinct tasks of the study's tasks {self.tasks}, got "
                f"{list(self.cell_tasks)}" + (f" ({outside} are not)." if outside else ".")
            )
        self.cell_tasks = [t for t in self.tasks if t in cell_tasks]  # the study's order

    @property
    def policy_tasks(self) -> list[str]:
        """The tasks whose cells run: :attr:`cell_tasks`, else :attr:`tasks`."""
        return list(self.cell_tasks or self.tasks)

    def method_obs(self, method: str) -> str:
        """The observation of ``method``'s cells: the study's :attr:`obs` where its backbone
        reads it, else the backbone's own (``"pixels"`` for ``dp``).

        Examples:
            >>> cfg = StudyConfig(name="t1", tasks=["reach"], methods=["dp3", "dp"],
            ...                   obs="point_cloud", demos={"crop": "workspace"})
            >>> cfg.method_obs("dp3+core"), cfg.method_obs("dp+core")
            ('point_cloud', 'pixels')
        """
        readable = BACKBONES[parse_method(method)[0]].observations
        return self.obs if self.obs in readable else readable[0]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def load_study_config(name_or_path: str | Path, overrides: Sequence[str] = ()) -> StudyConfig:
    """A shipped study (:data:`SHIPPED_STUDIES`) by name, or a TOML (or JSON) file, with
    ``KEY=VALUE`` overrides applied (:func:`~torchrl_core.pipeline.config_files.apply_overrides`).

    Examples:
        >>> cfg = load_study_config("quickstart", ["stage3.epochs=2", "seeds=[0, 1]"])
        >>> cfg.name, cfg.methods[:1], cfg.stage3["epochs"], cfg.seeds
        ('quickstart', ['dp3'], 2, [0, 1])
    """
    path = Path(name_or_path)
    if str(name_or_path) in SHIPPED_STUDIES:
        source = f"{name_or_path}.toml"
        text = resources.files("torchrl_core.configs").joinpath(source).read_text()
    elif path.is_file():
        try:
            source, text = str(path), path.read_text()
        except UnicodeDecodeError as err:
            raise InputError(f"bad config file {path}: not a text file ({err}).") from err
    else:
        raise InputFileNotFoundError(
            f"no study config {str(name_or_path)!r}: give a TOML (or JSON) file or one of "
            f"{list(SHIPPED_STUDIES)}."
        )
    data = parse_config_text(text, source)
    data = apply_overrides(data, overrides, [f.name for f in dataclasses.fields(StudyConfig)])
    try:
        return StudyConfig(**data)
    except TypeError as err:
        raise InputError(f"bad study config {name_or_path}: {err}") from err


def _key(*parts: Any) -> str:
    """A short, stable hash of JSON-able settings (folder names of shared artefacts)."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:10]


# A cell's result.json: its format, and a checksum of its content.
_RESULT_FORMAT, _RESULT_FORMAT_VERSION = "torchrl_core.study_cell_result", 1


def _read_cell_result(path: Path) -> dict[str, Any]:
    """A cell's ``result.json``, refused with the fix when unreadable or of another version."""
    fix = f"Delete {path} to run the cell again."
    try:
        record = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise IntegrityError(
            f"study result {str(path)!r} is not valid JSON ({err}). {fix}"
        ) from err
    if not isinstance(record, dict) or not {"cells", "seconds"} <= set(record):
        raise IntegrityError(f"study result {str(path)!r} lacks 'cells' / 'seconds'. {fix}")
    check_format(
        record,
        path,
        format=_RESULT_FORMAT,
        version=_RESULT_FORMAT_VERSION,
        what="study result",
        fix=fix,
    )
    verify_json_checksum(record, path, what="study result", fix=fix)
    return record


@dataclass
class StudyCell:
    """One (setting, method, task(s), seed) of a study.

    Attributes:
        setting: the study setting (ablation row) it runs in.
        method: ``<backbone>[+<goal>]``.
        tasks: its task (one), or all the study's tasks for a multi-task study.
        seed: the training seed.

    Examples:
        >>> cell = StudyCell(StudySetting(), "mp1+core", ["drawer-open-v3"], seed=0)
        >>> cell.folder, cell.report_method(n_settings=2)
        ('default/mp1+core/drawer-open-v3/seed0', 'mp1+core')
        >>> row = StudySetting(name="no_ttg", label="w/o L_ttg")
        >>> cell = StudyCell(row, "mp1+core", ["drawer-open-v3", "reach-v3"], seed=1)
        >>> cell.folder, cell.report_method(n_settings=2)
        ('no_ttg/mp1+core/multitask/seed1', 'mp1+core [w/o L_ttg]')
    """

    setting: StudySetting
    method: str
    tasks: list[str]
    seed: int

    @property
    def folder(self) -> str:
        """Where the cell's run lives under the study's ``cells/`` folder."""
        where = self.tasks[0] if len(self.tasks) == 1 else "multitask"
        return f"{self.setting.name}/{self.method}/{where}/seed{self.seed}"

    def report_method(self, n_settings: int) -> str:
        """The method's name in tables: ``"mp1+core [w/o L_ttg]"`` for a non-default setting."""
        plain = n_settings == 1 or (self.setting.name == "default" and not self.setting.label)
        return (
            self.method if plain else f"{self.method} [{self.setting.label or self.setting.name}]"
        )


def study_cells(cfg: StudyConfig) -> list[StudyCell]:
    """The cells of a study, in run order (settings, seeds, task sets, methods)."""
    task_sets = [cfg.tasks] if cfg.multi_task else [[t] for t in cfg.policy_tasks]
    return [
        StudyCell(setting, method, tasks, seed)
        for setting in cfg.settings
        for seed in cfg.seeds
        for tasks in task_sets
        for method in cfg.methods
        if setting.methods is None or method in setting.methods
    ]


class _Runner:
    """Builds (or finds) the shared artefacts and runs cells."""

    def __init__(self, cfg: StudyConfig, out: Path, progress: bool) -> None:
        self.cfg, self.out, self.progress = cfg, out, progress
        self.timings: dict[str, float] = {}

    # --------------------------------------------------------------- demos
    def demo_settings(self, setting: StudySetting) -> dict[str, Any]:
        return {**_DEMO_DEFAULTS, **self.cfg.demos, **setting.demos}

    def view_settings(self, setting: StudySetting, obs: str | None = None) -> dict[str, Any]:
        """The :class:`~torchrl_core.data.ObservationConfig` fields a setting's demos of
        observation ``obs`` (default: the study's) render with."""

        d = self.demo_settings(setting)
        obs = obs or self.cfg.obs
        visible = bool(d.get("goal_visible", False))
        if obs == "pixels":
            return {"image_size": PIXEL_IMAGE_SIZE, "goal_marker": visible}
        view: dict[str, Any] = {"num_points": self.cfg.num_points}
        if obs == "point_cloud":
            crop = d.get("crop", "workspace")
            view["crop_box"] = WORKSPACE_CROP_BOX if crop == "workspace" else TABLE_CROP_BOX
            view["goal_marker"] = visible
        else:
            view["include_goal"] = visible
        return view

    def state_dim(self, setting: StudySetting) -> int:
        """The length of ``state`` in a setting's demos (21 with the goal position)."""
        return 21 if self.view_settings(setting).get("include_goal") else 18

    def demos(self, setting: StudySetting, observation: str | None = None) -> tuple[Path, float]:
        d = self.demo_settings(setting)
        observation = observation or self.cfg.obs
        # the policy's observation keys, and the state, which every study's demos keep
        obs = tuple(dict.fromkeys((*OBSERVATIONS[observation], "state")))
        size = PIXEL_IMAGE_SIZE if observation == "pixels" else self.cfg.num_points
        root = self.out / "demos" / _key(d, obs, size)
        start = time.perf_counter()
        view = self.view_settings(setting, observation)
        observation = ObservationConfig(obs=obs, **view)
        visual = ObservationConfig(obs=obs, **view, remove_robot=d["action_free_remove_robot"])
        counts = {k: int(d[k]) for k in ("robot", "action_free", "failed")}
        extra = [
            ActionFreeSource(
                src["count"],
                demonstrator=DemonstratorConfig(kind=src.get("demonstrator", "expert")),
                observation=ObservationConfig(
                    obs=obs, **view, remove_robot=src.get("remove_robot", False)
                ),
            )
            for src in d.get("action_free_extra", [])
        ]
        for task in self.cfg.tasks:
            generate_task_datasets(
                task,
                root,
                counts,
                observation=observation,
                action_free_observation=visual,
                extra_action_free=extra,
                demonstrators={
                    "action_free": DemonstratorConfig(kind=d["action_free_demonstrator"])
                },
                max_episode_steps=int(d["max_episode_steps"]),
                workers=1 if self.cfg.demo_backend == "serial" else 2,
                backend=self.cfg.demo_backend,
                resume=True,
                progress=self.progress,
            )
        return root, time.perf_counter() - start

    # --------------------------------------------------------------- Stage I
    def stage1_settings(
        self, setting: StudySetting, seed: int, obs: str | None = None, objective: str = "core"
    ) -> dict[str, Any]:
        """Stage I's settings for the encoder of observation ``obs`` (default: the study's);
        the study's ``stage1`` entries apply to the study's own observation only (an image
        encoder does not take a point-cloud encoder's sizes: it takes ``image_stage1``'s).
        ``objective="vip"`` (the ``vip`` goal method) trains it with VIP's objective instead
        of CORE's."""
        obs = obs or self.cfg.obs
        vip = {"objective": "vip"} if objective == "vip" else {}  # absent: fingerprints hold
        if obs != self.cfg.obs:
            return {**_STAGE1_BASE[obs], **self.cfg.image_stage1, **vip, "seed": seed}
        return {**_STAGE1_BASE[obs], **self.cfg.stage1, **setting.stage1, **vip, "seed": seed}

    def encoder(
        self,
        setting: StudySetting,
        seed: int,
        demos: Path,
        obs: str | None = None,
        objective: str = "core",
    ) -> tuple[Path, float]:
        s1 = self.stage1_settings(setting, seed, obs, objective)
        folder = self.out / "encoders" / _key(demos.name, s1) / f"seed{seed}"
        path = folder / "encoder"
        if (path / ARTIFACT_CONFIG).is_file():
            self._check_encoder_tasks(path)
            return path, 0.0
        start = time.perf_counter()
        s1 = dict(s1)
        if s1.pop("untrained", False):
            self._untrained_encoder(s1, demos, path, self.state_dim(setting))
        else:
            cfg = OutcomeTrainingConfig(
                data=[str(demos)],
                out=str(folder),
                tasks=self.cfg.tasks,
                **({"device": self.cfg.device} | s1),
            )
            train_outcome_encoder(
                cfg,
                resume=(folder / CHECKPOINT / ARTIFACT_CONFIG).is_file(),
                overwrite=True,
                progress=self.progress,
            )
        return path, time.perf_counter() - start

    def _check_encoder_tasks(self, path: Path) -> None:
        """Refuses a finished encoder trained on other tasks than this study's Stage I would be.

        An encoder's folder is keyed by its demo and Stage-I settings, not by the task list,
        so a study sharing the folder with another task list (``--set tasks=[...]``, or a
        one-task ablation beside a ten-task study) would otherwise read it."""
        record = json.loads((path / ARTIFACT_CONFIG).read_text(encoding="utf-8"))
        extra = record.get("extra") if isinstance(record.get("extra"), dict) else {}
        trained = (extra.get("stage1") or {}).get("tasks")
        if trained is None:  # an encoder that does not say: nothing to compare
            return
        wanted = sorted(resolve_task_name(t) for t in self.cfg.tasks)
        if sorted(resolve_task_name(t) for t in trained) != wanted:
            raise InputError(
                f"the Stage-I encoder at {path} was trained on the tasks {sorted(trained)}, but "
                f"study {self.cfg.name!r} trains its Stage I on {wanted}; run this study in "
                "another folder (--out)."
            )

    def _untrained_encoder(
        self, s1: dict[str, Any], demos: Path, path: Path, state_dim: int
    ) -> None:
        """A frozen, randomly initialised encoder of the same architecture (Figure 6)."""

        cfg = OutcomeTrainingConfig(
            data=[str(demos)], out=str(path.parent), tasks=self.cfg.tasks, **s1
        )
        in_dim = state_dim if cfg.obs_key == "state" else 3
        enc_cfg = cfg.encoder_config(in_dim=in_dim)
        torch.manual_seed(cfg.seed)
        encoder = enc_cfg.build_encoder()
        if encoder.input_normalizer is not None:
            # the same input scaling as the trained encoder's: only the weights differ

            frames = build_outcome_frames(
                find_stage1_datasets(cfg),
                cfg.obs_key,
                window=cfg.window,
                num_points=cfg.num_points,
            )
            encoder.fit_input_normalizer(frames.get(cfg.obs_key), repr(cfg.obs_key))
        save_outcome_encoder(
            path, encoder, enc_cfg, extra={"stage1": asdict(cfg), "untrained": True}
        )

    # --------------------------------------------------------------- Stage II
    def prototypes(self, setting: StudySetting, encoder: Path, demos: Path) -> tuple[Path, float]:
        s2 = {**_STAGE2_DEFAULTS, **self.cfg.stage2, **setting.stage2}
        path = self.out / "prototypes" / _key(str(encoder), s2)
        if (path / ARTIFACT_CONFIG).is_file():
            return path, 0.0
        start = time.perf_counter()
        model, _, extra = load_outcome_encoder(encoder)
        model.eval().requires_grad_(False)
        stage1 = extra.get("stage1") or {}
        bank = build_prototype_bank(
            model,
            demos,
            obs_key=stage1.get("obs_key", "state"),
            num_points=stage1.get("num_points"),
            tasks=self.cfg.tasks,
            encoder_path=encoder,
            seed=int(stage1.get("seed", 0)),
            **s2,
        )
        bank.save(path, overwrite=True)
        return path, time.perf_counter() - start

    # --------------------------------------------------------------- Stage III + evaluation
    def cell_settings(self, cell: StudyCell) -> dict[str, Any]:
        """Everything that determines a cell's result (the device aside), resolved."""
        _, goal = parse_method(cell.method)
        needs = PolicyConfig(goal=goal)
        obs = self.cfg.method_obs(cell.method)
        s3 = {**self.cfg.stage3, **cell.setting.stage3}
        settings: dict[str, Any] = {
            "method": cell.method,
            "tasks": cell.tasks,
            "seed": cell.seed,
            "obs": obs,
            "num_points": self.cfg.num_points,
            "demos": self.demo_settings(cell.setting),
            "stage3": s3,
            "final": [self.cfg.final_episodes, self.cfg.final_envs],
        }
        if self.cfg.task_identity:  # absent when off: the fingerprints of earlier studies hold
            settings["task_identity"] = True
        if obs == "pixels":  # absent for the other observations: their fingerprints hold
            settings["image_size"] = PIXEL_IMAGE_SIZE
        if needs.needs_z_t or needs.goal_source == "prototype":
            settings["stage1"] = self.stage1_settings(
                cell.setting, cell.seed, obs, needs.stage1_objective
            )
        if needs.goal_source == "prototype":
            settings["stage2"] = {**_STAGE2_DEFAULTS, **self.cfg.stage2, **cell.setting.stage2}
        return settings

    def cell_fingerprint(self, cell: StudyCell) -> str:
        """A hash of :meth:`cell_settings`: studies sharing an output folder share a cell only
        when it is the same experiment."""
        return _key(self.cell_settings(cell))

    def _finished_cell(
        self, cell: StudyCell, result_file: Path, fingerprint: str
    ) -> list[CellResult]:
        record = _read_cell_result(result_file)
        if record.get("fingerprint") != fingerprint:
            raise InputError(
                f"{result_file} holds a result made with other settings than study "
                f"{self.cfg.name!r} asks for in cell {cell.folder}; run this study in another "
                "folder (--out)."
            )
        trained = record.get("stage1_tasks")  # absent in cells written before 2026-12-24
        if trained is not None and sorted(trained) != sorted(self.cfg.tasks):
            raise InputError(
                f"{result_file} was made with a Stage-I encoder trained on the tasks "
                f"{sorted(trained)}, but study {self.cfg.name!r} trains its Stage I on "
                f"{sorted(self.cfg.tasks)}; run this study in another folder (--out)."
            )
        method = cell.report_method(len(self.cfg.settings))
        return [
            dataclasses.replace(CellResult.from_dict(r), method=method) for r in record["cells"]
        ]

    def shared_artefacts(
        self, cell: StudyCell
    ) -> tuple[Path, Path | None, Path | None, dict[str, float]]:
        """The demos, encoder and prototype bank ``cell`` reads (built when missing), and the
        seconds each took."""
        timings: dict[str, float] = {}
        _, goal = parse_method(cell.method)
        obs = self.cfg.method_obs(cell.method)
        demos, timings["demos"] = self.demos(cell.setting, obs)
        encoder = prototypes = None
        needs = PolicyConfig(goal=goal)
        if needs.needs_z_t or needs.goal_source == "prototype":
            encoder, timings["stage1"] = self.encoder(
                cell.setting, cell.seed, demos, obs, needs.stage1_objective
            )
            if needs.goal_source == "prototype":
                prototypes, timings["stage2"] = self.prototypes(cell.setting, encoder, demos)
        return demos, encoder, prototypes, timings

    def policy_config(self, cell: StudyCell) -> PolicyConfig:
        """The cell's policy architecture (``goal_dim`` is set from the encoder when it runs):
        the study's observation, the goal setting's state size, and the task one-hot for every
        method of a study with ``task_identity``."""
        backbone, goal = parse_method(cell.method)
        s3 = {**self.cfg.stage3, **cell.setting.stage3}
        policy_kw = {"obs": self.cfg.method_obs(cell.method), **s3.get("policy", {})}
        # 512 points: what passed the point-cloud gate (docs/results/point_cloud_gate)
        policy_kw.setdefault("num_points", 512)
        policy_kw.setdefault("state_dim", self.state_dim(cell.setting))
        policy_kw["task_identity"] = bool(self.cfg.task_identity)
        return PolicyConfig(backbone=backbone, goal=goal, **policy_kw)

    def run_cell(self, cell: StudyCell) -> list[CellResult]:
        """Trains the cell's policy (or reads its finished result), evaluates it on the final
        episodes of each of its tasks, and writes the cell's ``result.json``."""
        folder = self.out / "cells" / cell.folder
        result_file = folder / "result.json"
        fingerprint = self.cell_fingerprint(cell)
        if result_file.is_file():
            return self._finished_cell(cell, result_file, fingerprint)
        demos, encoder, prototypes, timings = self.shared_artefacts(cell)
        train_cfg = self._training_config(cell, folder / "run", demos, encoder, prototypes)
        start = time.perf_counter()
        trained = train_policy(
            train_cfg,
            resume=(folder / "run" / CHECKPOINT / ARTIFACT_CONFIG).is_file(),
            overwrite=True,
            progress=self.progress,
        )
        timings["stage3"] = time.perf_counter() - start
        start = time.perf_counter()
        cells, eval_faults = self._final_evaluation(cell, train_cfg, trained)
        timings["evaluation"] = time.perf_counter() - start
        record = {
            "format": _RESULT_FORMAT,
            "format_version": _RESULT_FORMAT_VERSION,
            "cell": {
                "setting": cell.setting.name,
                "method": cell.method,
                "tasks": cell.tasks,
                "seed": cell.seed,
            },
            "cells": [c.to_dict() for c in cells],
            "fingerprint": fingerprint,
            # what the fingerprint leaves out: the tasks the cell's encoder was trained on
            **({"stage1_tasks": list(self.cfg.tasks)} if encoder is not None else {}),
            "seconds": {k: round(v, 1) for k, v in timings.items()},
            "train_iterations_per_second": round(trained.iterations_per_second, 2),
            **({"evaluation_faults": eval_faults} if eval_faults else {}),
        }
        atomic_write_text(result_file, json.dumps(with_json_checksum(record), indent=2))
        return cells

    def _training_config(
        self,
        cell: StudyCell,
        run_dir: Path,
        demos: Path,
        encoder: Path | None,
        prototypes: Path | None,
    ) -> PolicyTrainingConfig:
        """The cell's Stage-III run: the study's and its setting's ``stage3`` entries."""
        s3 = {**self.cfg.stage3, **cell.setting.stage3}
        s3.pop("policy", None)
        pcfg = self.policy_config(cell)
        if encoder is not None:
            pcfg.goal_dim = load_outcome_encoder(encoder)[1].embed_dim
        return PolicyTrainingConfig(
            data=[str(demos)],
            out=str(run_dir),
            tasks=cell.tasks,
            policy=pcfg,
            encoder=None if encoder is None else str(encoder),
            prototypes=None if prototypes is None else str(prototypes),
            seed=cell.seed,
            **({"device": self.cfg.device} | s3),
        )

    def _final_evaluation(
        self, cell: StudyCell, train_cfg: PolicyTrainingConfig, trained: Any
    ) -> tuple[list[CellResult], dict[str, Any]]:
        """The final checkpoint on the final episodes of each task, with the periodic
        evaluations of training; and the env faults met, by task."""
        bundle = load_policy(trained.policy_path, map_location=resolve_device(train_cfg.device))
        cells, eval_faults = [], {}
        videos = min(self.cfg.final_videos, self.cfg.final_episodes)
        if videos:
            try:
                _import_av()
            except MissingDependencyError as err:
                torchrl_logger.warning(f"study {self.cfg.name}: no rollout videos: {err}")
                videos = 0
        for task in bundle.tasks:
            final = bundle.evaluate(
                task,
                self.cfg.final_episodes,
                num_envs=self.cfg.final_envs,
                max_steps=train_cfg.eval_max_steps,
                noise_seed=cell.seed,
                backend=self.cfg.final_backend,
                workers=self.cfg.final_workers,
                record_video=videos,
                video_dir=_cell_video_dir(self.out, cell) if videos else None,
            )
            if final.faults:  # env faults met (and retried or recorded) in the evaluation
                eval_faults[task] = {"faults": final.faults, "errors": final.errors}
            evaluations = [{"step": e["step"], **e["tasks"][task]} for e in trained.evaluations]
            cells.append(
                CellResult(
                    task=task,
                    method=cell.report_method(len(self.cfg.settings)),
                    seed=cell.seed,
                    evaluations=evaluations,
                    final={"successes": final.successes, "episodes": final.episodes},
                )
            )
        return cells, eval_faults


def run_study(
    cfg: StudyConfig,
    out: str | Path,
    *,
    progress: bool = True,
    max_cells: int | None = None,
    only_methods: list[str] | None = None,
    only_settings: list[str] | None = None,
    executor: Any | None = None,
    finished_only: bool = False,
) -> dict[str, Any]:
    """Runs (or resumes) every cell of ``cfg`` under ``out`` and writes the report.

    Args:
        cfg: the study.
        out: its folder (``config.json``, ``demos/``, ``encoders/``, ``prototypes/``,
            ``cells/``, ``report/``). Several studies may share one folder: an ablation run
            into the main study's folder reuses its demos, encoders, prototypes and the cells
            that are the same experiment (same resolved settings, checked by a fingerprint
            stored with each result); its config and report go to ``studies/<name>.json`` and
            ``report-<name>/``. A cell of the same folder name made with other settings is
            an error, never silently reused.
        progress: show progress bars (cells, with an ETA, and each stage).
        max_cells: stop after this many cells (the finished ones count); ``None``: all.
        only_methods: run only the cells of these methods (the report covers the cells run or
            already finished among them); the config, hence resuming, is unaffected.
        only_settings: likewise, only the cells of these settings (e.g. an ablation's
            ``untrained`` row, or one setting run beside another process on the others).
        finished_only: run nothing: the report covers the cells already finished (e.g. while
            other processes or cluster jobs still run the rest).
        executor: ``None`` (default): the cells run one after the other in this process.
            Otherwise an object with ``submit(fn, *args)`` returning a job with ``result()``
            (a :mod:`concurrent.futures` executor, a submitit executor for Slurm:
            :func:`~torchrl_core.pipeline.study_executors.make_study_executor`): the shared
            demos, encoders and prototype banks are built here first, then every unfinished
            cell is submitted as one job (submitit: one job array), and the results are read
            from the cells' ``result.json``. ``out`` must be on a file system the jobs share.
            A failed cell raises :class:`RuntimeError` once every job has ended, naming each
            failure; the finished cells are kept and a rerun submits only the others.

    Returns:
        ``{"cells": [CellResult...], "report": {name: path}, "seconds": {...}, "done": n,
        "total": n}``.

    Examples:
        >>> out = run_study(load_study_config("quickstart"), "runs/quickstart")  # doctest: +SKIP
        >>> print(open(out["report"]["report"]).read())  # doctest: +SKIP
    """
    out = Path(out)
    # bad input is refused before the folder is made
    cells = study_cells(cfg)
    if only_methods is not None:
        unknown = set(only_methods) - set(cfg.methods)
        if unknown:
            raise InputError(f"methods {sorted(unknown)} are not in the study's {cfg.methods}.")
        cells = [c for c in cells if c.method in only_methods]
    if only_settings is not None:
        names = [setting.name for setting in cfg.settings]
        unknown = set(only_settings) - set(names)
        if unknown:
            raise InputError(f"settings {sorted(unknown)} are not in the study's {names}.")
        cells = [c for c in cells if c.setting.name in only_settings]
    if finished_only and not (out / "cells").is_dir():
        raise InputError(f"{out} holds no finished cell of study {cfg.name!r}: nothing to report.")
    out.mkdir(parents=True, exist_ok=True)
    config_file, report_dir = _study_files(cfg, out)
    wanted = cfg.to_dict()
    if config_file.is_file():
        saved = json.loads(config_file.read_text())
        # where it runs (device, evaluation backend) is not part of a study's identity: a
        # study may resume on another device or backend (nor are its videos: replays that
        # change no result, nor its words: the description and the paper's numbers quoted)
        not_identity = (
            "device",
            "final_backend",
            "final_workers",
            "final_videos",
            "demo_backend",
            "description",
            "paper_reference",
        )
        saved = {k: v for k, v in saved.items() if k not in not_identity}
        same = {k: v for k, v in json.loads(json.dumps(wanted)).items() if k not in not_identity}
        # a field added since the folder was made, at its default, changes nothing
        same = {k: v for k, v in same.items() if k in saved or v != _field_default(k)}
        if saved != same:
            raise InputError(
                f"{out} holds a study named {cfg.name!r} with another config; use another "
                "folder (or delete it)."
            )
    else:
        atomic_write_text(config_file, json.dumps(wanted, indent=2))
    runner = _Runner(cfg, out, progress)
    todo = cells if max_cells is None else cells[:max_cells]
    if finished_only:
        todo = [c for c in todo if (out / "cells" / c.folder / "result.json").is_file()]
        executor = None
        if not todo:
            raise InputError(
                f"{out} holds no finished cell of study {cfg.name!r} among the {len(cells)} "
                "asked for: nothing to report (run the study, or restore its kept cells with "
                "scripts/cell_archive.py restore)."
            )
    results: list[CellResult] = []
    seconds: dict[str, float] = {}
    start = time.perf_counter()
    if executor is not None:  # the cells run as jobs; the loop below reads their results
        _run_cells_as_jobs(runner, todo, executor, seconds)
    bar = tqdm(total=len(todo), desc=f"study {cfg.name}", unit="cell", disable=not progress)
    faults: dict[str, Any] = {}
    untimed = 0
    by_cell: list[tuple[StudyCell, list[CellResult]]] = []
    for cell in todo:
        bar.set_postfix_str(cell.folder)
        by_cell.append((cell, runner.run_cell(cell)))
        results += by_cell[-1][1]
        record = _read_cell_result(out / "cells" / cell.folder / "result.json")
        untimed += not record["seconds"]  # a cell restored from a report keeps no stage times
        for stage, s in record["seconds"].items():
            seconds[stage] = seconds.get(stage, 0.0) + s
        if record.get("evaluation_faults"):
            faults[cell.folder] = record["evaluation_faults"]
        bar.update(1)
    bar.close()
    report = write_report(
        results,
        report_dir,
        title=f"Study {cfg.name!r}",
        paper_reference=cfg.paper_reference,
        extra_markdown=report_header(
            cfg.description,
            f"- cells: {len(todo)} of {len(cells)}; tasks: {_tasks_line(cfg)}; methods: "
            f"{', '.join(cfg.methods)}; seeds: {cfg.seeds}; observation: {cfg.obs}",
            device=cfg.device,
            seconds=seconds,
            wall=time.perf_counter() - start,
            untimed=untimed,
        )
        + faults_section(faults)
        + sweep_section(*_sweep_points(runner, by_cell), report_dir)
        + videos_section(_cell_videos(out, by_cell), report_dir),
        comparisons=_setting_comparisons(cfg, results),
    )
    torchrl_logger.info(f"study {cfg.name}: {len(todo)}/{len(cells)} cells -> {report['report']}")
    return {
        "cells": results,
        "report": report,
        "seconds": seconds,
        "done": len(todo),
        "total": len(cells),
    }


def _setting_comparisons(cfg: StudyConfig, results: list[CellResult]) -> list[tuple[str, str]]:
    """Each setting's row against the ``default`` setting's row of the same method, for the
    rows whose results share a task (an ablation's paired differences)."""
    default = next((s for s in cfg.settings if s.name == "default"), None)
    if default is None:
        return []
    tasks: dict[str, set[str]] = {}
    for r in results:
        tasks.setdefault(r.method, set()).add(r.task)
    n = len(cfg.settings)
    pairs = []
    for setting in cfg.settings:
        for method in [] if setting is default else setting.methods or cfg.methods:
            ref = StudyCell(default, method, cfg.tasks, cfg.seeds[0]).report_method(n)
            row = StudyCell(setting, method, cfg.tasks, cfg.seeds[0]).report_method(n)
            if tasks.get(ref, set()) & tasks.get(row, set()):
                pairs.append((ref, row))
    return pairs


def _run_cell_job(cfg: StudyConfig, out: str, folder: str) -> str:
    """One cell, in a job (an executor's process or a cluster node): writes its result.json."""
    cell = next(c for c in study_cells(cfg) if c.folder == folder)
    _Runner(cfg, Path(out), progress=False).run_cell(cell)
    return folder


def _run_cells_as_jobs(
    runner: _Runner, cells: list[StudyCell], executor: Any, seconds: dict[str, float]
) -> None:
    """Runs the unfinished ``cells`` as jobs of ``executor`` (see :func:`run_study`)."""
    todo = [c for c in cells if not (runner.out / "cells" / c.folder / "result.json").is_file()]
    if not todo:
        return
    # demos, encoders and banks are shared: built once, here, before any job reads them
    for cell in todo:
        for stage, s in runner.shared_artefacts(cell)[3].items():
            seconds[stage] = seconds.get(stage, 0.0) + s
    batch = getattr(executor, "batch", None)  # submitit: the jobs go as one job array
    with batch() if callable(batch) else contextlib.nullcontext():
        jobs = [
            executor.submit(_run_cell_job, runner.cfg, str(runner.out), cell.folder)
            for cell in todo
        ]
    torchrl_logger.info(f"study {runner.cfg.name}: {len(jobs)} cells submitted")
    failed = []
    for cell, job in zip(todo, jobs, strict=True):
        try:
            job.result()
            torchrl_logger.info(f"study {runner.cfg.name}: cell {cell.folder} done")
        except Exception as err:  # every job is waited for; the failures are reported together
            failed.append(f"{cell.folder}: {type(err).__name__}: {err}")
    if failed:
        raise RunError(
            f"{len(failed)} of {len(todo)} cells failed (the finished ones are kept; a rerun "
            "submits only the others): " + "; ".join(failed)
        )


def _cell_video_dir(out: Path, cell: StudyCell) -> Path:
    """Where a cell's final evaluation writes its videos (``<dir>/videos/<task>_<episode>.mp4``)."""
    return out / "cells" / cell.folder / "final_evaluation"


def _cell_videos(
    out: Path, by_cell: list[tuple[StudyCell, list[CellResult]]]
) -> dict[tuple[str, str], list[tuple[str, Path]]]:
    """The first rollout video of each result, ``{(method, task): [(label, path)...]}`` (one per
    seed, for the cells whose final evaluation recorded one)."""
    links: dict[tuple[str, str], list[tuple[str, Path]]] = {}
    for cell, results in by_cell:
        for r in results:
            path = _cell_video_dir(out, cell) / "videos" / f"{r.task}_0.mp4"
            if path.is_file():
                links.setdefault((r.method, r.task), []).append((f"seed {r.seed}", path))
    return links


def _field_default(name: str) -> Any:
    """The JSON of :class:`StudyConfig` field ``name``'s default (``None`` if it has none)."""
    for f in dataclasses.fields(StudyConfig):
        if f.name == name:
            if f.default_factory is not dataclasses.MISSING:
                return json.loads(json.dumps(f.default_factory()))
            return None if f.default is dataclasses.MISSING else f.default
    return None


def _tasks_line(cfg: StudyConfig) -> str:
    tasks = ", ".join(cfg.tasks)
    if cfg.cell_tasks:  # Stage I and II read every task's demos, the cells run on these
        return f"{tasks} (Stage I and II), cells on {', '.join(cfg.cell_tasks)}"
    return tasks


def _study_files(cfg: StudyConfig, out: Path) -> tuple[Path, Path]:
    """Where a study keeps its config and its report inside ``out``.

    The folder's first study keeps ``config.json`` and ``report/``. Other studies may share the
    folder (and so its demos, encoders, prototypes and the cells that are the same experiment,
    e.g. an ablation's baseline row and the main study's cell): they keep
    ``studies/<name>.json`` and ``report-<name>/``.
    """
    home = out / "config.json"
    if not home.is_file() or json.loads(home.read_text()).get("name") == cfg.name:
        return home, out / "report"
    return out / "studies" / f"{cfg.name}.json", out / f"report-{cfg.name}"


def _demo_sweep(runner: _Runner) -> str | None:
    """The demo count the settings sweep (e.g. ``action_free`` in Figure 5), if they differ in
    exactly one demo setting and it is a number in every setting."""
    settings = [runner.demo_settings(s) for s in runner.cfg.settings]
    if len(settings) < 3:
        return None
    keys = {k for d in settings for k in d if len({json.dumps(x.get(k)) for x in settings}) > 1}
    if len(keys) != 1:
        return None
    key = keys.pop()
    values = [d.get(key) for d in settings]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    return key if numeric else None


def _sweep_points(
    runner: _Runner, by_cell: list[tuple[StudyCell, list[CellResult]]]
) -> tuple[str | None, dict[str, dict[float, tuple[float, float, float]]]]:
    """Figure 5's data: the swept demo count and, per method, ``{count: (mean, low, high)}`` of
    the final-checkpoint success averaged over the tasks (nothing when nothing is swept)."""
    key = _demo_sweep(runner)
    if key is None or not by_cell:
        return None, {}
    points: dict[str, dict[float, tuple[float, float, float]]] = {}
    for cell, cells in by_cell:
        x = runner.demo_settings(cell.setting)[key]
        entry = summarise(cells)["average"][cells[0].method]["final"]
        points.setdefault(cell.method, {})[x] = (
            entry["mean"],
            entry["ci_low"],
            entry["ci_high"],
        )
    return key, points
