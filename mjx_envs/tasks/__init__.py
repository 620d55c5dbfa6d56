"""Task registry: name -> zero-argument factory of a `Task`."""

from mjx_envs.tasks.base import Task
from mjx_envs.tasks.blocks import PlaceA2B, StackBlocks
from mjx_envs.tasks.rotate import RotateObject

TASKS = {
    "stack_blocks": StackBlocks,
    "place_a2b_left": lambda: PlaceA2B(side=1),
    "place_a2b_right": lambda: PlaceA2B(side=-1),
    "rotate_object": RotateObject,
}

__all__ = ["TASKS", "PlaceA2B", "RotateObject", "StackBlocks", "Task"]
