"""Training loops and evaluation: Stage I (outcome encoder), with Stage II/III to follow."""

from __future__ import annotations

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

__all__ = [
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
