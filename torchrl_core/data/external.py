"""Bring your own demonstrations: observation-only episodes recorded elsewhere, as CORE datasets.

CORE's Stage I and Stage II read observations only, so any recording of a task being done (by
another robot, a person, another simulator) can serve as action-free demonstrations once it is
in the on-disk format of :mod:`torchrl_core.data.dataset` (``docs/demonstrations.md``). Two
functions do the conversion:

- :func:`write_action_free_dataset` writes a list of episodes, each a mapping (``dict`` or
  :class:`~tensordict.TensorDict`) of ``[T, ...]`` observation arrays, as an ``action_free`` (or
  ``failed``) dataset that :class:`~torchrl_core.data.DemoDataset`, Stage I and Stage II load like
  a generated one;
- :func:`load_lerobot_episodes` reads a dataset in LeRobot's layout (``meta/info.json`` and
  ``data/chunk-*/*.parquet`` tables, codebase versions 2.x and 3.x) into such episodes, without
  LeRobot installed. Parquet tables are read with ``pyarrow`` (imported only then); another
  table reader can be passed.

The episodes' task must be one of the Meta-World tasks (:data:`~torchrl_core.envs.ALL_TASKS`):
task ids, goal prototypes and evaluation are keyed by them. Recordings of a Meta-World task from
another embodiment fit; recordings of other tasks need a task of their own in the library first.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_core.data.dataset import _episode_bounds, package_versions, write_demo_dataset
from torchrl_core.errors import (
    InputError,
    InputFileNotFoundError,
    InputTypeError,
    MissingDependencyError,
    OutputExistsError,
    UnknownKeyError,
)
from torchrl_core.tasks import resolve_task_name, task_id

__all__ = ["LEROBOT_VERSIONS", "load_lerobot_episodes", "write_action_free_dataset"]

_KINDS = ("action_free", "failed")
_RESERVED = {
    "next",
    "success",
    "done",
    "terminated",
    "truncated",
    "step_count",
    "task_id",
    "episode",
    "seed",
    "episode_success",
    "episode_length",
    "action",
    "reward",
}

LEROBOT_VERSIONS = ("v2", "v3")
"""Major versions of LeRobot's dataset layout that :func:`load_lerobot_episodes` reads."""

_DEFAULT_DATA_PATH = {
    "v2": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
    "v3": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
}

TableReader = Callable[[Path, Sequence[str]], Mapping[str, Any]]
"""``read_table(path, columns) -> {column: array [rows, ...]}``: reads some columns of a table."""


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _as_tensor(value: Any, where: str) -> torch.Tensor:
    """A tensor of a number array; float64 becomes float32 (what the envs and encoders use)."""
    if isinstance(value, torch.Tensor):
        tensor = value.detach().cpu()
    else:
        try:
            array = np.asarray(value)
        except ValueError as err:  # numpy refuses ragged nested lists
            raise InputTypeError(
                f"{where} is not an array of numbers: {err} (frames of different shapes?)"
            ) from err
        if array.dtype == object or not (
            np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_
        ):
            raise InputTypeError(
                f"{where} is not an array of numbers (dtype {array.dtype}); convert it to a "
                "numeric array first (ragged lists of frames give object arrays)."
            )
        tensor = torch.from_numpy(np.ascontiguousarray(array))
    if tensor.is_floating_point():
        tensor = tensor.float()
        if not bool(torch.isfinite(tensor).all()):
            raise InputError(f"{where} holds NaN or infinite values.")
    return tensor


def _keys_of(episode: Mapping[str, Any] | TensorDictBase) -> list[str]:
    if isinstance(episode, TensorDictBase):
        return sorted(str(k) for k in episode.keys())
    return sorted(map(str, episode.keys()))


