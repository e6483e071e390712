"""Training loops and evaluation: Stage I (outcome encoder) and Stage III (chunk policies)."""

from __future__ import annotations

from torchrl_core.pipeline.evaluation import EvaluationResult, evaluate_policy
from torchrl_core.pipeline.outcome_diagnostics import (
    embed_frames,
    evaluate_outcome_encoder,
    plot_outcome_embeddings,
)
from torchrl_core.pipeline.outcome_training import (
    TRAINING_PRESETS,
    OutcomeTrainingConfig,
    OutcomeTrainingResult,
    train_outcome_encoder,
)
from torchrl_core.pipeline.policy_config import (
    BACKBONE_NAMES,
    GOAL_METHODS,
    OBSERVATIONS,
    POLICY_PRESETS,
    PolicyConfig,
    build_policy,
)
from torchrl_core.pipeline.policy_env import (
    ChunkSlice,
    make_chunk_actor,
    make_policy_env,
    policy_env_obs_modes,
)

__all__ = [
    "BACKBONE_NAMES",
    "GOAL_METHODS",
    "OBSERVATIONS",
    "POLICY_PRESETS",
    "ChunkSlice",
    "EvaluationResult",
    "PolicyConfig",
    "build_policy",
    "evaluate_policy",
    "make_chunk_actor",
    "make_policy_env",
    "policy_env_obs_modes",
    "TRAINING_PRESETS",
    "OutcomeTrainingConfig",
    "OutcomeTrainingResult",
    "embed_frames",
    "evaluate_outcome_encoder",
    "plot_outcome_embeddings",
    "train_outcome_encoder",
]

# Evaluation protocols (DP3/MP1 top-k and final checkpoint), paper-style tables and reports.
from torchrl_core.pipeline.results import (  # noqa: E402
    DIFFICULTY_GROUPS,
    PROTOCOLS,
    CellResult,
    markdown_tables,
    mean_std,
    plot_training_curves,
    read_results,
    summarise,
    top_k_mean,
    wilson_interval,
    write_report,
)

__all__ += [
    "DIFFICULTY_GROUPS",
    "PROTOCOLS",
    "CellResult",
    "markdown_tables",
    "mean_std",
    "plot_training_curves",
    "read_results",
    "summarise",
    "top_k_mean",
    "wilson_interval",
    "write_report",
]
