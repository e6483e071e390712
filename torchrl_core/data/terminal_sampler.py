"""Stage-I samples: terminal anchors, positives and negatives, and auxiliary-head targets.

CORE's Stage I (paper, Sec. "Stage I", equations 1-3) contrasts observations from the *terminal
windows* of successful demos (the last ``w`` observations) against negatives from three sources:
non-terminal observations, terminal observations of failed demos, and successful terminal
observations of other tasks. This module turns demo datasets into that form, TorchRL-style:

1. :func:`build_outcome_frames` flattens datasets into one ``[F]`` TensorDict of observations
   (every observation of every episode, the final one included) with their labels;
2. :class:`TerminalContrastiveSampler` is a TorchRL :class:`~torchrl.data.replay_buffers.Sampler`
   over that storage: each sample is a row of ``2 + M + 1`` frame indices (anchor, positive,
   ``M`` negatives, one step for the auxiliary heads);
3. :class:`ContrastiveBatchTransform` splits the gathered ``[B, 2 + M + 1]`` frames into the keys
   the Stage-I losses read: ``("anchor", key)``, ``("positive", key)``, ``("negatives", key)``
   ``[B, M, ...]``, ``"task_id"``, ``("step", key)``, ``"time_to_goal"``, ``"ttg_valid"``,
   ``"is_terminal"``.

:func:`make_terminal_contrastive_buffer` assembles the three into a plain TorchRL
:class:`~torchrl.data.ReplayBuffer`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.data.replay_buffers import Sampler, Storage, TensorStorage
from torchrl.envs.transforms import Transform

from torchrl_core._validation import check_int, check_nested_key, check_tensor
from torchrl_core.data.dataset import DemoDataset
from torchrl_core.errors import InputError, InputTypeError, RunError, UnknownKeyError

__all__ = [
    "DEFAULT_TERMINAL_WINDOW",
    "NEGATIVE_SOURCES",
    "ContrastiveBatchTransform",
    "TerminalContrastiveSampler",
    "build_outcome_frames",
    "make_terminal_contrastive_buffer",
]

DEFAULT_TERMINAL_WINDOW = 5
"""Default ``w``: the last 5 observations of a successful demo are its terminal window. The paper
leaves ``w`` unspecified; with demos that stop at the first success (~90 observations on
drawer-open), 5 frames span the last ~5% of the motion, where the outcome is already reached."""

NEGATIVE_SOURCES = ("non_terminal", "failed_terminal", "other_task_terminal")
"""Where negatives come from (paper): non-terminal observations of the anchor's task, terminal
observations of its failed demos, successful terminal observations of other tasks."""

# Frame categories.
_TERMINAL, _NON_TERMINAL, _FAILED_TERMINAL = 0, 1, 2


def _episode_observations(episode: TensorDictBase, obs_key: NestedKey) -> torch.Tensor:
    """The ``L + 1`` observations of an ``L``-row episode: each row's, then the final ``next``."""
    obs = episode.get(obs_key)
    final = episode.get(("next", *((obs_key,) if isinstance(obs_key, str) else obs_key)))[-1:]
    return torch.cat([obs, final])