def _observations(
    episode: Mapping[str, Any] | TensorDictBase, key: str, index: int
) -> torch.Tensor:
    """The ``[T, ...]`` observations of ``key``; a TorchRL rollout gives its ``L + 1`` ones."""
    if key not in episode.keys():
        raise UnknownKeyError(
            f"episode {index} has no observation {key!r}; its keys are {_keys_of(episode)}. "
            "Pass obs_keys= the keys every episode holds."
        )
    obs = _as_tensor(episode[key], f"episode {index}, {key!r}")
    nxt = episode.get("next", None) if hasattr(episode, "get") else None
    if nxt is not None and key in nxt.keys():  # TorchRL layout: root = t, "next" = t + 1
        final = _as_tensor(nxt[key], f"episode {index}, ('next', {key!r})")
        if final.shape != obs.shape:
            raise InputError(
                f"episode {index}: {key!r} has shape {tuple(obs.shape)} but ('next', {key!r}) "
                f"has {tuple(final.shape)}; a TorchRL rollout has the same shape in both."
            )
        obs = torch.cat([obs, final[-1:]])
    if obs.ndim == 0:
        raise InputError(f"episode {index}: {key!r} is a scalar, not a [T, ...] array of frames.")
    return obs


def _success_flags(
    episode: Mapping[str, Any] | TensorDictBase, key: str | None, num: int, index: int
) -> torch.Tensor | None:
    """Per-observation success flags ``[T]`` from ``key``, or ``None`` when there are none."""
    if key is None or key not in episode.keys():
        return None
    flags = _observations(episode, key, index)
    if flags.shape[0] != num or flags[0].numel() != 1:
        raise InputError(
            f"episode {index}: {key!r} must hold one success flag per observation ([T] or "
            f"[T, 1] with T = {num}), got shape {tuple(flags.shape)}."
        )
    return flags.reshape(num).bool()


def _episode_rows(
    obs: dict[str, torch.Tensor],
    latched: torch.Tensor,
    *,
    index: int,
    success: bool,
    task: int,
) -> TensorDict:
    """The ``L = T - 1`` rows of one episode in the layout of the generated datasets."""
    num_rows = latched.shape[0] - 1
    col = torch.zeros(num_rows, 1, dtype=torch.bool)
    last = col.clone()
    last[-1] = True
    steps = torch.arange(num_rows).unsqueeze(-1)

    def full(value, dtype):
        return torch.full((num_rows,), value, dtype=dtype)

    nxt = {k: v[1:] for k, v in obs.items()}
    nxt |= {
        "success": latched[1:],
        "done": last,
        "terminated": last & success,
        "truncated": last & (not success),
        "step_count": steps + 1,
        "task_id": full(task, torch.int64),
    }
    root = {k: v[:-1] for k, v in obs.items()}
    root |= {
        "success": latched[:-1],
        "done": col,
        "terminated": col.clone(),
        "truncated": col.clone(),
        "step_count": steps,
        "task_id": full(task, torch.int64),
        "episode": full(index, torch.int64),
        "seed": full(-1, torch.int64),  # no seed: the initial state was not ours to choose
        "episode_success": full(success, torch.bool),
        "episode_length": full(num_rows, torch.int64),
        "next": TensorDict(nxt, batch_size=[num_rows]),
    }
    return TensorDict(root, batch_size=[num_rows])


