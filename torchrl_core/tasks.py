"""Meta-World v3 task names, difficulty groups and plain-English instructions.

The difficulty split is the one of Seo et al. (2022) used by DP3, MP1 and CORE, written with
Meta-World v3 names. The instructions are what the language-conditioned baseline embeds.
"""

from __future__ import annotations

import difflib

from torchrl_core.errors import InputError, InputTypeError

__all__ = [
    "ALL_TASKS",
    "TASK_GROUPS",
    "TASK_INSTRUCTIONS",
    "resolve_task_name",
    "task_group",
    "task_id",
]

# One instruction per task: the goal in words, as a person would describe the outcome.
TASK_INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "put the ring onto the peg",
    "basketball-v3": "dunk the ball into the basket",
    "bin-picking-v3": "move the cube from one bin to the other bin",
    "box-close-v3": "put the lid on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button behind the wall from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "press the button behind the wall",
    "coffee-button-v3": "press the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "disassemble-v3": "pull the ring off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by turning the lock",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by turning the lock",
    "drawer-close-v3": "close the drawer",
    "drawer-open-v3": "open the drawer",
    "faucet-close-v3": "turn the faucet handle to close it",
    "faucet-open-v3": "turn the faucet handle to open it",
    "hammer-v3": "hammer the nail into the wall",
    "hand-insert-v3": "insert the gripper into the hole",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the hole",
    "pick-out-of-hole-v3": "pick the peg out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "plate-slide-back-side-v3": "slide the plate sideways back out of the cabinet",
    "plate-slide-back-v3": "slide the plate back out of the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-v3": "slide the plate into the cabinet",
    "push-back-v3": "push the puck backwards to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position behind the wall",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "soccer-v3": "kick the ball into the goal",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "stick-push-v3": "grasp the stick and push the box with it",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-close-v3": "slide the window closed",
    "window-open-v3": "slide the window open",
}

ALL_TASKS: tuple[str, ...] = tuple(sorted(TASK_INSTRUCTIONS))

_EASY = (
    "button-press button-press-topdown button-press-topdown-wall button-press-wall coffee-button "
    "dial-turn door-close door-lock door-open door-unlock drawer-close drawer-open faucet-close "
    "faucet-open handle-press handle-press-side handle-pull handle-pull-side lever-pull plate-slide "
    "plate-slide-back plate-slide-back-side plate-slide-side reach reach-wall window-close "
    "window-open peg-unplug-side"
)
_MEDIUM = (
    "basketball bin-picking box-close coffee-pull coffee-push hammer peg-insert-side push-wall "
    "soccer sweep sweep-into"
)
_HARD = "assembly hand-insert pick-out-of-hole pick-place push push-back"
_VERY_HARD = "shelf-place disassemble stick-pull stick-push pick-place-wall"

TASK_GROUPS: dict[str, tuple[str, ...]] = {
    name: tuple(f"{t}-v3" for t in names.split())
    for name, names in (
        ("easy", _EASY),
        ("medium", _MEDIUM),
        ("hard", _HARD),
        ("very_hard", _VERY_HARD),
    )
}


def resolve_task_name(task: str) -> str:
    """Returns the canonical Meta-World v3 name of ``task`` (with or without ``-v3``).

    Raises:
        ValueError: if the task is not one of the 50 Meta-World v3 tasks; the message lists
            the closest names and all accepted ones.

    Examples:
        >>> resolve_task_name("drawer-open")
        'drawer-open-v3'
        >>> resolve_task_name("drawer-open-v3")
        'drawer-open-v3'
    """
    if not isinstance(task, str):
        raise InputTypeError(f"task must be a string, got {type(task).__name__}")
    name = task.strip().lower().replace("_", "-")
    if not name.endswith("-v3"):
        name = f"{name}-v3"
    if name in TASK_INSTRUCTIONS:
        return name
    close = difflib.get_close_matches(name, ALL_TASKS, n=3)
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    raise InputError(
        f"Unknown Meta-World task {task!r}.{hint} Accepted tasks (with or without '-v3'): "
        f"{', '.join(t[:-3] for t in ALL_TASKS)}."
    )


def task_id(task: str) -> int:
    """The index of ``task`` in :data:`ALL_TASKS`, used as the ``"task_id"`` entry.

    Raises:
        ValueError: ``task`` is not a Meta-World v3 task (see :func:`resolve_task_name`).

    Examples:
        >>> task_id("drawer-open")
        18
        >>> ALL_TASKS[task_id("drawer-open-v3")]
        'drawer-open-v3'
        >>> task_id("drawer-opn")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_core.errors.InputError: Unknown Meta-World task 'drawer-opn'. Did you mean drawer-open-v3, ...
    """
    return ALL_TASKS.index(resolve_task_name(task))


def task_group(task: str) -> str:
    """The difficulty group (``easy``, ``medium``, ``hard`` or ``very_hard``) of ``task``.

    Raises:
        ValueError: ``task`` is not a Meta-World v3 task (see :func:`resolve_task_name`).

    Examples:
        >>> task_group("drawer-open"), task_group("pick-place-v3"), task_group("stick-pull")
        ('easy', 'hard', 'very_hard')
        >>> sorted(TASK_GROUPS) == sorted({task_group(t) for t in ALL_TASKS})
        True
    """
    name = resolve_task_name(task)
    for group, tasks in TASK_GROUPS.items():
        if name in tasks:
            return group
    raise AssertionError(f"{name} is in no difficulty group")  # the tables above cover all 50
