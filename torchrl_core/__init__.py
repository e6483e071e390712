"""torchrl_core: CORE (Common Outcome Regularities from action-free demonstrations) for TorchRL."""

from __future__ import annotations

import torchrl_core._gl  # noqa: F401  (must run before mujoco is imported)

__version__ = "0.1.0"
