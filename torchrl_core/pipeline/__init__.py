"""Training loops, evaluation and studies: Stage I (outcome encoder), Stage III (chunk policies),
success-rate evaluation, the evaluation protocols and the study runner.

The names below load on first use (PEP 562): reading results (``pipeline.results``,
``pipeline.study_statistics``) imports no simulator and no training code.
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> the submodule of :mod:`torchrl_core.pipeline` that defines it
_EXPORTS: dict[str, str] = {
    "EVAL_BACKENDS": "evaluation",
    "EvaluationResult": "evaluation",
    "check_eval_backend": "evaluation",
    "evaluate_policy": "evaluation",
    "evaluate_policy_ray": "evaluation",
    "evaluate_with_backend": "evaluation",
    "evaluate_outcome_encoder": "outcome_diagnostics",
    "plot_outcome_embeddings": "outcome_diagnostics",
    "TRAINING_PRESETS": "outcome_training",
    "OutcomeTrainingConfig": "outcome_training",
    "OutcomeTrainingResult": "outcome_training",
    "train_outcome_encoder": "outcome_training",
    "build_prototype_bank": "goal_prototypes",
    "terminal_embeddings": "goal_prototypes",
    "BACKBONE_NAMES": "policy_config",
    "GOAL_METHODS": "policy_config",
    "OBSERVATIONS": "policy_config",
    "POLICY_PRESETS": "policy_config",
    "PolicyConfig": "policy_config",
    "build_policy": "policy_config",
    "ChunkSlice": "policy_env",
    "make_chunk_actor": "policy_env",
    "make_policy_env": "policy_env",
    "policy_env_obs_modes": "policy_env",
    "PERIODIC_EVAL_SEED": "policy_training",
    "PolicyBundle": "policy_training",
    "PolicyTrainingConfig": "policy_training",
    "PolicyTrainingResult": "policy_training",
    "load_policy": "policy_training",
    "random_task_goals": "policy_training",
    "train_policy": "policy_training",
    "DIFFICULTY_GROUPS": "results",
    "PROTOCOLS": "results",
    "CellResult": "results",
    "default_comparisons": "results",
    "markdown_tables": "results",
    "mean_std": "results",
    "paired_difference": "results",
    "plot_final_success": "results",
    "plot_success_sweep": "results",
    "plot_training_curves": "results",
    "read_results": "results",
    "summarise": "results",
    "top_k_mean": "results",
    "wilson_interval": "results",
    "write_report": "results",
    "SHIPPED_STUDIES": "study",
    "StudyCell": "study",
    "StudyConfig": "study",
    "StudySetting": "study",
    "load_study_config": "study",
    "parse_method": "study",
    "run_study": "study",
    "comparison_table": "study_statistics",
    "interquartile_mean": "study_statistics",
    "paired_comparison": "study_statistics",
    "power_estimate": "study_statistics",
    "probability_of_improvement": "study_statistics",
    "score_matrix": "study_statistics",
    "select_band_tasks": "study_statistics",
    "stratified_bootstrap_interval": "study_statistics",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'torchrl_core.pipeline' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"torchrl_core.pipeline.{module}"), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