def build_outcome_frames(
    datasets: Sequence[DemoDataset | TensorDictBase],
    obs_key: NestedKey = "point_cloud",
    *,
    window: int = DEFAULT_TERMINAL_WINDOW,
    num_points: int | None = None,
) -> TensorDict:
    """Every observation of every episode of ``datasets``, with the Stage-I labels.

    With ``T`` the number of observations of an episode and ``s = 0 .. T - 1`` their index
    (the paper's ``t = s + 1``), equation 3 gives ``time_to_goal = (T - 1 - s) / (T - 1)``
    (defined for successful demos only: ``ttg_valid``) and ``is_terminal = success and
    s >= T - w``.

    Args:
        datasets: :class:`DemoDataset` s (or their ``data``), typically the action-free and failed
            demos of one or many tasks. Actions are never read.
        obs_key: the observation to encode (``"point_cloud"``, ``"state"``, ...).
        window: ``w``, the terminal window length.
        num_points: keep the first ``num_points`` points of each ``[N, 3]`` cloud. Farthest point
            sampling picks points in order, so this prefix *is* the ``num_points``-point FPS
            cloud (cheaper CPU-scale training from 512-point datasets).

    Returns:
        A ``[F]`` TensorDict with ``obs_key``, ``"task_id"``, ``"episode_uid"`` (unique over
        datasets), ``"frame_index"`` (``s``), ``"num_frames"`` (``T``), ``"episode_success"``,
        ``"is_terminal"``, ``"time_to_goal"``, ``"ttg_valid"`` and ``"category"`` (0 terminal of a
        success, 1 non-terminal, 2 terminal of a failure).

    Raises:
        ValueError: ``window`` < 1 or longer than an episode; no dataset; a dataset that is
            empty or not ``[num_steps]``; observations of different shapes across datasets.
        KeyError: a dataset without ``obs_key``, ``("next", obs_key)``, ``"episode"``,
            ``"task_id"`` or ``"episode_success"``.
        TypeError: ``datasets`` is not a sequence of DemoDatasets / TensorDicts; a bad
            ``obs_key``.

    Examples:
        A successful and a failed demo of 4 steps each (5 observations each, the final
        ``("next", "state")`` included), with a terminal window of ``w = 2``:

        >>> import torch
        >>> from tensordict import TensorDict
        >>> def demo(episode, success, num_steps=4, task=18):  # observation = time index
        ...     obs = torch.arange(num_steps + 1.0).unsqueeze(-1)
        ...     return TensorDict({"state": obs[:-1], "next": {"state": obs[1:]},
        ...                        "episode": torch.full((num_steps,), episode),
        ...                        "task_id": torch.full((num_steps,), task),
        ...                        "episode_success": torch.full((num_steps,), success)},
        ...                       batch_size=[num_steps])
        >>> frames = build_outcome_frames([torch.cat([demo(0, True), demo(1, False)])], "state",
        ...                               window=2)
        >>> frames.shape
        torch.Size([10])
        >>> frames["category"]  # 0 terminal of a success, 1 non-terminal, 2 terminal of a failure
        tensor([1, 1, 1, 0, 0, 1, 1, 1, 2, 2])
        >>> frames["time_to_goal"][:5].squeeze(-1)  # equation 3, successful demo
        tensor([1.0000, 0.7500, 0.5000, 0.2500, 0.0000])
        >>> frames["ttg_valid"].squeeze(-1).tolist() == [True] * 5 + [False] * 5
        True
    """
    check_int(window, "window (w)", minimum=1)
    datasets = _check_datasets(datasets)
    if num_points is not None:
        check_int(num_points, "num_points", minimum=1)
    check_nested_key(obs_key, "obs_key", owner="build_outcome_frames")
    chunks = []
    uid = 0
    for index, ds in enumerate(datasets):
        data = _check_demo_data(ds, index, obs_key)
        _, counts = torch.unique_consecutive(data["episode"], return_counts=True)
        for episode in data.split(counts.tolist()):
            obs = _episode_observations(episode, obs_key)
            if num_points is not None:
                if obs.ndim != 3:
                    raise InputError(
                        f"num_points applies to [T, N, 3] point clouds, not {obs_key!r}."
                    )
                obs = obs[:, :num_points].clone()
            num = obs.shape[0]
            if window > num:
                raise InputError(
                    f"window w={window} is longer than an episode of {num} observations "
                    f"(task_id {int(episode['task_id'][0])}); choose w <= {num}."
                )
            success = bool(episode["episode_success"][0])
            s = torch.arange(num)
            in_window = s >= num - window
            category = torch.where(
                in_window,
                torch.tensor(_TERMINAL if success else _FAILED_TERMINAL),
                torch.tensor(_NON_TERMINAL),
            )
            ttg = (num - 1 - s).float() / max(num - 1, 1)
            chunks.append(
                TensorDict(
                    {
                        obs_key: obs,
                        "task_id": episode["task_id"][:1].expand(num).clone(),
                        "episode_uid": torch.full((num,), uid),
                        "frame_index": s,
                        "num_frames": torch.full((num,), num),
                        "episode_success": torch.full((num,), success),
                        "is_terminal": (in_window & success).float().unsqueeze(-1),
                        "time_to_goal": ttg.unsqueeze(-1),
                        "ttg_valid": torch.full((num, 1), success),
                        "category": category,
                    },
                    batch_size=[num],
                )
            )
            uid += 1
    shapes = {tuple(c.get(obs_key).shape[1:]) for c in chunks}
    if len(shapes) > 1:
        raise InputError(
            f"the datasets' {obs_key!r} observations differ in shape: {sorted(shapes)}; "
            "Stage I needs one observation shape (same obs settings, same num_points)."
        )
    return torch.cat(chunks)


