"""torchrl_core: CORE (Common Outcome Regularities from action-free demonstrations) for TorchRL."""

from __future__ import annotations

__version__ = "0.1.0"
