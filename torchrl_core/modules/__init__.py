"""Stage-I modules: observation backbones, the outcome encoder ``f_phi`` and its auxiliary heads."""

from __future__ import annotations

from torchrl_core.modules.encoders import PointNetEncoder, StateEncoder
from torchrl_core.modules.outcome import (
    BACKBONES,
    CHECKPOINT_FORMAT,
    CHECKPOINT_FORMAT_VERSION,
    ENCODER_PRESETS,
    OutcomeEncoder,
    OutcomeEncoderConfig,
    OutcomeHeads,
    encoder_fingerprint,
    encoder_preset,
    load_outcome_encoder,
    save_outcome_encoder,
)

__all__ = [
    "BACKBONES",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_FORMAT_VERSION",
    "ENCODER_PRESETS",
    "OutcomeEncoder",
    "OutcomeEncoderConfig",
    "OutcomeHeads",
    "PointNetEncoder",
    "StateEncoder",
    "encoder_fingerprint",
    "encoder_preset",
    "load_outcome_encoder",
    "save_outcome_encoder",
]
