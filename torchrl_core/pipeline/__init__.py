"""Training loops, evaluation and studies: Stage I (outcome encoder), Stage III (chunk policies),
success-rate evaluation, the evaluation protocols and the study runner.

The names below load on first use (PEP 562): reading results (``pipeline.results``,
``pipeline.study_statistics``) imports no simulator and no training code.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

#: public name -> the module that defines it
_EXPORTS: dict[str, str] = {
    "EVAL_BACKENDS": "torchrl_core.pipeline.evaluation",
    "EvaluationResult": "torchrl_core.pipeline.evaluation",
    "check_eval_backend": "torchrl_core.pipeline.evaluation",
    "evaluate_policy": "torchrl_core.pipeline.evaluation",
    "evaluate_policy_ray": "torchrl_core.pipeline.evaluation",
    "evaluate_with_backend": "torchrl_core.pipeline.evaluation",
    "evaluate_outcome_encoder": "torchrl_core.pipeline.outcome_diagnostics",
    "plot_outcome_embeddings": "torchrl_core.pipeline.outcome_diagnostics",
    "TRAINING_PRESETS": "torchrl_core.pipeline.outcome_training",
    "OutcomeTrainingConfig": "torchrl_core.pipeline.outcome_training",
    "OutcomeTrainingResult": "torchrl_core.pipeline.outcome_training",
    "train_outcome_encoder": "torchrl_core.pipeline.outcome_training",
    "build_prototype_bank": "torchrl_core.pipeline.goal_prototypes",
    "terminal_embeddings": "torchrl_core.pipeline.goal_prototypes",
    "ChunkSlice": "torchrl_core.pipeline.policy_env",
    "make_chunk_actor": "torchrl_core.pipeline.policy_env",
    "make_policy_env": "torchrl_core.pipeline.policy_env",
    "policy_env_obs_modes": "torchrl_core.pipeline.policy_env",
    "PERIODIC_EVAL_SEED": "torchrl_core.pipeline.policy_training",
    "PolicyBundle": "torchrl_core.pipeline.policy_training",
    "PolicyTrainingConfig": "torchrl_core.pipeline.policy_training",
    "PolicyTrainingResult": "torchrl_core.pipeline.policy_training",
    "load_policy": "torchrl_core.pipeline.policy_training",
    "random_task_goals": "torchrl_core.pipeline.policy_training",
    "train_policy": "torchrl_core.pipeline.policy_training",
    "DIFFICULTY_GROUPS": "torchrl_core.pipeline.results",
    "PROTOCOLS": "torchrl_core.pipeline.results",
    "CellResult": "torchrl_core.pipeline.results",
    "default_comparisons": "torchrl_core.pipeline.results",
    "markdown_tables": "torchrl_core.pipeline.results",
    "mean_std": "torchrl_core.pipeline.results",
    "paired_difference": "torchrl_core.pipeline.results",
    "plot_final_success": "torchrl_core.pipeline.results",
    "plot_paired_differences": "torchrl_core.pipeline.results",
    "plot_success_sweep": "torchrl_core.pipeline.results",
    "plot_training_curves": "torchrl_core.pipeline.results",
    "read_results": "torchrl_core.pipeline.results",
    "summarise": "torchrl_core.pipeline.results",
    "top_k_mean": "torchrl_core.pipeline.results",
    "wilson_interval": "torchrl_core.pipeline.results",
    "write_report": "torchrl_core.pipeline.results",
    "SHIPPED_STUDIES": "torchrl_core.pipeline.study",
    "StudyCell": "torchrl_core.pipeline.study",
    "StudyConfig": "torchrl_core.pipeline.study",
    "StudySetting": "torchrl_core.pipeline.study",
    "load_study_config": "torchrl_core.pipeline.study",
    "parse_method": "torchrl_core.pipeline.study",
    "run_study": "torchrl_core.pipeline.study",
    "LoopSettings": "torchrl_core.pipeline.training_loop",
    "StepLoss": "torchrl_core.pipeline.training_loop",
    "TrainingStage": "torchrl_core.pipeline.training_loop",
    "run_training": "torchrl_core.pipeline.training_loop",
    "comparison_table": "torchrl_core.pipeline.study_statistics",
    "interquartile_mean": "torchrl_core.pipeline.study_statistics",
    "paired_comparison": "torchrl_core.pipeline.study_statistics",
    "power_estimate": "torchrl_core.pipeline.study_statistics",
    "probability_of_improvement": "torchrl_core.pipeline.study_statistics",
    "score_matrix": "torchrl_core.pipeline.study_statistics",
    "select_band_tasks": "torchrl_core.pipeline.study_statistics",
    "stratified_bootstrap_interval": "torchrl_core.pipeline.study_statistics",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        if importlib.util.find_spec(f"{__name__}.{name}") is not None:  # a submodule
            return importlib.import_module(f"{__name__}.{name}")
        raise AttributeError(f"module 'torchrl_core.pipeline' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
