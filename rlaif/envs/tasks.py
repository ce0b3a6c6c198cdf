"""The Meta-World v3 task registry: names, goal descriptions and the paper's splits.

Goal descriptions follow the task descriptions of the Meta-World paper (Yu et
al., 2019), which the seed paper uses verbatim to build its questions.

Splits. The seed paper fine-tunes CriticGPT on 16 tasks and tests on 5, naming
only some of them: plate-slide-side is a training task, button-press-topdown-wall
a test task, and reach, button-press-wall, reach-wall and coffee-button are
outside the fine-tuning set (they are the "novel" tasks of its Figure 3). Our
choice, kept here and nowhere else:

* test (5): the four named novel tasks plus button-press-topdown-wall, so the
  critic's held-out tasks are exactly the tasks on which its reward is shown
  to generalise;
* train (16): plate-slide-side plus 15 tasks whose scripted experts are
  reliable and whose motions differ visibly (pressing, pulling, sliding,
  pushing, turning, pick-and-place), including button-press so that the
  "button-press (hard)" set of Table 1 is a training task, as its accuracy
  level in the paper suggests.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

__all__ = [
    "TaskInfo",
    "TASKS",
    "ALL_TASKS",
    "TRAIN_TASKS",
    "TEST_TASKS",
    "get_task",
    "task_split",
]


@dataclass(frozen=True)
class TaskInfo:
    """One Meta-World task."""

    name: str
    """Task name without the version suffix, e.g. ``"button-press-wall"``."""
    goal: str
    """One-sentence goal, phrased to follow "The goal of both trajectories is to ..."."""
    grasps: bool = True
    """Meta-World's ``grasp_success`` means holding an object (False where it is ``tcp_open > 0`` or constant)."""
    has_distance: bool = True
    """Meta-World's ``obj_to_target`` is a real distance (False where it is constantly 0)."""

    @property
    def env_id(self) -> str:
        """Meta-World v3 id, e.g. ``"button-press-wall-v3"``."""
        return f"{self.name}-v3"


_GOALS = {
    "assembly": "pick up a nut and place it onto a peg",
    "basketball": "dunk the basketball into the basket",
    "bin-picking": "grasp the puck from one bin and place it into another bin",
    "box-close": "grasp the cover and close the box with it",
    "button-press-topdown": "press a button from the top",
    "button-press-topdown-wall": "bypass a wall and press a button from the top",
    "button-press": "press a button",
    "button-press-wall": "bypass a wall and press a button",
    "coffee-button": "push a button on the coffee machine",
    "coffee-pull": "pull a mug from a coffee machine",
    "coffee-push": "push a mug under a coffee machine",
    "dial-turn": "rotate a dial 180 degrees",
    "disassemble": "pick a nut out of a peg",
    "door-close": "close a door with a revolving joint",
    "door-lock": "lock the door by rotating the lock clockwise",
    "door-open": "open a door with a revolving joint",
    "door-unlock": "unlock the door by rotating the lock counter-clockwise",
    "hand-insert": "insert the gripper into a hole",
    "drawer-close": "push and close a drawer",
    "drawer-open": "open a drawer",
    "faucet-open": "rotate the faucet counter-clockwise",
    "faucet-close": "rotate the faucet clockwise",
    "hammer": "hammer a screw on the wall",
    "handle-press-side": "press a handle down sideways",
    "handle-press": "press a handle down",
    "handle-pull-side": "pull a handle up sideways",
    "handle-pull": "pull a handle up",
    "lever-pull": "pull a lever down 90 degrees",
    "peg-insert-side": "insert a peg sideways",
    "pick-place-wall": "pick a puck, bypass a wall and place the puck",
    "pick-out-of-hole": "pick up a puck from a hole",
    "reach": "reach a goal position",
    "push-back": "pull a puck to a goal",
    "push": "push the puck to a goal",
    "pick-place": "pick and place a puck to a goal",
    "plate-slide": "slide a plate into a cabinet",
    "plate-slide-side": "slide a plate into a cabinet sideways",
    "plate-slide-back": "get a plate from the cabinet",
    "plate-slide-back-side": "get a plate from the cabinet sideways",
    "peg-unplug-side": "unplug a peg sideways",
    "soccer": "kick a soccer ball into the goal",
    "stick-push": "grasp a stick and push a box using the stick",
    "stick-pull": "grasp a stick and pull a box with the stick",
    "push-wall": "bypass a wall and push a puck to a goal",
    "reach-wall": "bypass a wall and reach a goal",
    "shelf-place": "pick and place a puck onto a shelf",
    "sweep-into": "sweep a puck into a hole",
    "sweep": "sweep a puck off the table",
    "window-open": "push and open a window",
    "window-close": "push and close a window",
}

# Read off Meta-World v3's evaluate_state: where grasp_success is `tcp_open > 0` or 1.0 ...
_NO_GRASP = {
    "button-press-topdown", "button-press-topdown-wall", "button-press", "button-press-wall", "coffee-button",
    "dial-turn", "door-close", "door-lock", "door-unlock", "drawer-close", "faucet-close", "faucet-open",
    "handle-press-side", "handle-press", "reach", "window-close", "window-open",
}
# ... and where obj_to_target is reported as 0.
_NO_DISTANCE = {"assembly", "box-close", "disassemble", "door-open", "hammer"}

TASKS: dict[str, TaskInfo] = {
    name: TaskInfo(name, goal, grasps=name not in _NO_GRASP, has_distance=name not in _NO_DISTANCE)
    for name, goal in _GOALS.items()
}
ALL_TASKS: tuple[str, ...] = tuple(TASKS)

TRAIN_TASKS: tuple[str, ...] = (
    "plate-slide-side",
    "button-press",
    "button-press-topdown",
    "door-open",
    "door-close",
    "drawer-open",
    "drawer-close",
    "window-open",
    "window-close",
    "push",
    "pick-place",
    "plate-slide",
    "handle-press",
    "faucet-open",
    "faucet-close",
    "dial-turn",
)
TEST_TASKS: tuple[str, ...] = (
    "button-press-topdown-wall",
    "reach",
    "button-press-wall",
    "reach-wall",
    "coffee-button",
)


def get_task(name: str) -> TaskInfo:
    """Look up a task by name (``"reach"`` or ``"reach-v3"``).

    Raises:
        KeyError: naming the closest valid task names.
    """
    key = name[:-3] if name.endswith("-v3") else name
    if key in TASKS:
        return TASKS[key]
    close = difflib.get_close_matches(key, ALL_TASKS, n=5, cutoff=0.4)
    hint = f" Closest valid names: {', '.join(close)}." if close else ""
    raise KeyError(
        f"unknown Meta-World task {name!r}.{hint} All {len(ALL_TASKS)} tasks: rlaif.envs.ALL_TASKS."
    )


def task_split(name: str) -> str:
    """``"train"``, ``"test"`` or ``"other"`` for a task name."""
    task = get_task(name).name
    if task in TRAIN_TASKS:
        return "train"
    if task in TEST_TASKS:
        return "test"
    return "other"
