"""The task abstraction: task variables, geometric subtask conditions, expert goals and text.

A task is a plain Python object (static under jit). Its jittable methods take the env, an `mjx.Data`
and the task variables `tvars` (a dict of arrays sampled by `sample_vars`, stored in
`State.info['task']`); its text methods run on the host with numpy values.

Every subtask is "move object `obj` to `goal`": `goal(env, data, tvars, k)` returns the object id, its
goal centre (world, m) and the yaw change to apply (rad), which drives both the scripted expert and the
ground-truth Visual Sketch. Adding a task = subclass `Task`, fill these in, register it in
`mjx_envs.tasks.TASKS`.

Extensions, all off by default:
  * `pick_subtasks`: subtasks that are "pick up obj": their goal is a point above the object, they
    complete while it is held (no release), and the next subtask must move the same object (the expert
    carries on with it without letting go). This splits a pick-and-place into two subtasks.
  * `active_subtasks`: an episode may use only the first n subtasks (e.g. a random object count);
    the others start done and their conditions must hold.
  * `layout`: where objects and fixtures (`SceneConfig.fixtures`) go; the default is the env's grid.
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
    pick_subtasks: tuple[int, ...] = ()  # subtasks that complete while holding the object

    def scene_config(self) -> scene.SceneConfig:
        return scene.SceneConfig(blocks=scene.DEFAULT_BLOCKS[: self.num_blocks])

    def sample_vars(self, rng: jax.Array, num_objects: int) -> dict[str, jax.Array]:
        """Task variables; must hold 'perm' int32[N] (layout slot -> object) and 'objs' int32[K]."""
        perm = jax.random.permutation(rng, num_objects).astype(jnp.int32)
        return {"perm": perm, "objs": perm[: self.num_roles]}

    def layout(self, env, rng: jax.Array, tvars: dict) -> tuple[jax.Array, jax.Array, dict]:
        """(object xy f32[N, 2], fixture xy f32[F, 2], tvars): objects on distinct jittered grid cells in
        the order of tvars['perm'], no fixtures. Override to place fixtures or to resolve task roles that
        depend on the layout (the returned tvars replace the sampled ones)."""
        slot_xy = env.grid_layout(rng, self.layout_reserve)
        xy = jnp.zeros((env.num_objects, 2)).at[tvars["perm"]].set(slot_xy)
        return xy, jnp.zeros((env.num_fixtures, 2)), tvars

    def active_subtasks(self, tvars) -> jax.Array:
        """bool[S]: the subtasks this episode uses (a prefix); the rest start done."""
        return jnp.ones((self.num_subtasks,), bool)

    def after_reset(self, env, data, tvars: dict[str, jax.Array]) -> dict[str, jax.Array]:
        """Hook to record initial geometry (e.g. a start yaw) in the task variables."""
        return tvars

    @abc.abstractmethod
    def conditions(self, env, data, tvars) -> jax.Array:
        """bool[S]: whether each subtask's goal relation holds now (geometry only)."""

    @abc.abstractmethod
    def goal(self, env, data, tvars, k) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(object id int32[], goal centre f32[3], yaw change f32[]) of subtask `k` (int32[])."""

    def reference(self, env, data, tvars, k) -> jax.Array:
        """int32[]: the object subtask k's goal is defined against ("left of the red block", "on the red
        block"), whose box the ground-truth sketch draws after the moved object's when
        `EnvConfig.reference_box` is on; -1 for none."""
        return jnp.full((), -1, jnp.int32)

    def rotation(self, tvars, k) -> jax.Array:
        """int32[]: the rotation arrow of subtask k's sketch, +1 ccw / -1 cw about world z, 0 none."""
        return jnp.zeros((), jnp.int32)

    @abc.abstractmethod
    def instruction(self, env, tvars: dict[str, np.ndarray], seed: int) -> str:
        """One phrasing (chosen by `seed`) of the task instruction."""

    @abc.abstractmethod
    def subtask_texts(self, env, tvars: dict[str, np.ndarray]) -> list[str]:
        """The text of every active subtask, in order."""

    def goal_text(self, env, tvars: dict[str, np.ndarray], k: int) -> str:
        """Where subtask k's object must end up, in words ("on top of the red block")."""
        return "at its goal"

    def scene_objects(self, env, tvars: dict[str, np.ndarray]) -> list[str]:
        """Labels of what is on the table ("red block", "tray"): every object, then every fixture."""
        return [label(env, i) for i in range(env.num_objects)] + [
            fixture_label(env, f) for f in range(env.num_fixtures)
        ]


def color_of(env, obj) -> str:
    return env.obj_colors[int(obj)]


def label(env, obj) -> str:
    """ "red block", "blue cup": how text names object `obj`."""
    return f"{env.obj_colors[int(obj)]} {env.scene_config.blocks[int(obj)].noun}"


def fixture_label(env, fix) -> str:
    """ "green plate", "tray": how text names fixture `fix` (a lone container goes without colour)."""
    f = env.fixtures[int(fix)]
    return f.name if f.kind == "tray" else f"{f.color} {f.name}"


def on_top(env, data, a, b, xy_frac: float = 0.7, z_tol: float = 0.008) -> jax.Array:
    """bool[]: object `a` rests on object `b` (centres aligned in xy, heights add up)."""
    pos, half = env.obj_pos(data), jnp.asarray(env.obj_half)
    dxy = jnp.linalg.norm(pos[a, :2] - pos[b, :2])
    dz = pos[a, 2] - pos[b, 2] - (half[a] + half[b])
    return (dxy < xy_frac * half[b]) & (jnp.abs(dz) < z_tol)


def on_table(env, data, a, z_tol: float = 0.008) -> jax.Array:
    pos, half = env.obj_pos(data), jnp.asarray(env.obj_half)
    return jnp.abs(pos[a, 2] - half[a]) < z_tol


def on_fixture(env, data, a, f, margin: float = 0.0, z_tol: float = 0.008) -> jax.Array:
    """bool[]: object `a` rests on fixture `f`'s surface with its centre inside the footprint shrunk by
    `margin` (a plate's top; a tray's floor, i.e. the table inside the walls)."""
    pos, half = env.obj_pos(data), jnp.asarray(env.obj_half)
    fpos = env.fix_pos(data)[f]
    inside = jnp.all(jnp.abs(pos[a, :2] - fpos[:2]) < jnp.asarray(env.fix_footprint)[f] - margin)
    dz = pos[a, 2] - jnp.asarray(env.fix_top)[f] - half[a]
    return inside & (jnp.abs(dz) < z_tol)


def held(env, data, a, lift: float = 0.02) -> jax.Array:
    """bool[]: object `a` is off the table by more than `lift` and between the fingers."""
    pos, half = env.obj_pos(data), jnp.asarray(env.obj_half)
    near = jnp.linalg.norm(pos[a] - env.ee_pos(data)) < 0.03
    return (pos[a, 2] > half[a] + lift) & near


def wrap_period(angle: jax.Array, period) -> jax.Array:
    """Angle wrapped to [-period/2, period/2)."""
    return jnp.mod(angle + period / 2, period) - period / 2


def wrap_quarter(angle: jax.Array) -> jax.Array:
    """Angle wrapped to [-pi/4, pi/4) (cube symmetry)."""
    q = jnp.pi / 2
    return jnp.mod(angle + q / 2, q) - q / 2
