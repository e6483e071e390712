"""Training loops, evaluation and studies: Stage I (outcome encoder), Stage III (chunk policies),
success-rate evaluation, the evaluation protocols and the study runner."""

from __future__ import annotations

from torchrl_core.pipeline.evaluation import (
    EVAL_BACKENDS,
    EvaluationResult,
    check_eval_backend,
    evaluate_policy,
    evaluate_policy_ray,
    evaluate_with_backend,
)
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
from torchrl_core.pipeline.policy_training import (
    PERIODIC_EVAL_SEED,
    PolicyBundle,
    PolicyTrainingConfig,
    PolicyTrainingResult,
    load_policy,
    random_task_goals,
    train_policy,
)
from torchrl_core.pipeline.results import (
    DIFFICULTY_GROUPS,
    PROTOCOLS,
    CellResult,
    default_comparisons,
    markdown_tables,
    mean_std,
    paired_difference,
    plot_final_success,
    plot_success_sweep,
    plot_training_curves,
    read_results,
    summarise,
    top_k_mean,
    wilson_interval,
    write_report,
)
from torchrl_core.pipeline.study import (
    SHIPPED_STUDIES,
    StudyCell,
    StudyConfig,
    StudySetting,
    load_study_config,
    parse_method,
    run_study,
)
from torchrl_core.pipeline.study_statistics import (
    comparison_table,
    interquartile_mean,
    paired_comparison,
    power_estimate,
    probability_of_improvement,
    score_matrix,
    stratified_bootstrap_interval,
)

__all__ = [
    # Stage I
    "TRAINING_PRESETS",
    "OutcomeTrainingConfig",
    "OutcomeTrainingResult",
    "train_outcome_encoder",
    "embed_frames",
    "evaluate_outcome_encoder",
    "plot_outcome_embeddings",
    # Stage III
    "BACKBONE_NAMES",
    "GOAL_METHODS",
    "OBSERVATIONS",
    "POLICY_PRESETS",
    "PolicyConfig",
    "build_policy",
    "ChunkSlice",
    "make_chunk_actor",
    "make_policy_env",
    "policy_env_obs_modes",
    "PERIODIC_EVAL_SEED",
    "PolicyBundle",
    "PolicyTrainingConfig",
    "PolicyTrainingResult",
    "load_policy",
    "random_task_goals",
    "comparison_table",
    "interquartile_mean",
    "paired_comparison",
    "power_estimate",
    "probability_of_improvement",
    "score_matrix",
    "stratified_bootstrap_interval",
    "train_policy",
    # evaluation and protocols
    "EVAL_BACKENDS",
    "EvaluationResult",
    "check_eval_backend",
    "evaluate_policy",
    "evaluate_policy_ray",
    "evaluate_with_backend",
    "DIFFICULTY_GROUPS",
    "PROTOCOLS",
    "CellResult",
    "markdown_tables",
    "mean_std",
    "default_comparisons",
    "paired_difference",
    "plot_final_success",
    "plot_success_sweep",
    "plot_training_curves",
    "read_results",
    "summarise",
    "top_k_mean",
    "wilson_interval",
    "write_report",
    # studies
    "SHIPPED_STUDIES",
    "StudyCell",
    "StudyConfig",
    "StudySetting",
    "load_study_config",
    "parse_method",
    "run_study",
]
