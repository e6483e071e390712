"""Ray, imported lazily: an optional dependency (``pip install "torchrl-core[ray]"``).

Only the ``"ray"`` backends of evaluation (:mod:`torchrl_core.pipeline.evaluation`) and demo
generation (:mod:`torchrl_core.data.generation`) import it, when they run.
"""

from __future__ import annotations

from types import ModuleType


def _import_ray(
    what: str = "the 'ray' evaluation backend",
    instead: str = "backend='serial' or 'parallel'",
) -> ModuleType:
    """Imports Ray, or raises an ImportError that says how to install it.

    Args:
        what: what needs Ray, for the message.
        instead: the backends that work without Ray, for the message.

    Examples:
        >>> import sys
        >>> saved = sys.modules.get("ray")
        >>> sys.modules["ray"] = None  # as if Ray were not installed
        >>> try:
        ...     _import_ray("demo generation with backend='ray'", "backend='processes'")
        ... except ImportError as err:
        ...     print(err)  # doctest: +NORMALIZE_WHITESPACE
        demo generation with backend='ray' needs Ray, which is not installed: `pip install ray`
        or `pip install "torchrl-core[ray]"` (an optional dependency). Without it, use
        backend='processes'.
        >>> if saved is None:
        ...     del sys.modules["ray"]
        ... else:
        ...     sys.modules["ray"] = saved
    """
    try:
        import ray
    except ImportError as err:
        raise ImportError(
            f"{what} needs Ray, which is not installed: `pip install ray` or "
            f'`pip install "torchrl-core[ray]"` (an optional dependency). Without it, use '
            f"{instead}."
        ) from err
    return ray
