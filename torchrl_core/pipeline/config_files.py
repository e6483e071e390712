"""Config files and dotted command-line overrides.

Study configs are TOML, so that they carry comments beside the values they explain; a JSON file
(the ``config.json`` a study writes into its folder) reads as well. An override
``"stage3.epochs=5"`` sets one value, the part after ``=`` read as a TOML value (``5``, ``0.1``,
``true``, ``[0, 1]``, ``{ down_dims = [16, 32] }``, ``"text"``), or as a plain string when it is
not one (``obs=state``).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Collection, Sequence
from typing import Any

from torchrl_core.errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["apply_overrides", "parse_config_text", "parse_override"]


def parse_config_text(text: str, source: str) -> dict[str, Any]:
    """The settings in ``text``: TOML, or JSON when ``source`` ends in ``.json``.

    Raises:
        ValueError: not valid TOML / JSON, with the parser's line and column.

    Examples:
        >>> parse_config_text('name = "tiny"  # a comment\\n[stage3]\\nepochs = 2\\n', "a.toml")
        {'name': 'tiny', 'stage3': {'epochs': 2}}
    """
    try:
        if source.endswith(".json"):
            data = json.loads(text)
        else:
            data = tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as err:
        raise InputError(f"bad config file {source}: {err}") from err
    if not isinstance(data, dict):
        raise InputError(f"bad config file {source}: expected a table of settings at the top.")
    return data


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"stage3.policy.horizon=4"`` -> ``(["stage3", "policy", "horizon"], 4)``.

    Examples:
        >>> parse_override("stage3.epochs=5")
        (['stage3', 'epochs'], 5)
        >>> parse_override("obs=state"), parse_override("seeds=[0, 1]")
        ((['obs'], 'state'), (['seeds'], [0, 1]))
    """
    key, sep, raw = item.partition("=")
    path = key.strip().split(".")
    if not sep or not all(path):
        raise InputError(f"bad override {item!r}: write KEY=VALUE, e.g. stage3.epochs=5.")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word: a string
    return path, value


def apply_overrides(
    data: dict[str, Any], overrides: Sequence[str], accepted: Collection[str]
) -> dict[str, Any]:
    """``data`` with each ``KEY=VALUE`` of ``overrides`` set (a copy; ``data`` is untouched).

    The first part of a key must be one of ``accepted`` (the config's fields); deeper parts
    create tables as needed and are checked by the config itself. A number indexes a list
    (``settings.1.label=...``).

    Raises:
        ValueError: an unknown top-level key (naming the accepted ones), or a key that goes
            through a value that is not a table.

    Examples:
        >>> apply_overrides({"stage3": {"epochs": 100}}, ["stage3.epochs=5"], ["stage3"])
        {'stage3': {'epochs': 5}}
        >>> apply_overrides({}, ["epochs=5"], ["stage3"])
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: unknown setting 'epochs' in override 'epochs=5': the config's settings are ['stage3'].
    """
    out = json.loads(json.dumps(data))  # a deep copy of plain data
    for item in overrides:
        path, value = parse_override(item)
        if path[0] not in accepted:
            raise InputError(
                f"unknown setting {path[0]!r} in override {item!r}: the config's settings are "
                f"{sorted(accepted)}."
            )
        node: Any = out
        for i, part in enumerate(path[:-1]):
            node = _child(node, part, item, ".".join(path[: i + 1]))
        _set(node, path[-1], value, item)
    return out


def _child(node: dict | list, part: str, item: str, where: str) -> dict | list:
    """The table (or list) at ``part`` of ``node``, created when missing."""
    if isinstance(node, list):
        child = node[_index(node, part, item)]
    else:
        child = node[part] = {} if node.get(part) is None else node[part]
    if not isinstance(child, (dict, list)):
        raise InputError(f"bad override {item!r}: {where!r} is not a table.")
    return child


def _set(node: dict | list, part: str, value: Any, item: str) -> None:
    if isinstance(node, list):
        node[_index(node, part, item)] = value
    else:
        node[part] = value


def _index(node: list, part: str, item: str) -> int:
    if not part.isdigit() or int(part) >= len(node):
        raise InputError(
            f"bad override {item!r}: {part!r} is not an index of a list of {len(node)} entries."
        )
    return int(part)
