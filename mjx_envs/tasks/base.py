"""The task abstraction: task variables, geometric subtask conditions, expert goals and text.

A task is a plain Python object (static under jit). Its jittable methods take the env, an `mjx.Data`
and the task variables `tvars` (a dict of arrays sampled by `sample_vars`, stored in
`State.info['task']`); its text methods run on the host with numpy values.

Every subtask is "move object `obj` to `goal`": `goal(env, data, tvars, k)` returns the object id, its
goal centre (world, m) and the yaw change to apply (rad), which drives both the scripted expert and the
ground-truth Visual Sketch. Adding a task = subclass `Task`, fill these in, register it in
`mjx_envs.tasks.TASKS`.
"""

from __future__ import annotations

import abc

import jax
import jax.numpy as jnp
import numpy as np

from mjx_envs import scene


class Task(abc.ABC):
    """Abstract base; see the module docstring for the contract."""

    name: str = "task"
    num_subtasks: int = 1
    num_roles: int = 1  # length of tvars['objs']
    max_steps: int = 100  # default episode length (control steps)
    layout_reserve: int = 0  # keep layout slot 0's y-neighbour cell free (+1 = left, -1 = right)
    num_blocks: int = 4
    rotates: bool = False  # ground-truth sketches get a rotation arrow

    def scene_config(self) -> scene.SceneConfig:
        return scene.SceneConfig(blocks=scene.DEFAULT_BLOCKS[: self.num_blocks])

    def sample_vars(self, rng: jax.Array, num_objects: int) -> dict[str, jax.Array]:
        """Task variables; must hold 'perm' int32[N] (layout slot -> object) and 'objs' int32[K]."""
        perm = jax.random.permutation(rng, num_objects).astype(jnp.int32)
        return {"perm": perm, "objs": perm[: self.num_roles]}

    def after_reset(self, env, data, tvars: dict[str, jax.Array]) -> dict[str, jax.Array]:
        """Hook to record initial geometry (e.g. a start yaw) in the task variables."""
        return tvars

    @abc.abstractmethod
    def conditions(self, env, data, tvars) -> jax.Array:
        """bool[S]: whether each subtask's goal relation holds now (geometry only)."""

    @abc.abstractmethod
    def goal(self, env, data, tvars, k) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(object id int32[], goal centre f32[3], yaw change f32[]) of subtask `k` (int32[])."""

    def rotation(self, tvars, k) -> jax.Array:
        """int32[]: the rotation arrow of subtask k's sketch, +1 ccw / -1 cw about world z, 0 none."""
        return jnp.zeros((), jnp.int32)

    @abc.abstractmethod
    def instruction(self, env, tvars: dict[str, np.ndarray], seed: int) -> str:
        """One phrasing (chosen by `seed`) of the task instruction."""

    @abc.abstractmethod
    def subtask_texts(self, env, tvars: dict[str, np.ndarray]) -> list[str]:
        """The text of every subtask, in order."""


def color_of(env, obj) -> str:
    return env.obj_colors[int(obj)]


def on_top(env, data, a, b, xy_frac: float = 0.7, z_tol: float = 0.008) -> jax.Array:
    """bool[]: object `a` rests on object `b` (centres aligned in xy, heights add up)."""
    pos, half = env.obj_pos(data), jnp.asarray(env.obj_half)
    dxy = jnp.linalg.norm(pos[a, :2] - pos[b, :2])
    dz = pos[a, 2] - pos[b, 2] - (half[a] + half[b])
    return (dxy < xy_frac * half[b]) & (jnp.abs(dz) < z_tol)


def on_table(env, data, a, z_tol: float = 0.008) -> jax.Array:
    pos, half = env.obj_pos(data), jnp.asarray(env.obj_half)
    return jnp.abs(pos[a, 2] - half[a]) < z_tol


def wrap_period(angle: jax.Array, period) -> jax.Array:
    """Angle wrapped to [-period/2, period/2)."""
    return jnp.mod(angle + period / 2, period) - period / 2


def wrap_quarter(angle: jax.Array) -> jax.Array:
    """Angle wrapped to [-pi/4, pi/4) (cube symmetry)."""
    q = jnp.pi / 2
    return jnp.mod(angle + q / 2, q) - q / 2
