"""``z_goal``: the task's goal vector as a TorchRL transform (CORE Stage III, and its ablations)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from torchrl_core._validation import check_int, check_nested_key, check_tensor, integer_ids
from torchrl_core.errors import InputError, InputTypeError, UnknownKeyError
from torchrl_core.transforms._utils import (
    describe_task_ids,
    missing_key_error,
    per_entry,
    reset_mask,
    task_table,
)

__all__ = ["GOAL_MODES", "GoalPrototypeTransform", "GoalTableTransform"]

GOAL_MODES: tuple[str, ...] = ("prototype", "random")
_MASK64 = (1 << 64) - 1


class GoalTableTransform(Transform):
    """Base of the goal transforms: writes one ``[D]`` goal vector per task into ``out_key``.

    It holds a table of goal vectors, one row per task id (buffers ``table`` ``[K, D]`` and
    ``task_ids`` ``[K]``, so ``state_dict`` and ``.to(device)`` cover them). Each entry of a
    tensordict gets the row of its task, read from ``task_id_key``; a table built without task
    ids (``task_ids`` empty) serves every entry with its single row, and a one-row table serves
    entries that carry no task id.

    In an env, the goal is written at every reset and step and registered in the observation
    spec as ``Unbounded([*batch, D], float32)``. Goals are put on the tensordict's device or,
    for a tensordict without device, on the device of its task ids (the table's device when
    there are none). As a replay-buffer transform (sample time, or
    write time with ``invert=True``) the root and, when present, the ``"next"`` entry get it.

    ``mode="random"`` replaces the goal by a random unit vector of the same size, drawn per
    episode (the paper's "Random z_goal" ablation, Table 3): see :class:`GoalPrototypeTransform`.

    Args:
        table: ``[K, D]`` goal vectors, finite.
        task_ids: the task id of each row (``K`` ints), or ``None`` for one goal for every task
            (then the table must have a single row, ``[1, D]``).

    Keyword Args:
        out_key, task_id_key, mode, seed, episode_key: as in :class:`GoalPrototypeTransform`.

    Raises:
        ValueError: an unknown ``mode``; a table that is not ``[K, D]`` with ``K, D > 0``, or
            holds NaN or inf; a number of task ids other than ``K``; several rows and no
            ``task_ids`` (which row would serve which task?).
        TypeError: a table or task ids that are not numbers (task names: map them with
            :func:`torchrl_core.envs.task_id`); a key that is not a tensordict key.
        KeyError: (when called) a task id without a row, or no task id with a several-row table.
        ValueError: (when called) task or episode ids that are not whole numbers (NaN, 18.5),
            or on the ``"meta"`` device; duplicated ``task_ids``.

    Examples:
        Three tasks' goals (one-hot, ``D = 3``), as a transform on a batch of task ids:

        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = GoalTableTransform(torch.eye(3), task_ids=[18, 36, 4])
        >>> t(TensorDict({"task_id": torch.tensor([4, 18])}, batch_size=[2]))["z_goal"]
        tensor([[0., 0., 1.],
                [1., 0., 0.]])
        >>> t.goal_for(36), t.embed_dim
        (tensor([0., 1., 0.]), 3)
        >>> t(TensorDict({"task_id": torch.tensor([7])}, batch_size=[1]))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_core.errors.UnknownKeyError: GoalTableTransform: no goal vector for task id(s) [7]; known tasks: 18 (drawer-open-v3), ...

        Without task ids the table holds one goal for every task, so it must have one row:

        >>> GoalTableTransform(torch.ones(1, 3))(TensorDict({}, batch_size=[2]))["z_goal"]
        tensor([[1., 1., 1.],
                [1., 1., 1.]])
        >>> GoalTableTransform(torch.eye(3))
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: a goal table without task_ids serves every task with its single row, got a [3, 3] table: pass task_ids=[...] (the task id of each of its 3 rows), or a [1, D] table.
    """

    def __init__(
        self,
        table: torch.Tensor,
        task_ids: list[int] | None = None,
        *,
        out_key: NestedKey = "z_goal",
        task_id_key: NestedKey = "task_id",
        mode: Literal["prototype", "random"] = "prototype",
        seed: int = 0,
        episode_key: NestedKey = "episode",
    ) -> None:
        if mode not in GOAL_MODES:
            raise InputError(f"unknown mode {mode!r}; accepted: {GOAL_MODES}.")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise InputTypeError(f"seed must be an int, got {seed!r}.")
        owner = type(self).__name__
        for name, key in (
            ("out_key", out_key),
            ("task_id_key", task_id_key),
            ("episode_key", episode_key),
        ):
            check_nested_key(key, name, owner=owner)
        if not isinstance(table, torch.Tensor):
            try:
                table = torch.as_tensor(table, dtype=torch.float32)
            except (TypeError, ValueError, RuntimeError) as err:
                raise InputTypeError(
                    f"{owner}: the goal table must be a [K, D] tensor of floats, got "
                    f"{type(table).__name__} ({err})."
                ) from None
        table = check_tensor(table, "the goal table", owner=owner).detach()
        if table.is_complex() or table.dtype == torch.bool:
            raise InputTypeError(
                f"{owner}: the goal table must be real numbers, got {table.dtype}."
            )
        if table.ndim != 2 or table.shape[0] == 0 or table.shape[1] == 0:
            raise InputError(
                f"the goal table must be [K, D] with K, D > 0, got {tuple(table.shape)}."
            )
        if not torch.isfinite(table).all():
            raise InputError("the goal vectors contain NaN or inf.")
        if task_ids is not None:
            task_ids = _check_task_ids(task_ids, owner)
        if task_ids is not None and len(task_ids) != table.shape[0]:
            raise InputError(f"{len(task_ids)} task ids for {table.shape[0]} goal vectors.")
        if task_ids is None and table.shape[0] != 1:
            k, d = table.shape
            raise InputError(
                "a goal table without task_ids serves every task with its single row, got a "
                f"[{k}, {d}] table: pass task_ids=[...] (the task id of each of its {k} rows), "
                "or a [1, D] table."
            )
        super().__init__(in_keys=[], out_keys=[out_key])
        self.task_id_key = task_id_key
        self.episode_key = episode_key
        self.mode = mode
        self.seed = seed
        self.register_buffer("table", table.to(torch.float32).clone().contiguous())
        ids = torch.tensor([] if task_ids is None else list(task_ids), dtype=torch.int64)
        self.register_buffer("task_ids", ids)
        # Random mode, env path: the goal of each env's current episode ([*env_batch, D]) and the
        # number of episodes started so far (the episode id of the next reset). Plain attributes,
        # not buffers: they are episode state, not parameters of the transform.
        self._episode_goal: torch.Tensor | None = None
        self._episodes_started = 0

    @property
    def out_key(self) -> NestedKey:
        return self.out_keys[0]

    @property
    def embed_dim(self) -> int:
        """``D``, the size of the goal vector."""
        return int(self.table.shape[-1])

    @property
    def known_task_ids(self) -> list[int]:
        """The task ids with a goal vector (empty: one vector for every task)."""
        return self.task_ids.tolist()

    # --------------------------------------------------------------------------- goal lookup

    def goal_for(self, task_ids: torch.Tensor | int) -> torch.Tensor:
        """The goal vectors ``[*shape, D]`` of task ids ``[*shape]`` (``mode="prototype"``)."""
        table = self.table
        owner = type(self).__name__
        if not isinstance(task_ids, torch.Tensor):
            try:
                task_ids = torch.as_tensor(task_ids)
            except (TypeError, ValueError, RuntimeError):
                raise InputTypeError(
                    f"{owner}: task ids must be ints or an integer tensor, got {task_ids!r}; "
                    "map task names with torchrl_core.envs.task_id."
                ) from None
        ids = integer_ids(task_ids, "the task ids", owner=owner).to(table.device)
        if self.task_ids.numel() == 0:
            return table[0].expand(*ids.shape, self.embed_dim).clone()
        flat = ids.reshape(-1)
        match = flat[:, None] == self.task_ids[None, :]
        found = match.any(-1)
        if not bool(found.all()):
            unknown = sorted(set(flat[~found].tolist()))
            raise UnknownKeyError(
                f"{type(self).__name__}: no goal vector for task id(s) {unknown}; known tasks: "
                f"{describe_task_ids(self.known_task_ids)}."
            )
        return table[match.long().argmax(-1)].reshape(*ids.shape, self.embed_dim)

    def _prototype_goals(
        self, tensordict: TensorDictBase, fallback: TensorDictBase | None = None
    ) -> torch.Tensor:
        batch = tensordict.batch_size
        if self.task_ids.numel() == 0:
            return self.table[0].expand(*batch, self.embed_dim).clone()
        ids = tensordict.get(self.task_id_key, None)
        if ids is None and fallback is not None:
            ids = fallback.get(self.task_id_key, None)
        if ids is None:
            if self.task_ids.numel() == 1:
                return self.table[0].expand(*batch, self.embed_dim).clone()
            err = missing_key_error(type(self).__name__, self.task_id_key, tensordict)
            raise UnknownKeyError(
                f"{err.args[0]} The goal table holds {self.task_ids.numel()} tasks "
                f"({describe_task_ids(self.known_task_ids)}): each entry needs its task id. "
                "Add it to the env, e.g. with TensorDictPrimer(task_id=Unbounded((), "
                "dtype=torch.int64), default_value=task_id(task))."
            )
        ids = per_entry(ids, batch, repr(self.task_id_key), type(self).__name__)
        return self.goal_for(ids).to(ids.device)

    def random_goal(self, episode_ids: torch.Tensor | list[int]) -> torch.Tensor:
        """Random unit vectors ``[n, D]``, a function of ``(seed, episode id)`` only."""
        ids = torch.as_tensor(episode_ids).reshape(-1).to("cpu", torch.int64)
        unique, inverse = torch.unique(ids, return_inverse=True)
        vectors = torch.empty(len(unique), self.embed_dim, dtype=torch.float32)
        for i, episode in enumerate(unique.tolist()):
            rng = np.random.default_rng([self.seed & _MASK64, episode & _MASK64])
            vectors[i] = torch.from_numpy(rng.standard_normal(self.embed_dim))
        vectors = vectors / vectors.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return vectors[inverse].to(self.table.device)

    def _random_goals_offline(
        self, tensordict: TensorDictBase, fallback: TensorDictBase | None = None
    ) -> torch.Tensor:
        ids = tensordict.get(self.episode_key, None)
        if ids is None and fallback is not None:
            ids = fallback.get(self.episode_key, None)
        if ids is None:
            err = missing_key_error(type(self).__name__, self.episode_key, tensordict)
            raise UnknownKeyError(
                f"{err.args[0]} mode='random' outside an env draws one goal per episode and "
                "needs the episode id of each entry: pass episode_key=... (e.g. 'episode' for "
                "torchrl_core datasets, ('collector', 'traj_ids') for collector data)."
            )
        ids = per_entry(ids, tensordict.batch_size, repr(self.episode_key), type(self).__name__)
        ids = integer_ids(ids, repr(self.episode_key), owner=type(self).__name__)
        goals = self.random_goal(ids).reshape(*tensordict.batch_size, self.embed_dim)
        return goals.to(ids.device)

    def _goals(
        self, tensordict: TensorDictBase, fallback: TensorDictBase | None = None
    ) -> torch.Tensor:
        if self.mode == "random":
            goals = self._random_goals_offline(tensordict, fallback)
        else:
            goals = self._prototype_goals(tensordict, fallback)
        return goals if tensordict.device is None else goals.to(tensordict.device)

    # ------------------------------------------------------------- offline path (RB, direct)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the goal into the root and, when present, the ``"next"`` entry (both are
        computed first: on an error the tensordict is left as it was)."""
        goals = self._goals(next_tensordict)
        nxt = next_tensordict.get("next", None)
        if isinstance(nxt, TensorDictBase):
            next_goals = self._goals(nxt, fallback=next_tensordict)
        next_tensordict.set(self.out_key, goals)
        if isinstance(nxt, TensorDictBase):
            nxt = nxt.copy()  # ReplayBuffer.extend hands the user's own "next" to the transform
            nxt.set(self.out_key, next_goals)
            next_tensordict.set("next", nxt)
        return next_tensordict

    forward = _call

    # -------------------------------------------------------------------------- env path

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        if self.mode == "prototype":
            goals = self._prototype_goals(tensordict_reset, fallback=tensordict)
        else:
            goals = self._reset_random(tensordict, tensordict_reset)
        if tensordict_reset.device is not None:
            goals = goals.to(tensordict_reset.device)
        tensordict_reset.set(self.out_key, goals)
        return tensordict_reset

    def _reset_random(
        self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
    ) -> torch.Tensor:
        batch = tensordict_reset.batch_size
        mask = reset_mask(tensordict, batch)
        current = self._episode_goal
        if current is None or current.shape[:-1] != batch:
            current = torch.zeros(*batch, self.embed_dim, dtype=torch.float32)
            mask = torch.ones(batch, dtype=torch.bool)
        current = current.to(self.table.device).clone()
        n = int(mask.sum())
        if n:
            ids = tensordict_reset.get(self.episode_key, None)
            if ids is None and tensordict is not None:
                ids = tensordict.get(self.episode_key, None)
            if ids is not None:  # e.g. TrajCounter's "traj_count": unique across workers
                name = repr(self.episode_key)
                ids = per_entry(ids, batch, name, type(self).__name__)
                ids = integer_ids(ids, name, owner=type(self).__name__).cpu()[mask]
            else:
                ids = torch.arange(self._episodes_started, self._episodes_started + n)
                self._episodes_started += n
            current[mask.to(current.device)] = self.random_goal(ids)
        self._episode_goal = current
        return current.clone()

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.mode == "prototype":
            goals = self._prototype_goals(next_tensordict, fallback=tensordict)
        else:
            goals = self._episode_goal
            if goals is None or goals.shape[:-1] != next_tensordict.batch_size:
                # Stepped without a reset through this transform: keep the incoming goal.
                goals = tensordict.get(self.out_key, None)
                if goals is None:
                    goals = self._reset_random(None, next_tensordict)
            goals = goals.clone()
        if next_tensordict.device is not None:
            goals = goals.to(next_tensordict.device)
        next_tensordict.set(self.out_key, goals)
        return next_tensordict

    # ----------------------------------------------------------------------------- specs

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.out_key] = Unbounded(
            shape=(*observation_spec.shape, self.embed_dim),
            dtype=torch.float32,
            device=observation_spec.device,
        )
        return observation_spec

    def __repr__(self) -> str:
        tasks = self.task_ids.numel() or "any"
        return (
            f"{type(self).__name__}(out_key={self.out_key!r}, dim={self.embed_dim}, "
            f"tasks={tasks}, mode={self.mode!r})"
        )


