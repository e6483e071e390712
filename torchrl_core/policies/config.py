"""Stage-III policy settings: backbone, goal method, observation, sizes; and the builder.

A :class:`PolicyConfig` is everything needed to rebuild a :class:`GoalConditionedChunkPolicy`
and its loss; it is saved with every checkpoint, so that loading never guesses.

Goal methods (the ``--goal`` of ``torchrl-core train-policy``), paper Table 1 and Table 3:

======================  ===================================  ========================================
method                  condition (paper eq. 6)              ``z_goal`` comes from
======================  ===================================  ========================================
``none``                ``[obs]`` (the backbone alone)       -
``core``                ``[obs; z_t; z_goal]`` (CORE)        the task's goal prototype (Stage II)
``text``                ``[obs; z_t; z_goal]`` ("+TEXT")     the task instruction's sentence embedding
``text_only``           ``[obs; z_goal]``                    the instruction's embedding (no ``z_t``)
``no_z_t``              ``[obs; z_goal]`` ("w/o z_t")        the goal prototype
``no_z_goal``           ``[obs; z_t]`` ("w/o z_goal")        -
``random_goal``         ``[obs; z_t; z_goal]``               a random unit vector per episode
``random_task_goal``    ``[obs; z_t; z_goal]``               a fixed random unit vector per task
``gated_delta``         ``[obs; z_t; z_goal; g(z_goal-z_t)]`` the goal prototype
``vip``                 ``[obs; z_t; z_goal]`` (VIP)          the goal prototype of a VIP encoder
======================  ===================================  ========================================

``text`` is the paper's +TEXT: "the same policy backbones and conditioning interface as CORE, but
replace z_goal with a frozen text embedding", so it reads ``z_t`` too and CORE - TEXT compares the
prototype with the instruction alone. ``text_only`` is the +TEXT of this library's first studies.
``gated_delta`` is after the authors' release, not the same (see
:class:`~torchrl_core.modules.GoalConditioning`). ``random_task_goal`` is the identity control:
a per-task constant with no outcome structure, where ``random_goal`` (a new vector each episode)
removes the task's identity as well.
``vip`` is the paper's VIP baseline: the same interface as CORE, with ``z_t`` and ``z_goal`` from
an encoder trained with VIP's objective on the same action-free demos
(``OutcomeTrainingConfig(objective="vip")``; the studies train it so), so that CORE - VIP
compares the two Stage-I objectives with everything else equal.

With ``task_identity`` every method, the backbone alone included, also reads the one-hot of the
task id: the setting of multi-task comparisons, where otherwise any per-task constant input
(a prototype, a text embedding, a random vector) would also tell the policy which task it is in.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from torch import nn

from torchrl_core._validation import check_int
from torchrl_core.errors import InputError
from torchrl_core.modules import (
    UNET_PRESETS,
    ChunkObservationEncoder,
    GoalConditionedChunkPolicy,
    GoalConditioning,
    ObsActionNormalizer,
)
from torchrl_core.policies.dp import DP
from torchrl_core.policies.dp3 import DP3
from torchrl_core.policies.flowpolicy import FlowPolicy
from torchrl_core.policies.mp1 import MP1
from torchrl_core.tasks import ALL_TASKS

__all__ = [
    "BACKBONES",
    "BACKBONE_NAMES",
    "CHUNK_DEFAULTS",
    "GOAL_METHODS",
    "OBSERVATIONS",
    "POLICY_PRESETS",
    "PolicyConfig",
    "build_policy",
]

#: backbone name -> its home (:mod:`~torchrl_core.policies.dp3`, :mod:`~torchrl_core.policies.mp1`)
BACKBONES: dict[str, type] = {b.name: b for b in (DP3, MP1, FlowPolicy, DP)}
BACKBONE_NAMES = tuple(BACKBONES)

#: goal method -> (GoalConditioning variant, source of z_goal or None).
GOAL_METHODS: dict[str, tuple[str, str | None]] = {
    "none": ("none", None),
    "core": ("core", "prototype"),
    "text": ("core", "text"),
    "text_only": ("no_z_t", "text"),
    "no_z_t": ("no_z_t", "prototype"),
    "no_z_goal": ("no_z_goal", None),
    "random_goal": ("core", "random"),
    "random_task_goal": ("core", "random_task"),
    "gated_delta": ("gated_delta", "prototype"),
    "vip": ("core", "prototype"),
}

#: observation setting -> the policy's observation keys (DP3: point cloud + robot state; DP:
#: camera image + robot state).
OBSERVATIONS: dict[str, tuple[str, ...]] = {
    "point_cloud": ("point_cloud", "agent_pos"),
    "state": ("state",),
    "pixels": ("pixels", "agent_pos"),
}

#: observation -> default (horizon, executed actions) of a chunk; DP3's Meta-World 4 / 3 for the
#: image policy too, as DP3 ran its DP baseline
CHUNK_DEFAULTS: dict[str, tuple[int, int]] = {
    "point_cloud": (4, 3),
    "state": (16, 8),
    "pixels": (4, 3),
}

#: entries never fitted by the policy's range normaliser: uint8 images are scaled by 1/255 in
#: the image encoder, as DP does
_UNNORMALIZED = ("pixels",)

#: model sizes: ``cpu`` fits 2 CPU threads; ``paper`` is DP3 / MP1's (use a GPU).
POLICY_PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {
        "down_dims": UNET_PRESETS["cpu"],
        "pc_hidden": (32, 64, 128),
        "pc_out": 64,
        "agent_hidden": 64,
        "state_out": 64,
        "state_hidden": (256, 256),
        "image_out": 64,
        "image_crop": 76,
    },
    "paper": {
        "down_dims": UNET_PRESETS["paper"],
        "pc_hidden": (64, 128, 256),
        "pc_out": 64,
        "agent_hidden": 64,
        "state_out": 64,
        "state_hidden": (256, 256),
        "image_out": 64,
        "image_crop": 76,
    },
}

_TEXT_DIM = 384  # all-MiniLM-L6-v2


@dataclass
class PolicyConfig:
    """The architecture of a Stage-III policy.

    Attributes:
        backbone: one of :data:`BACKBONES`: ``"dp3"`` (diffusion, DDIM sampling), ``"mp1"``
            (MeanFlow, one step), ``"flowpolicy"`` (consistency flow, one step) on point clouds
            or state; ``"dp"`` (Diffusion Policy, DDIM) on images.
        goal: goal method, one of :data:`GOAL_METHODS`.
        obs: ``"point_cloud"`` (point cloud + agent_pos, as DP3), ``"state"`` or ``"pixels"``
            (camera image + agent_pos, as DP); unset: the backbone's first
            (``point_cloud``; ``pixels`` for ``dp``).
        preset: model sizes, one of :data:`POLICY_PRESETS` (``paper``: ResNet-18 for images).
        horizon: ``H``, actions per chunk. Unset, it follows :data:`CHUNK_DEFAULTS`: DP3's
            Meta-World 4 on point clouds (what passed the point-cloud gate,
            ``docs/results/point_cloud_gate``), 16 on ``state`` (what the state studies used).
        n_obs_steps: ``T_o``, observation steps the policy reads.
        n_action_steps: actions executed per chunk; unset: 3 on point clouds, 8 on ``state``.
        num_points: points per cloud the policy (and ``z_t``) reads: the prefix of the stored
            farthest-point-sampled cloud, or the env's cloud size at evaluation.
        action_dim: size of the action (4 in Meta-World).
        state_dim: size of ``state`` (18; 21 with the goal position).
        agent_pos_dim: size of ``agent_pos`` (9).
        goal_dim: size of ``z_t`` (the outcome encoder's ``embed_dim``), and of ``z_goal`` except
            for the text methods, whose ``z_goal`` is the 384-d sentence embedding
            (:attr:`z_goal_dim`).
        num_inference_steps: DDIM steps (dp3) or MeanFlow steps (mp1).
        dispersive_weight: weight of MP1's dispersive regulariser (mp1 only; 0 disables it).
        task_identity: append the one-hot of the task id (over the 50 Meta-World tasks, as
            ``"task_id"`` indexes :data:`~torchrl_core.envs.ALL_TASKS`) to the condition, for
            every goal method: multi-task comparisons that measure what the goal input adds
            beyond the task's identity.
        cloud_normalization: map each axis of the point cloud to ``[-1, 1]`` with ranges fitted
            on the demos (as DP3's normaliser; stored in ``policy/``), instead of feeding
            world coordinates in metres to the PointNet.
        overrides: explicit model sizes that replace the preset's (keys of :data:`POLICY_PRESETS`).

    Raises:
        ValueError: an unknown backbone, goal, obs or preset (the message lists the accepted
            values); an obs the backbone does not read; a ``horizon``, ``n_obs_steps``, ``n_action_steps``, ``num_points`` or
            ``action_dim`` that is not a positive int; a ``horizon`` shorter than
            ``n_obs_steps - 1 + n_action_steps``; an unknown override; a negative
            ``dispersive_weight``, or a non-zero one with ``dp3``.

    Examples:
        MP1 with CORE goals on the state observation; what the goal method implies:

        >>> cfg = PolicyConfig(backbone="mp1", goal="core", obs="state")
        >>> cfg.variant, cfg.goal_source, cfg.needs_z_t, cfg.obs_keys, cfg.num_inference_steps
        ('core', 'prototype', True, ('state',), 1)
        >>> PolicyConfig.from_dict(cfg.to_dict()) == cfg
        True

        The +TEXT goal is a sentence embedding (384 numbers) beside ``z_t``, as CORE's interface;
        ``text_only`` drops ``z_t``; overrides change the sizes:

        >>> text = PolicyConfig(goal="text")
        >>> text.z_goal_dim, text.goal_dim, text.needs_z_t, PolicyConfig(goal="text_only").needs_z_t
        (384, 64, True, False)
        >>> PolicyConfig(overrides={"pc_out": 32}).sizes["pc_out"]
        32

        Chunks default to DP3's Meta-World 4 / 2 / 3 on point clouds, 16 / 2 / 8 on state:

        >>> PolicyConfig().horizon, PolicyConfig().n_action_steps, cfg.horizon
        (4, 3, 16)
        >>> PolicyConfig(obs="state", horizon=8)
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: horizon (8) must cover the executed actions: it needs >= n_obs_steps - 1 + n_action_steps = 9.
    """

    backbone: str = "dp3"
    goal: str = "none"
    obs: str | None = None
    preset: str = "cpu"
    horizon: int | None = None
    n_obs_steps: int = 2
    n_action_steps: int | None = None
    num_points: int = 512
    action_dim: int = 4
    state_dim: int = 18
    agent_pos_dim: int = 9
    goal_dim: int = 64
    num_inference_steps: int | None = None
    dispersive_weight: float = 0.0
    cloud_normalization: bool = True
    task_identity: bool = False
    overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _choice("backbone", self.backbone, BACKBONE_NAMES)
        _choice("goal", self.goal, tuple(GOAL_METHODS))
        backbone = BACKBONES[self.backbone]
        if self.obs is None:
            self.obs = backbone.observations[0]
        _choice("obs", self.obs, tuple(OBSERVATIONS))
        if self.obs not in backbone.observations:
            readers = [n for n, b in BACKBONES.items() if self.obs in b.observations]
            raise InputError(
                f"backbone {self.backbone!r} reads obs {list(backbone.observations)}, not "
                f"{self.obs!r}: set obs={backbone.observations[0]!r} (--obs "
                f"{backbone.observations[0]}), or take a backbone for {self.obs!r}: {readers}."
            )
        _choice("preset", self.preset, tuple(POLICY_PRESETS))
        if self.horizon is None:
            self.horizon = CHUNK_DEFAULTS[self.obs][0]
        if self.n_action_steps is None:
            self.n_action_steps = CHUNK_DEFAULTS[self.obs][1]
        for name in ("horizon", "n_obs_steps", "n_action_steps", "num_points", "action_dim"):
            check_int(getattr(self, name), name, minimum=1)
        if self.horizon < self.n_obs_steps - 1 + self.n_action_steps:
            raise InputError(
                f"horizon ({self.horizon}) must cover the executed actions: it needs >= "
                f"n_obs_steps - 1 + n_action_steps = {self.n_obs_steps - 1 + self.n_action_steps}."
            )
        unknown = set(self.overrides) - set(POLICY_PRESETS["cpu"])
        if unknown:
            raise InputError(
                f"unknown model-size override(s) {sorted(unknown)}; accepted: "
                f"{sorted(POLICY_PRESETS['cpu'])}."
            )
        for name, value in self.overrides.items():
            sizes = tuple(value) if isinstance(value, (list, tuple)) else (value,)
            if not sizes or any(
                isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in sizes
            ):
                raise InputError(
                    f"overrides[{name!r}] must be a positive integer or a list of them, got "
                    f"{value!r}."
                )
        if self.dispersive_weight < 0 or (
            self.dispersive_weight and "dispersive_weight" not in backbone.options
        ):
            raise InputError(
                f"dispersive_weight must be >= 0 and is an mp1 option, got "
                f"{self.dispersive_weight!r} with backbone {self.backbone!r}."
            )
        if self.num_inference_steps is None:
            self.num_inference_steps = backbone.default_inference_steps

    @property
    def variant(self) -> str:
        """The :class:`GoalConditioning` variant of :attr:`goal`."""
        return GOAL_METHODS[self.goal][0]

    @property
    def goal_source(self) -> str | None:
        """Where ``z_goal`` comes from: ``"prototype"``, ``"text"``, ``"random"`` (per episode),
        ``"random_task"`` (fixed per task) or ``None``."""
        return GOAL_METHODS[self.goal][1]

    @property
    def stage1_objective(self) -> str:
        """The objective of the Stage-I encoder this goal method reads: ``"vip"`` for
        ``vip``, else ``"core"`` (:attr:`~torchrl_core.pipeline.OutcomeTrainingConfig.objective`)."""
        return "vip" if self.goal == "vip" else "core"

    @property
    def z_goal_dim(self) -> int:
        """The size of ``z_goal``: 384 for the text methods (all-MiniLM-L6-v2), else ``goal_dim``."""
        return _TEXT_DIM if self.goal_source == "text" else self.goal_dim

    @property
    def num_tasks(self) -> int:
        """The size of the task one-hot in the condition (0 without :attr:`task_identity`)."""
        return len(ALL_TASKS) if self.task_identity else 0

    @property
    def needs_z_t(self) -> bool:
        """Whether the policy reads ``z_t`` (so it needs an outcome encoder)."""
        return self.variant in ("core", "no_z_goal", "gated_delta")

    @property
    def normalized_keys(self) -> tuple[str, ...]:
        """The entries whose ranges are fitted on the demos: the action and the observations
        (the point cloud per axis, with :attr:`cloud_normalization`)."""
        return ("action",) + tuple(
            k
            for k in self.obs_keys
            if k not in _UNNORMALIZED and (k != "point_cloud" or self.cloud_normalization)
        )

    @property
    def obs_keys(self) -> tuple[str, ...]:
        """The policy's own observation keys (without ``z_t``)."""
        return OBSERVATIONS[self.obs]

    @property
    def sizes(self) -> dict[str, Any]:
        """The model sizes: the preset's, with :attr:`overrides` applied."""
        return {**POLICY_PRESETS[self.preset], **self.overrides}

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-able dict (what policy files and checkpoints store)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        """The config of :meth:`to_dict`'s dict; an unknown field is a ValueError."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise InputError(f"unknown PolicyConfig field(s) {sorted(unknown)}.")
        return cls(**data)


def _choice(name: str, value: Any, accepted: tuple[str, ...]) -> None:
    if value not in accepted:
        raise InputError(f"unknown {name} {value!r}; accepted values: {list(accepted)}.")


def build_policy(
    cfg: PolicyConfig, normalizer: ObsActionNormalizer | None = None
) -> tuple[GoalConditionedChunkPolicy, nn.Module]:
    """Builds the policy and its backbone loss (sharing one denoiser network).

    Args:
        cfg: the architecture.
        normalizer: a fitted normaliser (training), or ``None`` for an empty one that a
            checkpoint's ``state_dict`` fills (loading: nothing is refitted).

    Returns:
        ``(policy, loss)``: a :class:`GoalConditionedChunkPolicy` writing ``"action_chunk"`` in
        the env's action range, and a :class:`DiffusionChunkLoss` or :class:`MeanFlowLoss`.

    Examples:
        >>> policy, loss = build_policy(PolicyConfig(backbone="mp1", goal="core", obs="state"))
        >>> type(loss).__name__, policy.goal.variant, policy.in_keys[-1]
        ('MeanFlowLoss', 'core', 'z_goal')
    """
    sizes = cfg.sizes
    pc, image = cfg.obs == "point_cloud", cfg.obs == "pixels"
    obs_encoder = ChunkObservationEncoder(
        point_cloud_key="point_cloud" if pc else None,
        image_key="pixels" if image else None,
        agent_pos_key="agent_pos" if pc or image else None,
        state_key="state" if cfg.obs == "state" else None,
        n_obs_steps=cfg.n_obs_steps,
        pc_hidden=sizes["pc_hidden"],
        pc_out=sizes["pc_out"],
        agent_pos_dim=cfg.agent_pos_dim,
        agent_hidden=sizes["agent_hidden"],
        state_dim=cfg.state_dim,
        state_out=sizes["state_out"],
        state_hidden=sizes["state_hidden"],
        image_preset=cfg.preset,
        image_out=sizes["image_out"],
        image_crop=sizes["image_crop"],
        num_points=cfg.num_points if pc else None,
    )
    goal = GoalConditioning(
        obs_encoder.out_dim,
        cfg.goal_dim,
        variant=cfg.variant,
        z_goal_dim=cfg.z_goal_dim,
        num_tasks=cfg.num_tasks,
    )
    backbone = BACKBONES[cfg.backbone]
    loss, actor = backbone.build(
        action_dim=cfg.action_dim,
        cond_dim=goal.out_dim,
        horizon=cfg.horizon,
        down_dims=sizes["down_dims"],
        num_inference_steps=cfg.num_inference_steps,
        **{option: getattr(cfg, option) for option in backbone.options},
    )
    policy = GoalConditionedChunkPolicy(
        obs_encoder,
        goal,
        actor,
        ObsActionNormalizer() if normalizer is None else normalizer,
        obs_keys=cfg.obs_keys,
    )
    return policy, loss
