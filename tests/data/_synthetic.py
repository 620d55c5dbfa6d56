"""Synthetic pick-and-place episodes for the data tests: 32x32 images, two objects, a gripper signal."""

from __future__ import annotations

import numpy as np

from sketcher_jax.data import Annotation, Episode, ObjectInfo, Subtask
from sketcher_jax.sketch import Sketch

SIZE = 32
HALF = 2  # objects are 5x5 squares
OBJECTS = (ObjectInfo("cube", "red"), ObjectInfo("bowl", "blue"))
COLORS = ((220, 30, 30), (30, 30, 220))
# Two subtasks: object 0 moves while the gripper is closed in steps 5..11 (release at 12), object 1 in
# steps 17..23 (release at 24); steps 25.. are a retreat without a grasp (merged into subtask 1).
T = 30
BOUNDS = ((0, 13), (13, 30))
GRASP = ((5, 12), (17, 24))  # closed steps [a, b)
PATHS = (((8.0, 8.0), (22.0, 9.0)), ((24.0, 24.0), (9.0, 23.0)))  # centroid start -> end per object
STATE_DIM, ACTION_DIM = 5, 4


def trajectories(T: int = T) -> np.ndarray:
    """f32[T, K, 2] object centres (pixel coordinates of the square centres)."""
    c = np.zeros((T, 2, 2), np.float32)
    for k, ((a, b), (p0, p1)) in enumerate(zip(GRASP, PATHS, strict=True)):
        for t in range(T):
            f = np.clip((t - a) / (b - 1 - a), 0.0, 1.0)
            c[t, k] = np.round(np.array(p0) + f * (np.array(p1) - np.array(p0)))
    return c


def masks(T: int = T) -> np.ndarray:
    """bool[T, K, H, W] object masks (5x5 squares at the centres)."""
    m = np.zeros((T, 2, SIZE, SIZE), bool)
    c = trajectories(T).astype(int)
    for t in range(T):
        for k in range(2):
            x, y = c[t, k]
            m[t, k, y - HALF : y + HALF + 1, x - HALF : x + HALF + 1] = True
    return m


def gripper(T: int = T, flicker: bool = True) -> np.ndarray:
    g = -np.ones(T, np.float32)
    for a, b in GRASP:
        g[a:b] = 1.0
    if flicker:
        g[8] = -1.0  # one-step glitch while closed: debounced away
        g[2] = 1.0  # one-step glitch while open
    return g


def episode(seed: int = 0, *, annotated: bool = True, T: int = T, scene_changes=(20,)) -> Episode:
    rng = np.random.default_rng(seed)
    m = masks(T)
    base = np.full((T, SIZE, SIZE, 3), 200, np.uint8)
    for k in range(2):
        base[m[:, k]] = COLORS[k]
    base = np.clip(base.astype(int) + rng.integers(-3, 4, base.shape), 0, 255).astype(np.uint8)
    wrist = rng.integers(0, 256, (T, SIZE, SIZE, 3), dtype=np.uint8)
    state = rng.normal(size=(T, STATE_DIM)).astype(np.float32) * np.arange(1, STATE_DIM + 1)
    state[:, -1] = 0.5  # a constant dim
    action = rng.normal(size=(T, ACTION_DIM)).astype(np.float32)
    action[:, -1] = gripper(T)
    ep = Episode(
        base_rgb=base,
        wrist_rgb=wrist,
        state=state,
        action=action,
        language_instruction="put the red cube and the blue bowl in place",
    )
    if annotated:
        ep = ep.replace(annotation=ground_truth(scene_changes))
    return ep


def gt_sketch(k: int) -> Sketch:
    (x0, y0), (x1, y1) = PATHS[k]
    box = (x0 - HALF, y0 - HALF, x0 + HALF + 1, y0 + HALF + 1)
    return Sketch(
        boxes=(box,),
        points=((x0 + 0.5, y0 + 0.5),),
        star_points=((x1 + 0.5, y1 + 0.5),),
        arrows=((x0 + 0.5, y0 + 0.5, x1 + 0.5, y1 + 0.5),),
    )


def ground_truth(scene_changes=(20,)) -> Annotation:
    subs = []
    for k, (s, e) in enumerate(BOUNDS):
        name = OBJECTS[k].label
        subs.append(
            Subtask(
                start=s,
                end=e,
                text=f"move the {name}",
                sketch=gt_sketch(k).to_json(),
                temporal=f"The {name} must move now.",
                spatial=f"The box marks the {name}.",
            )
        )
    return Annotation(subtasks=tuple(subs), scene_changes=tuple(scene_changes))