_FRAME_KEYS = ("episode", "task_id", "episode_success")


def _check_datasets(datasets: Any) -> list:
    """``datasets`` as a non-empty list of DemoDatasets / TensorDicts (clear errors otherwise)."""
    if isinstance(datasets, (DemoDataset, TensorDictBase)):
        raise InputTypeError(
            f"datasets must be a sequence of DemoDataset or TensorDict, got one "
            f"{type(datasets).__name__}: wrap it in a list, [dataset]."
        )
    if isinstance(datasets, (str, bytes)) or not isinstance(datasets, Sequence):
        raise InputTypeError(
            "datasets must be a sequence of DemoDataset or TensorDict, got "
            f"{type(datasets).__name__} ({datasets!r:.60})."
        )
    if not datasets:
        raise InputError("build_outcome_frames needs at least one dataset.")
    return list(datasets)


def _check_demo_data(ds: Any, index: int, obs_key: NestedKey) -> TensorDictBase:
    """The steps of dataset ``index``, checked for what :func:`build_outcome_frames` reads."""
    if not isinstance(ds, (DemoDataset, TensorDictBase)):
        raise InputTypeError(
            f"datasets[{index}] must be a DemoDataset or a TensorDict, got {type(ds).__name__}."
        )
    data = ds.data if isinstance(ds, DemoDataset) else ds
    where = f"datasets[{index}]" + (f" ({ds.root})" if isinstance(ds, DemoDataset) else "")
    if obs_key not in data.keys(True):
        raise UnknownKeyError(
            f"Observation key {obs_key!r} is not in the dataset "
            f"{getattr(ds, 'root', '')} (it has {sorted(map(str, data.keys()))}); pass obs_key=."
        )
    next_key = ("next", *((obs_key,) if isinstance(obs_key, str) else obs_key))
    missing = [k for k in (*_FRAME_KEYS, next_key) if k not in data.keys(True)]
    if missing:
        raise UnknownKeyError(
            f"{where} lacks {missing}: Stage I reads {list(_FRAME_KEYS)} and {next_key!r} (the "
            "final observation of each episode), as written by torchrl_core.data."
        )
    if data.batch_dims != 1 or data.shape[0] == 0:
        raise InputError(
            f"{where} must hold steps along one batch dimension [num_steps > 0], got batch size "
            f"{tuple(data.batch_size)}."
        )
    for key in (*_FRAME_KEYS, obs_key, next_key):
        check_tensor(data.get(key), f"{where}[{key!r}]")
    for key in ("episode", "task_id"):
        value = data.get(key)
        if value.shape != data.shape or value.dtype == torch.bool or value.is_complex():
            raise InputError(
                f"{where}: {key!r} must be one integer per step, shape {tuple(data.shape)}, got "
                f"shape {tuple(value.shape)} and dtype {value.dtype}."
            )
    return data


