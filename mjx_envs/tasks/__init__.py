"""Task registry: name -> zero-argument factory of a `Task`."""

from mjx_envs.tasks.base import Task
from mjx_envs.tasks.blocks import PlaceA2B, StackBlocks
from mjx_envs.tasks.cups import PlaceCupsOnPlates
from mjx_envs.tasks.referring import PickPlaceReferring
from mjx_envs.tasks.rotate import RotateObject
from mjx_envs.tasks.tidy import TidyTable

TASKS = {
    "stack_blocks": StackBlocks,
    "place_a2b_left": lambda: PlaceA2B(side=1),
    "place_a2b_right": lambda: PlaceA2B(side=-1),
    "rotate_object": RotateObject,
    "place_cups_on_plates": PlaceCupsOnPlates,
    "pick_place_referring": PickPlaceReferring,
    "tidy_table": TidyTable,
}

__all__ = [
    "TASKS",
    "PickPlaceReferring",
    "PlaceA2B",
    "PlaceCupsOnPlates",
    "RotateObject",
    "StackBlocks",
    "Task",
    "TidyTable",
]