def write_action_free_dataset(
    episodes: Sequence[Mapping[str, Any] | TensorDictBase],
    path: str | os.PathLike,
    *,
    task: str,
    obs_keys: Sequence[str],
    kind: str = "action_free",
    success_key: str | None = "success",
    stop_at_success: bool = True,
    source: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes observation-only episodes as a CORE ``action_free`` (or ``failed``) dataset.

    Each episode is a mapping (``dict`` or TensorDict) of arrays (numpy, torch, lists) whose first
    dimension is time: ``T`` observations ``[T, *frame_shape]``. A TorchRL rollout (a TensorDict
    with a ``"next"`` entry, e.g. from ``env.rollout``) is read as its ``L + 1`` observations.
    Only ``obs_keys`` are kept (actions are never written). Floating arrays are stored as float32.

    Success labels: ``success_key`` names optional per-observation flags ``[T]`` (a rollout's
    ``"success"``). Without them, an episode's label is its ``kind``. With them, ``kind`` is
    checked: an ``action_free`` episode must reach success (and, with ``stop_at_success``, is cut
    at its first successful observation, so that its length is the time to the goal as in the
    generated demos: Stage I's time-to-goal target depends on it); a ``failed`` episode must not.

    The dataset is written atomically (a hidden temporary folder renamed into place), in the
    layout of the generated datasets: root = step ``t``, ``"next"`` = ``t + 1``, with
    ``"episode"``, ``"step_count"``, ``"task_id"``, ``"episode_success"``, ``"episode_length"``,
    ``"seed"`` (``-1``: unknown) and the done flags.

    Args:
        episodes: the episodes, in order; each needs ``T >= 2`` observations.
        path: the dataset folder to create (CORE's convention: ``<root>/<task>/<kind>``).

    Keyword Args:
        task: the Meta-World task the episodes show (any spelling
            :func:`~torchrl_core.envs.resolve_task_name` accepts).
        obs_keys: observation keys to keep, present in every episode, with the same frame shape
            in every episode.
        kind: ``"action_free"`` (successful demos) or ``"failed"`` (Stage I's hard negatives).
        success_key: key of the per-observation success flags, or ``None`` to ignore them.
        stop_at_success: cut successful episodes at their first successful observation.
        source: JSON-serialisable description of where the episodes come from (kept in the
            metadata under ``"source"``).
        overwrite: replace an existing torchrl_core dataset at ``path``.

    Returns:
        The dataset path; load it with :class:`~torchrl_core.data.DemoDataset`.

    Raises:
        ValueError: no episode, an unknown ``kind`` or task, empty ``obs_keys``, an episode with
            fewer than 2 observations, keys of different lengths within an episode, frame shapes
            that differ between episodes, non-finite values, a success label that contradicts
            ``kind``, or a ``source`` that is not JSON-serialisable.
        KeyError: an episode lacks one of ``obs_keys``.
        TypeError: an episode that is not a mapping, or values that are not numeric arrays.
        FileExistsError: ``path`` exists and ``overwrite`` is false (checked before any work).

    Examples:
        >>> import shutil, tempfile
        >>> import numpy as np
        >>> from torchrl_core.data import DemoDataset
        >>> rng = np.random.default_rng(0)
        >>> episodes = [{"state": rng.normal(size=(n, 18))} for n in (12, 9)]
        >>> folder = tempfile.mkdtemp()
        >>> path = write_action_free_dataset(
        ...     episodes, folder + "/drawer-open-v3/action_free",
        ...     task="drawer-open", obs_keys=["state"])
        >>> ds = DemoDataset(path)
        >>> ds.kind, ds.num_episodes, len(ds)  # 12 + 9 observations are 11 + 8 transitions
        ('action_free', 2, 19)
        >>> ds.episode(1)["next", "state"].shape, ds.episode(1)["episode_success"].all().item()
        (torch.Size([8, 18]), True)
        >>> shutil.rmtree(folder)
    """
    start = time.perf_counter()
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path} already exists; pass overwrite=True to replace it.")
    if kind not in _KINDS:
        raise InputError(
            f"kind must be one of {_KINDS} (robot demos carry actions: use the generator), "
            f"got {kind!r}."
        )
    name = resolve_task_name(task)
    if isinstance(obs_keys, str):
        obs_keys = [obs_keys]
    obs_keys = list(dict.fromkeys(obs_keys))
    if not obs_keys:
        raise InputError("obs_keys is empty: name the observation key(s) to keep.")
    reserved = sorted(set(obs_keys) & _RESERVED)
    if reserved:
        raise InputError(
            f"obs_keys {reserved} are names the dataset format uses for its own entries; rename "
            "those observations (e.g. 'state')."
        )
    if isinstance(episodes, (Mapping, TensorDictBase)):
        raise InputTypeError(
            "episodes must be a sequence of episodes (a list of dicts or TensorDicts), not one "
            "mapping; wrap a single episode in a list."
        )
    episodes = list(episodes)
    if not episodes:
        raise InputError("no episode to write: episodes is empty.")
    try:
        source_json = json.loads(json.dumps(dict(source or {})))
    except TypeError as err:
        raise InputError(f"source must be JSON-serialisable: {err}") from err

    rows, frame_shapes, cut = [], {}, 0
    for i, episode in enumerate(episodes):
        if not isinstance(episode, (Mapping, TensorDictBase)):
            raise InputTypeError(
                f"episode {i} is a {type(episode).__name__}; each episode must be a dict or "
                "TensorDict of [T, ...] arrays."
            )
        obs = {key: _observations(episode, key, i) for key in obs_keys}
        lengths = {key: v.shape[0] for key, v in obs.items()}
        if len(set(lengths.values())) != 1:
            raise InputError(
                f"episode {i}: observation keys have different lengths {lengths}; every key "
                "needs one frame per time step."
            )
        num = next(iter(lengths.values()))
        for key, value in obs.items():
            shape = tuple(value.shape[1:])
            expected = frame_shapes.setdefault(key, shape)
            if shape != expected:
                raise InputError(
                    f"episode {i}: {key!r} frames have shape {shape}, but episode 0's have "
                    f"{expected}; every episode needs the same frame shape (resample or pad "
                    "them first, e.g. the same number of points per cloud)."
                )
        flags = _success_flags(episode, success_key, num, i)
        success = kind == "action_free"
        if flags is not None:
            hits = torch.nonzero(flags).flatten()
            if success and not len(hits):
                raise InputError(
                    f"episode {i} never succeeds ({success_key!r} is false throughout) but "
                    "kind='action_free'; write failed episodes with kind='failed'."
                )
            if not success and len(hits):
                raise InputError(
                    f"episode {i} succeeds at observation {int(hits[0])} but kind='failed'; "
                    "write successful episodes with kind='action_free'."
                )
            if success and stop_at_success and int(hits[0]) + 1 < num:
                cut += num - int(hits[0]) - 1
                num = int(hits[0]) + 1
                obs = {k: v[:num] for k, v in obs.items()}
                flags = flags[:num]
            latched = torch.cummax(flags.int(), 0).values.bool()
        else:
            latched = torch.zeros(num, dtype=torch.bool)
            latched[-1] = success
        if num < 2:
            raise InputError(
                f"episode {i} has {num} observation(s); an episode needs at least 2 (one "
                "transition), and Stage I at least its terminal window (5 by default)."
            )
        rows.append(_episode_rows(obs, latched, index=i, success=success, task=task_id(name)))

    data = torch.cat(rows)
    starts, lengths = _episode_bounds(data["episode"])

    metadata = {
        "task": name,
        "task_id": task_id(name),
        "kind": kind,
        "num_episodes": len(rows),
        "num_steps": int(data.shape[0]),
        "episode_starts": starts,
        "episode_lengths": lengths,
        "observation": {
            "obs": obs_keys,
            "frame_shapes": {k: list(v) for k, v in frame_shapes.items()},
        },
        "demonstrator": {"kind": "external"},
        "source": source_json,
        "seeds": [],
        "rejected_seeds": [],
        "attempts": len(rows),
        "has_actions": False,
        "terminate_on_success": bool(stop_at_success and kind == "action_free"),
        "success_labels": "per_observation" if success_key else "kind",
        "observations_cut_after_success": cut,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "versions": package_versions(),
        "seconds": round(time.perf_counter() - start, 2),
    }
    return write_demo_dataset(path, data, metadata, overwrite=overwrite)


# --------------------------------------------------------------------------------------------
# LeRobot
# --------------------------------------------------------------------------------------------


def _read_parquet(path: Path, columns: Sequence[str]) -> dict[str, np.ndarray]:
    """Reads ``columns`` of a parquet file with pyarrow; list columns become stacked arrays."""
    try:
        import pyarrow.compute as pc
        import pyarrow.parquet as pq
    except ImportError as err:
        raise MissingDependencyError(
            "reading LeRobot parquet tables needs pyarrow, which is not installed: "
            "`pip install pyarrow`, or pass read_table= a function (path, columns) -> "
            "{column: array}."
        ) from err
    import pyarrow as pa

    present = set(pq.read_schema(path).names)
    names = [c for c in columns if c in present]  # absent columns are the caller's to report
    table = pq.read_table(path, columns=names)
    out = {}
    for name in names:
        column = table.column(name).combine_chunks()
        shape = []
        while (
            pa.types.is_list(column.type)
            or pa.types.is_large_list(column.type)
            or (pa.types.is_fixed_size_list(column.type))
        ):
            lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False)
            if len(lengths) and (lengths != lengths[0]).any():
                raise InputError(f"{path}: column {name!r} holds lists of different lengths.")
            shape.append(int(lengths[0]) if len(lengths) else 0)
            column = pc.list_flatten(column)
        out[name] = column.to_numpy(zero_copy_only=False).reshape(len(table), *shape)
    return out


def _lerobot_version(info: Mapping[str, Any], root: Path) -> str:
    version = str(info.get("codebase_version", ""))
    major = re.match(r"v?(\d+)", version)
    major = f"v{major.group(1)}" if major else None
    if major not in LEROBOT_VERSIONS:
        raise InputError(
            f"{root}: unknown LeRobot layout (codebase_version {version or None!r} in "
            f"meta/info.json); this reader knows versions {', '.join(LEROBOT_VERSIONS)}.x."
        )
    return major


def _data_files(root: Path, template: str) -> list[Path]:
    """The files matching an ``info.json`` path template (``{...}`` fields are wildcards)."""
    pattern = re.sub(r"\{[^}]*\}", "*", template)
    return sorted(p for p in root.glob(pattern) if p.is_file())


def load_lerobot_episodes(
    root: str | os.PathLike,
    *,
    keys: Mapping[str, str] | Sequence[str] = ("observation.state",),
    success_key: str | None = "next.success",
    task_index: int | None = None,
    episodes: Sequence[int] | None = None,
    read_table: TableReader | None = None,
) -> list[dict[str, torch.Tensor]]:
    """Reads the episodes of a dataset in LeRobot's layout, for :func:`write_action_free_dataset`.

    Reads ``meta/info.json`` (``codebase_version`` 2.x or 3.x, and its ``data_path`` template)
    and every data table it points to (``data/chunk-000/episode_000000.parquet`` in 2.x,
    ``data/chunk-000/file-000.parquet`` holding several episodes in 3.x). Rows are grouped by
    ``episode_index`` and ordered by ``frame_index``; the frames of an episode must be
    ``0 .. T - 1`` exactly. LeRobot itself is not needed; videos are not read (only table
    columns, e.g. ``observation.state`` or a point-cloud column).

    Success: LeRobot's ``next.success`` of frame ``i`` says that the step *from* frame ``i``
    succeeded, so the observation that shows it is frame ``i + 1``. The returned per-frame
    ``"success"`` is that shifted flag; a success on an episode's last step (whose resulting
    observation is not stored) marks the last frame. A success column without the ``next.``
    prefix is taken as per-frame already. Without the column, no ``"success"`` is returned.

    Args:
        root: the dataset folder (holding ``meta/`` and ``data/``).

    Keyword Args:
        keys: the columns to read, or a mapping ``{column: new name}`` to rename them (e.g.
            ``{"observation.state": "state"}``: CORE's encoders read ``"state"`` or
            ``"point_cloud"``; names with dots are awkward as TensorDict keys).
        success_key: the success column (``None`` to skip it; a missing column is skipped).
        task_index: keep only the rows of this ``task_index`` (LeRobot datasets may hold several
            tasks; a CORE dataset holds one).
        episodes: keep only these ``episode_index`` values, in this order.
        read_table: ``(path, columns) -> {column: array [rows, ...]}``; default: pyarrow's
            parquet reader (imported only here).

    Returns:
        One dict per episode: each key's ``[T, ...]`` tensor, ``"success"`` ``[T]`` (bool) when
        available, and ``"episode_index"`` (the source episode, a 0-d tensor).

    Raises:
        FileNotFoundError: no ``meta/info.json`` or no data table under ``root``.
        ValueError: an unknown layout version, duplicate or missing frames in an episode, or
            columns of different lengths.
        KeyError: a requested column (or ``episode_index`` / ``frame_index`` / ``task_index``)
            is not in the tables; a requested episode is not in the dataset.
        ImportError: parquet tables and no pyarrow (the message says what to install).

    Examples:
        A two-episode dataset in the 2.1 layout, its tables stored as ``.npz`` (``info.json``'s
        ``data_path`` says so) and read by a small reader; real LeRobot tables are parquet,
        which the default reader handles:

        >>> import json, shutil, tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> root = Path(tempfile.mkdtemp())
        >>> (root / "data" / "chunk-000").mkdir(parents=True)
        >>> (root / "meta").mkdir()
        >>> info = {"codebase_version": "v2.1",
        ...         "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.npz"}
        >>> _ = (root / "meta" / "info.json").write_text(json.dumps(info))
        >>> for e, n in enumerate((6, 4)):
        ...     np.savez(root / f"data/chunk-000/episode_{e:06d}.npz", episode_index=np.full(n, e),
        ...              frame_index=np.arange(n), **{"observation.state": np.zeros((n, 18)),
        ...                                           "next.success": np.arange(n) == n - 2})
        >>> def read_npz(path, columns):
        ...     with np.load(path) as table:
        ...         return {c: table[c] for c in columns if c in table}
        >>> eps = load_lerobot_episodes(root, keys={"observation.state": "state"},
        ...                             read_table=read_npz)
        >>> [tuple(e["state"].shape) for e in eps], eps[0]["success"].tolist()
        ([(6, 18), (4, 18)], [False, False, False, False, False, True])
        >>> path = write_action_free_dataset(eps, root / "core" / "drawer-open-v3" / "action_free",
        ...                                  task="drawer-open", obs_keys=["state"])
        >>> shutil.rmtree(root)
    """
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise InputFileNotFoundError(
            f"{root} is not a LeRobot dataset: it has no meta/info.json (the layout is "
            "meta/info.json + data/chunk-*/*.parquet)."
        )
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as err:
        raise InputError(f"{info_path} is not valid JSON: {err}") from err
    version = _lerobot_version(info, root)
    template = info.get("data_path") or _DEFAULT_DATA_PATH[version]
    files = _data_files(root, template)
    if not files:
        raise InputFileNotFoundError(
            f"{root}: no data table matches meta/info.json's data_path {template!r}."
        )
    renames = dict(keys) if isinstance(keys, Mapping) else {k: k for k in keys}
    if not renames:
        raise InputError("keys is empty: name the column(s) to read, e.g. 'observation.state'.")
    features = info.get("features", {})
    known = set(features) if isinstance(features, Mapping) else set()
    wanted = ["episode_index", "frame_index", *renames]
    if task_index is not None:
        wanted.append("task_index")
    if success_key is not None and (not known or success_key in known):
        wanted.append(success_key)
    if known:
        missing = [c for c in wanted if c not in known and c != success_key]
        if missing:
            raise UnknownKeyError(
                f"{root}: column(s) {missing} are not in meta/info.json's features {sorted(known)}."
            )
    reader = read_table or _read_parquet
    columns: dict[str, list[np.ndarray]] = {c: [] for c in wanted}
    for file in files:
        table = reader(file, wanted)
        absent = [c for c in wanted if c not in table]
        if absent == [success_key]:
            wanted.remove(success_key)
            columns.pop(success_key)
        elif absent:
            raise UnknownKeyError(
                f"{file}: column(s) {absent} are missing (it has {sorted(table)})."
            )
        sizes = {c: len(table[c]) for c in wanted}
        if len(set(sizes.values())) != 1:
            raise InputError(f"{file}: columns of different lengths {sizes}.")
        for c in wanted:
            columns[c].append(np.asarray(table[c]))
    data = {c: np.concatenate(v) for c, v in columns.items()}
    ep_index = data["episode_index"].reshape(-1).astype(np.int64)
    frame = data["frame_index"].reshape(-1).astype(np.int64)
    keep = np.ones_like(ep_index, dtype=bool)
    if task_index is not None:
        keep &= data["task_index"].reshape(-1) == task_index
    present = list(dict.fromkeys(ep_index[keep].tolist()))
    if episodes is None:
        chosen = sorted(present)
    else:
        chosen = [int(e) for e in episodes]
        absent = [e for e in chosen if e not in set(present)]
        if absent:
            raise UnknownKeyError(
                f"{root}: episode(s) {absent} are not in the dataset"
                + (f" for task_index {task_index}" if task_index is not None else "")
                + f" (it has {len(present)} episodes: {present[:10]}...)."
            )
    out = []
    for e in chosen:
        rows = np.nonzero(keep & (ep_index == e))[0]
        rows = rows[np.argsort(frame[rows], kind="stable")]
        frames = frame[rows]
        if not np.array_equal(frames, np.arange(len(rows))):
            raise InputError(
                f"{root}: episode {e} has frame_index values {frames[:8].tolist()}... instead of "
                f"0 .. {len(rows) - 1} (duplicate or missing frames)."
            )
        episode: dict[str, torch.Tensor] = {
            new: torch.as_tensor(np.ascontiguousarray(data[col][rows]))
            for col, new in renames.items()
        }
        if success_key in data:
            flags = torch.as_tensor(data[success_key][rows].reshape(len(rows), -1)[:, 0]).bool()
            if success_key.startswith("next."):
                shifted = torch.zeros_like(flags)
                shifted[1:] = flags[:-1]
                shifted[-1] |= flags[-1]
                flags = shifted
            episode["success"] = flags
        episode["episode_index"] = torch.tensor(e)
        out.append(episode)
    return out