def _check_task_ids(task_ids: Any, owner: str) -> list[int]:
    """``task_ids`` as a list of distinct ints (a sequence or a 1-D integer tensor)."""
    if isinstance(task_ids, torch.Tensor):
        task_ids = integer_ids(task_ids, "task_ids", owner=owner).reshape(-1).tolist()
    if isinstance(task_ids, (str, bytes)) or not hasattr(task_ids, "__len__"):
        raise InputTypeError(
            f"{owner}: task_ids must be a sequence of int task ids, got {task_ids!r}; map task "
            "names with torchrl_core.envs.task_id."
        )
    ids = [check_int(i, "each of task_ids", owner=owner) for i in task_ids]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise InputError(f"{owner}: task_ids must be distinct, got {dup} more than once.")
    return ids


def _as_vector(value: Any, what: str) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise InputTypeError(f"{what} must be a torch.Tensor, got {type(value).__name__}.")
    check_tensor(value, what)
    if value.is_complex():
        raise InputTypeError(f"{what} must hold real numbers, got {value.dtype}.")
    if value.ndim != 1 or value.numel() == 0:
        raise InputError(f"{what} must be one vector [D], got shape {tuple(value.shape)}.")
    return value.detach().to("cpu", torch.float32)


class GoalPrototypeTransform(GoalTableTransform):
    """Writes CORE's visual goal prototype ``z_goal`` (paper Eq. 5), for ``g_t = [z_t; z_goal]``.

    Args:
        prototypes: the goal prototype(s):

            - a Tensor ``[D]``: one task; every entry gets it, whatever its task id;
            - a dict ``{task_id: Tensor[D]}`` (task ids as in
              :func:`torchrl_core.envs.task_id`, or Meta-World task names): each entry gets the
              prototype of its task, read from ``task_id_key``; a dict with one task also
              serves entries without a task id;
            - an object with a ``by_task_id()`` method returning such a dict (a goal-prototype
              bank).

    Keyword Args:
        out_key: key written, ``"z_goal"`` by default.
        task_id_key: key holding each entry's task id (``[*batch]`` or ``[*batch, 1]`` ints).
        mode: ``"prototype"`` (the prototypes) or ``"random"``: the "Random z_goal" ablation of
            the paper (Table 3), a random unit vector of the prototypes' size drawn per episode
            and kept for the whole episode. In an env it is drawn at each reset, for the
            episode id taken from ``episode_key`` when the env provides one (e.g. a
            :class:`~torchrl.envs.TrajCounter` with ``episode_key="traj_count"``), otherwise
            from the transform's own count of episodes. Outside an env (replay buffers) the
            episode id is read from ``episode_key``. The vector is a function of
            ``(seed, episode id)`` only, hence reproducible.
        seed: seed of the random goals.
        episode_key: key of the episode id used by ``mode="random"``; ``"episode"`` (the
            torchrl_core datasets' key) by default.

    .. note:: with ``mode="random"`` and no ``episode_key`` in the env, each copy of the
        transform counts its own episodes: the workers of a ``ParallelEnv``/``SerialEnv`` that
        each hold a copy would draw the same sequence of goals. Put the transform around the
        batched env (``TransformedEnv(ParallelEnv(...), t)``), give each worker its own
        ``seed``, or provide episode ids with a ``TrajCounter``.

    Raises:
        KeyError: the tensordict has no ``task_id_key`` while the prototypes cover several
            tasks, or a task has no prototype (the message lists the known tasks); in random
            mode outside an env, no ``episode_key``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> goals = {18: torch.nn.functional.normalize(torch.randn(64), dim=0),
        ...          36: torch.nn.functional.normalize(torch.randn(64), dim=0)}
        >>> t = GoalPrototypeTransform(goals)
        >>> td = t(TensorDict({"task_id": torch.tensor([18, 36, 18])}, batch_size=[3]))
        >>> torch.equal(td["z_goal"][0], goals[18]), torch.equal(td["z_goal"][1], goals[36])
        (True, True)

        In an environment, with the task id from a primer:

        >>> from torchrl.data import Unbounded
        >>> from torchrl.envs import Compose, TensorDictPrimer, TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_core.envs import make_metaworld_env, task_id
        >>> primer = TensorDictPrimer(task_id=Unbounded((), dtype=torch.int64),
        ...                           default_value=task_id("drawer-open"))
        >>> base = make_metaworld_env("drawer-open", obs="state")
        >>> env = TransformedEnv(base, Compose(primer, GoalPrototypeTransform(goals)))
        >>> check_env_specs(env)
        >>> rollout = env.rollout(3)
        >>> torch.equal(rollout["next", "z_goal"][-1], goals[18])
        True
        >>> env.close()

        The "Random z_goal" ablation:

        >>> t = GoalPrototypeTransform(goals[18], mode="random", seed=0)
        >>> td = t(TensorDict({"episode": torch.tensor([0, 0, 1])}, batch_size=[3]))
        >>> torch.equal(td["z_goal"][0], td["z_goal"][1]), torch.equal(td["z_goal"][0], td["z_goal"][2])
        (True, False)
    """

    def __init__(
        self,
        prototypes: torch.Tensor | Mapping[int, torch.Tensor] | Any,
        *,
        out_key: NestedKey = "z_goal",
        task_id_key: NestedKey = "task_id",
        mode: Literal["prototype", "random"] = "prototype",
        seed: int = 0,
        episode_key: NestedKey = "episode",
    ) -> None:
        if not isinstance(prototypes, (torch.Tensor, Mapping)) and callable(
            getattr(prototypes, "by_task_id", None)
        ):
            prototypes = prototypes.by_task_id()
        if isinstance(prototypes, torch.Tensor):
            table, ids = _as_vector(prototypes, "the prototype")[None], None
        elif isinstance(prototypes, Mapping):
            ids, vectors = task_table(prototypes, type(self).__name__)
            vectors = [
                _as_vector(v, f"the prototype of task {i}")
                for i, v in zip(ids, vectors, strict=True)
            ]
            dims = {v.numel() for v in vectors}
            if len(dims) != 1:
                raise InputError(f"the prototypes have different sizes: {sorted(dims)}.")
            table = torch.stack(vectors)
        else:
            raise InputTypeError(
                "prototypes must be a Tensor [D], a dict {task_id: Tensor[D]} or an object with a "
                f"by_task_id() method, got {type(prototypes).__name__}."
            )
        super().__init__(
            table,
            ids,
            out_key=out_key,
            task_id_key=task_id_key,
            mode=mode,
            seed=seed,
            episode_key=episode_key,
        )
