"""MJX tabletop suite: scene, tasks, batched env, vectorised scripted expert, ground-truth sketches.

env = mjx_envs.make("stack_blocks")
state = jax.jit(env.reset)(jax.random.key(0))
state = jax.jit(env.step)(state, action)  # action f32[5] = [x, y, z, yaw, gripper], absolute targets
"""

from __future__ import annotations

from mjx_envs.tasks import TASKS


def make(task_name: str, **config):
    """The `TabletopEnv` of a registered task; keyword arguments override `EnvConfig` fields."""
    from mjx_envs.env import EnvConfig, TabletopEnv

    if task_name not in TASKS:
        raise ValueError(f"unknown task {task_name!r}; available tasks: {', '.join(sorted(TASKS))}")
    return TabletopEnv(TASKS[task_name](), EnvConfig(**config))


__all__ = ["TASKS", "make"]