class TerminalContrastiveSampler(Sampler):
    """Draws Stage-I index rows ``[anchor, positive, M negatives, K steps]`` over outcome frames.

    Per sample: a task (uniformly among tasks with successful demos), an anchor in one of its
    successful terminal windows, a positive in another demo's terminal window when the task has
    more than one successful demo (the same demo's otherwise), ``M`` negatives, and one frame of
    any kind for the auxiliary heads. Negatives never come from a successful terminal window of the
    anchor's own task. Each negative's source is drawn by ``negative_mix`` among the sources
    available for that task (the paper: without failed demos, only the two others); the drawn
    sources are recorded per sample (``"negative_source"``) and counted in :attr:`source_counts`.

    Args:
        frames: the output of :func:`build_outcome_frames`.

    Keyword Args:
        num_negatives: ``M``, negatives per anchor.
        negative_mix: relative weight of each of :data:`NEGATIVE_SOURCES`; default
            ``{"non_terminal": 0.5, "failed_terminal": 0.25, "other_task_terminal": 0.25}``.
        num_step_frames: ``K``, frames of any kind per sample for the auxiliary heads.
        seed: seed of the sampler's own generator (its state is in :meth:`state_dict`).

    Raises:
        ValueError: no successful demo, an unknown source, or ``M`` larger than the negatives
            available to some task.
        TypeError: ``frames`` that are not outcome frames, a ``negative_mix`` that is not a
            mapping of finite numbers, a ``seed`` that is not an int.
        KeyError: frames without ``"category"``, ``"task_id"`` or ``"episode_uid"``.

    Examples:
        One task with a successful and a failed demo (see :func:`build_outcome_frames`); the
        sampler in a plain TorchRL replay buffer over the frames:

        >>> import torch
        >>> from tensordict import TensorDict
        >>> def demo(episode, success, num_steps=4, task=18):  # observation = time index
        ...     obs = torch.arange(num_steps + 1.0).unsqueeze(-1)
        ...     return TensorDict({"state": obs[:-1], "next": {"state": obs[1:]},
        ...                        "episode": torch.full((num_steps,), episode),
        ...                        "task_id": torch.full((num_steps,), task),
        ...                        "episode_success": torch.full((num_steps,), success)},
        ...                       batch_size=[num_steps])
        >>> from torchrl.data import ReplayBuffer, TensorStorage
        >>> frames = build_outcome_frames([torch.cat([demo(0, True), demo(1, False)])], "state",
        ...                               window=2)
        >>> sampler = TerminalContrastiveSampler(frames, num_negatives=4, seed=0)
        >>> rb = ReplayBuffer(storage=TensorStorage(frames), sampler=sampler, batch_size=8)
        >>> rows, info = rb.sample(return_info=True)
        >>> rows.shape  # [anchor, positive, M negatives, K step frames]
        torch.Size([8, 7])
        >>> bool((rows["category"][:, :2] == 0).all())  # anchors, positives: terminal windows
        True
        >>> bool((rows["category"][:, 2:6] != 0).all())  # negatives: never one of them
        True
        >>> info["negative_source"].shape
        torch.Size([8, 4])

        Asking for more negatives than a task has is an error:

        >>> TerminalContrastiveSampler(frames, num_negatives=9)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: num_negatives M=9 is larger than the 8 negatives available to task_id 18 ...
    """

    def __init__(
        self,
        frames: TensorDictBase,
        *,
        num_negatives: int = 16,
        negative_mix: Mapping[str, float] | None = None,
        num_step_frames: int = 1,
        seed: int = 0,
    ) -> None:
        if (
            isinstance(num_step_frames, bool)
            or not isinstance(num_step_frames, int)
            or num_step_frames < 1
        ):
            raise InputError(
                f"num_step_frames must be a positive integer, got {num_step_frames!r}."
            )
        self.num_step_frames = num_step_frames
        if negative_mix is not None and not isinstance(negative_mix, Mapping):
            raise InputTypeError(
                "negative_mix must be a mapping {source: weight} over "
                f"{NEGATIVE_SOURCES}, got {type(negative_mix).__name__}."
            )
        mix = dict(
            negative_mix
            or {"non_terminal": 0.5, "failed_terminal": 0.25, "other_task_terminal": 0.25}
        )
        unknown = set(mix) - set(NEGATIVE_SOURCES)
        if unknown:
            raise InputError(
                f"Unknown negative source(s) {sorted(unknown, key=repr)}; accepted: "
                f"{NEGATIVE_SOURCES}."
            )
        if not all(
            isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w)
            for w in mix.values()
        ):
            raise InputTypeError(f"negative_mix weights must be finite numbers, got {mix}.")
        if any(w < 0 for w in mix.values()) or not any(w > 0 for w in mix.values()):
            raise InputError(f"negative_mix weights must be >= 0 with one > 0, got {mix}.")
        if (
            isinstance(num_negatives, bool)
            or not isinstance(num_negatives, int)
            or num_negatives < 1
        ):
            raise InputError(
                f"num_negatives (M) must be a positive integer, got {num_negatives!r}."
            )
        self.num_negatives = num_negatives
        self.negative_mix = {s: float(mix.get(s, 0.0)) for s in NEGATIVE_SOURCES}
        seed = check_int(
            seed, "seed", minimum=-(2**63), maximum=2**64 - 1, owner=type(self).__name__
        )
        self._generator = torch.Generator().manual_seed(seed)
        self._index_frames(frames)
        self.source_counts = torch.zeros(len(NEGATIVE_SOURCES), dtype=torch.long)

    def _index_frames(self, frames: TensorDictBase) -> None:
        if not isinstance(frames, TensorDictBase) or frames.batch_dims != 1:
            raise InputTypeError(
                "frames must be the [F] TensorDict of build_outcome_frames, got "
                f"{type(frames).__name__} {tuple(getattr(frames, 'shape', ()))}."
            )
        missing = [k for k in ("category", "task_id", "episode_uid") if k not in frames.keys()]
        if missing:
            raise UnknownKeyError(
                f"frames lack {missing}: build them with build_outcome_frames (it has "
                f"{sorted(map(str, frames.keys()))})."
            )
        category, task, uid = frames["category"], frames["task_id"], frames["episode_uid"]
        terminal = category == _TERMINAL
        self.tasks = sorted(int(t) for t in task[terminal].unique())
        if not self.tasks:
            raise InputError(
                "No successful demo among the datasets: Stage I needs successful terminal "
                "windows for its anchors and positives."
            )
        self._terminal = {t: torch.nonzero(terminal & (task == t)).squeeze(-1) for t in self.tasks}
        self._terminal_uid = {t: uid[i] for t, i in self._terminal.items()}
        self._sources: dict[int, list[torch.Tensor]] = {}
        for t in self.tasks:
            pools = [
                torch.nonzero((category == _NON_TERMINAL) & (task == t)).squeeze(-1),
                torch.nonzero((category == _FAILED_TERMINAL) & (task == t)).squeeze(-1),
                torch.nonzero(terminal & (task != t)).squeeze(-1),
            ]
            available = sum(
                len(p) for p, w in zip(pools, self.negative_mix.values(), strict=True) if w > 0
            )
            if available < self.num_negatives:
                raise InputError(
                    f"num_negatives M={self.num_negatives} is larger than the {available} negatives "
                    f"available to task_id {t} with mix {self.negative_mix}; lower M or add demos "
                    "(failed demos, other tasks)."
                )
            self._sources[t] = pools
        self._num_frames = frames.shape[0]

    def mix_report(self) -> dict[str, float]:
        """Fraction of the negatives drawn so far from each source."""
        total = max(int(self.source_counts.sum()), 1)
        return {
            s: int(c) / total for s, c in zip(NEGATIVE_SOURCES, self.source_counts, strict=True)
        }

    def _draw(self, pool: torch.Tensor, n: int) -> torch.Tensor:
        return pool[torch.randint(len(pool), (n,), generator=self._generator)]

    def _sample_one(self, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        g = self._generator
        terminal, uids = self._terminal[t], self._terminal_uid[t]
        anchor_pos = int(torch.randint(len(terminal), (1,), generator=g))
        others = uids != uids[anchor_pos]
        positive = self._draw(terminal[others] if others.any() else terminal, 1)
        pools = self._sources[t]
        weights = torch.tensor(
            [w if len(p) else 0.0 for p, w in zip(pools, self.negative_mix.values(), strict=True)]
        )
        sources = torch.multinomial(weights, self.num_negatives, replacement=True, generator=g)
        negatives = torch.empty(self.num_negatives, dtype=torch.long)
        for s in sources.unique().tolist():
            where = sources == s
            negatives[where] = self._draw(pools[s], int(where.sum()))
        step = torch.randint(self._num_frames, (self.num_step_frames,), generator=g)
        row = torch.cat([terminal[anchor_pos : anchor_pos + 1], positive, negatives, step])
        return row, sources

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        check_int(batch_size, "batch_size", minimum=1, owner=type(self).__name__)
        if len(storage) != self._num_frames:
            raise RunError(
                f"The storage holds {len(storage)} frames but the sampler indexed {self._num_frames}: "
                "build both from the same build_outcome_frames output."
            )
        tasks = torch.tensor(self.tasks)[
            torch.randint(len(self.tasks), (batch_size,), generator=self._generator)
        ]
        rows, sources = zip(*(self._sample_one(int(t)) for t in tasks), strict=True)
        sources = torch.stack(sources)
        self.source_counts += torch.bincount(sources.flatten(), minlength=len(NEGATIVE_SOURCES))
        return torch.stack(rows), {"negative_source": sources}

    def _empty(self) -> None:
        self.source_counts.zero_()

    def state_dict(self) -> dict[str, Any]:
        return {
            "generator": self._generator.get_state(),
            "source_counts": self.source_counts.clone(),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._generator.set_state(state_dict["generator"])
        self.source_counts = state_dict["source_counts"].clone()

    def dumps(self, path) -> None:
        torch.save(self.state_dict(), f"{path}/terminal_sampler.pt")

    def loads(self, path) -> None:
        self.load_state_dict(torch.load(f"{path}/terminal_sampler.pt"))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(tasks={len(self.tasks)}, num_negatives={self.num_negatives}, "
            f"negative_mix={self.negative_mix})"
        )


class ContrastiveBatchTransform(Transform):
    """Splits gathered ``[B, 2 + M + K]`` outcome frames into the Stage-I loss keys.

    Output: ``("anchor", key)``, ``("positive", key)`` ``[B, ...]``, ``("negatives", key)``
    ``[B, M, ...]``, ``"task_id"`` ``[B]``, ``("step", key)``, ``"time_to_goal"``, ``"ttg_valid"``,
    ``"is_terminal"`` ``[B, 1]`` (``[B, K, ...]`` and ``[B, K, 1]`` when ``num_step_frames`` K > 1). (The source of each negative is in the sample info:
    ``rb.sample(return_info=True)[1]["negative_source"]``.)

    Args:
        obs_key: the observation key of the frames.
        num_step_frames: ``K``, the step frames at the end of each row (as in the sampler).

    Examples:
        Two gathered rows of ``2 + M + K`` frames with ``M = 2`` negatives and ``K = 1``:

        >>> import torch
        >>> from tensordict import TensorDict
        >>> rows = TensorDict({"state": torch.randn(2, 5, 3),
        ...                    "task_id": torch.full((2, 5), 18),
        ...                    "time_to_goal": torch.rand(2, 5, 1),
        ...                    "ttg_valid": torch.ones(2, 5, 1, dtype=torch.bool),
        ...                    "is_terminal": torch.zeros(2, 5, 1)}, batch_size=[2, 5])
        >>> batch = ContrastiveBatchTransform("state")(rows)
        >>> batch["anchor", "state"].shape, batch["negatives", "state"].shape
        (torch.Size([2, 3]), torch.Size([2, 2, 3]))
        >>> torch.equal(batch["step", "state"], rows["state"][:, -1]), batch["task_id"].tolist()
        (True, [18, 18])
    """

    def __init__(self, obs_key: NestedKey = "point_cloud", num_step_frames: int = 1) -> None:
        super().__init__(in_keys=[obs_key], out_keys=[])
        self.obs_key = obs_key
        self.num_step_frames = num_step_frames

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        key, k = self.obs_key, self.num_step_frames
        obs = tensordict.get(key)
        step = tensordict[:, -1] if k == 1 else tensordict[:, -k:]
        out = TensorDict(
            {
                ("anchor", key): obs[:, 0],
                ("positive", key): obs[:, 1],
                ("negatives", key): obs[:, 2:-k],
                "task_id": tensordict.get("task_id")[:, 0],
                ("step", key): step.get(key),
                "time_to_goal": step.get("time_to_goal"),
                "ttg_valid": step.get("ttg_valid"),
                "is_terminal": step.get("is_terminal"),
            },
            batch_size=tensordict.shape[:1],
        )
        return out


def make_terminal_contrastive_buffer(
    datasets: Sequence[DemoDataset | TensorDictBase],
    *,
    obs_key: NestedKey = "point_cloud",
    batch_size: int = 64,
    window: int = DEFAULT_TERMINAL_WINDOW,
    num_negatives: int = 16,
    negative_mix: Mapping[str, float] | None = None,
    num_points: int | None = None,
    num_step_frames: int = 1,
    seed: int = 0,
) -> ReplayBuffer:
    """A TorchRL replay buffer yielding Stage-I batches from demo datasets.

    Examples:
        With :class:`~torchrl_core.data.DemoDataset` s (e.g. the action-free and failed demos of
        a task) or, as here, in-memory episodes in the same layout:

        >>> import torch
        >>> from tensordict import TensorDict
        >>> def demo(episode, success, num_steps=4, task=18):  # observation = [time index, 0]
        ...     obs = torch.stack([torch.arange(num_steps + 1.0), torch.zeros(num_steps + 1)], -1)
        ...     return TensorDict({"state": obs[:-1], "next": {"state": obs[1:]},
        ...                        "episode": torch.full((num_steps,), episode),
        ...                        "task_id": torch.full((num_steps,), task),
        ...                        "episode_success": torch.full((num_steps,), success)},
        ...                       batch_size=[num_steps])
        >>> demos = torch.cat([demo(0, True), demo(1, False)])
        >>> rb = make_terminal_contrastive_buffer([demos], obs_key="state", window=2,
        ...                                       batch_size=32, num_negatives=4)
        >>> batch = rb.sample()
        >>> batch["anchor", "state"].shape, batch["negatives", "state"].shape
        (torch.Size([32, 2]), torch.Size([32, 4, 2]))
        >>> bool((batch["anchor", "state"][:, 0] >= 3).all())  # the last w = 2 observations
        True
    """
    check_int(batch_size, "batch_size", minimum=1, owner="make_terminal_contrastive_buffer")
    frames = build_outcome_frames(datasets, obs_key, window=window, num_points=num_points)
    sampler = TerminalContrastiveSampler(
        frames,
        num_negatives=num_negatives,
        negative_mix=negative_mix,
        num_step_frames=num_step_frames,
        seed=seed,
    )
    return ReplayBuffer(
        storage=TensorStorage(frames),
        sampler=sampler,
        batch_size=batch_size,
        transform=ContrastiveBatchTransform(obs_key, num_step_frames),
    )
