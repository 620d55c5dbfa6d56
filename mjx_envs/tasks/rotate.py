"""`rotate_object`: turn a marked bar by +90 (counter-clockwise seen from above) or -90 degrees in place."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjx_envs import scene
from mjx_envs.tasks.base import Task, color_of, on_table, wrap_period

TWO_PI = 2 * jnp.pi


class RotateObject(Task):
    """objs[0] (one of two marked bars) must end at its start yaw + dir * 90 deg, near its start position."""

    name = "rotate_object"
    num_subtasks = 1
    num_roles = 1
    max_steps = 60
    rotates = True
    yaw_tol = 0.2  # rad
    xy_tol = 0.04  # m

    def scene_config(self):
        return scene.SceneConfig(blocks=scene.BARS + (scene.DEFAULT_BLOCKS[1], scene.DEFAULT_BLOCKS[3]))

    def sample_vars(self, rng, num_objects):
        k0, k1, k2 = jax.random.split(rng, 3)
        perm = jax.random.permutation(k0, num_objects).astype(jnp.int32)
        target = jax.random.bernoulli(k1).astype(jnp.int32)  # bar 0 or bar 1
        direction = jnp.where(jax.random.bernoulli(k2), 1.0, -1.0)
        z = jnp.zeros(())
        return {"perm": perm, "objs": target[None], "dir": direction, "yaw0": z, "xy0": jnp.zeros(2)}

    def after_reset(self, env, data, tvars):
        o = tvars["objs"][0]
        return {**tvars, "yaw0": env.obj_yaw(data)[o], "xy0": env.obj_pos(data)[o, :2]}

    def _yaw_error(self, env, data, tvars):
        o = tvars["objs"][0]
        target = tvars["yaw0"] + tvars["dir"] * jnp.pi / 2
        return wrap_period(target - env.obj_yaw(data)[o], TWO_PI)

    def conditions(self, env, data, tvars):
        o = tvars["objs"][0]
        near = jnp.linalg.norm(env.obj_pos(data)[o, :2] - tvars["xy0"]) < self.xy_tol
        ok = (jnp.abs(self._yaw_error(env, data, tvars)) < self.yaw_tol) & near & on_table(env, data, o)
        return ok[None]

    def goal(self, env, data, tvars, k):
        o = tvars["objs"][0]
        half = jnp.asarray(env.obj_half)[o]
        goal = jnp.concatenate([tvars["xy0"], jnp.reshape(half + 0.004, (1,))])
        return o, goal, self._yaw_error(env, data, tvars)

    def rotation(self, tvars, k):
        return jnp.sign(tvars["dir"]).astype(jnp.int32)

    def _words(self, env, tvars):
        c = color_of(env, tvars["objs"][0])
        ccw = float(tvars["dir"]) > 0
        return c, ("counter-clockwise" if ccw else "clockwise")

    def instruction(self, env, tvars, seed):
        c, way = self._words(env, tvars)
        phrases = (
            f"rotate the {c} bar 90 degrees {way}",
            f"turn the {c} bar a quarter turn {way}",
            f"spin the {c} bar by 90 degrees {way} and put it back where it was",
            f"rotate the {c} bar by a right angle, {way} as seen from above",
        )
        return phrases[seed % len(phrases)]

    def subtask_texts(self, env, tvars):
        c, way = self._words(env, tvars)
        return [f"rotate the {c} bar 90 degrees {way}"]

    def goal_text(self, env, tvars, k):
        return "back where it stands now"
