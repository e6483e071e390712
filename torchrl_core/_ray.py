"""Ray, imported lazily: an optional dependency (``pip install "torchrl-core[ray]"``).

Only the ``"ray"`` backends of evaluation (:mod:`torchrl_core.pipeline.evaluation`) and demo
generation (:mod:`torchrl_core.data.generation`) import it, when they run; both hand their work
to :func:`ordered_actor_map`, the one loop that replaces dead actors and retries their work.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from types import ModuleType
from typing import Any

from torchrl_core.errors import MissingDependencyError, RunError


def _import_ray(
    what: str = "the 'ray' evaluation backend",
    instead: str = "backend='serial' or 'processes'",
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
        raise MissingDependencyError(
            f"{what} needs Ray, which is not installed: `pip install ray` or "
            f'`pip install "torchrl-core[ray]"` (an optional dependency). Without it, use '
            f"{instead}."
        ) from err
    return ray


def one_line_reason(err: BaseException) -> str:
    """An error as one line for fault records: its type and its message's first line."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0].rstrip('.')[:200] if text else ''}".rstrip(": ")


def ordered_actor_map(
    ray: ModuleType,
    remote_class: Any,
    actor_args: tuple,
    items: Iterable[Any] | Callable[[list[Any]], Iterable[Any]],
    *,
    workers: int,
    max_retries: int,
    name: str,
    ready: str,
    give_up: Callable[[Any, str, BaseException], Any],
    on_retry: Callable[[Any, int, int, str], None],
) -> Iterator[tuple[Any, Any]]:
    """``(item, actor.run(item))`` for each item, in the items' order, over ``workers`` Ray actors
    that are replaced when they die. The one retry loop of the Ray backends (evaluation rounds,
    demo seeds).

    A window of ``2 * workers`` items is in flight, each on the least-loaded actor, which runs its
    items in the order it got them. When the item at the head of the window finds its actor dead
    (killed, out of memory), that actor's later items are lost with it: all of them go, in order,
    to a fresh actor, and only the head counts a retry, reported by ``on_retry(item, actor,
    attempt, reason)``. After ``max_retries`` retries of one item, ``give_up(item, reason, err)``
    gives its result (or raises). An error raised by the item's own code is not a lost actor: it
    stops the map as a ``RuntimeError``. Closing the generator early (enough items) kills the
    actors, as does its end.

    Args:
        ray: the imported Ray module (:func:`_import_ray`).
        remote_class: ``ray.remote(...)(cls)``; ``cls.run(item)`` does one item and
            ``cls.<ready>()`` answers once the actor is built.
        items: the items, or a function of the actors' ``ready`` answers that returns them
            (called once every actor is built).
        actor_args: the actors' constructor arguments.
        name: what runs, for the messages.
    """
    lost = (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError)

    def spawn() -> Any:
        return remote_class.remote(*actor_args)

    actors = [spawn() for _ in range(workers)]
    try:
        try:
            answers = ray.get([getattr(actor, ready).remote() for actor in actors])
        except ray.exceptions.RayError as err:
            raise RunError(
                f"{name}: the actors could not be built (is torchrl_core importable where Ray "
                "runs them, and are their arguments picklable?)"
            ) from err
        pending = iter(items(answers) if callable(items) else items)
        window: deque[list[Any]] = deque()  # [item, actor index, object ref], in item order
        deaths: dict[int, int] = {}  # by position in the items
        position = 0  # of the window's head
        while True:
            while len(window) < 2 * workers:
                item = next(pending, _END)
                if item is _END:
                    break
                load = [0] * workers
                for _, idx, _ in window:
                    load[idx] += 1
                idx = load.index(min(load))
                window.append([item, idx, actors[idx].run.remote(item)])
            if not window:
                return
            item, idx, ref = window[0]
            try:
                result = ray.get(ref)
            except lost as err:
                reason = one_line_reason(err)
                attempt = deaths[position] = deaths.get(position, 0) + 1
                given_up = attempt > max_retries
                if given_up:
                    result = give_up(item, reason, err)  # or raises
                    window.popleft()
                else:
                    on_retry(item, idx, attempt, reason)
                ray.kill(actors[idx], no_restart=True)
                actors[idx] = spawn()
                for entry in window:  # the dead actor's items (the head if retried), in order
                    if entry[1] == idx:
                        entry[2] = actors[idx].run.remote(entry[0])
                if not given_up:
                    continue
            except ray.exceptions.RayTaskError as err:  # the item's code raised: not a lost actor
                raise RunError(f"{name}: {item!r} raised in actor {idx}") from err
            else:
                window.popleft()
            position += 1
            yield item, result
    finally:
        for actor in actors:
            ray.kill(actor, no_restart=True)


_END = object()
