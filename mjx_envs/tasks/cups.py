"""`place_cups_on_plates`: put each of two cups on the plate nearest to it, among three plates.

The plates are fixtures on grid cells; the layout is drawn so that each cup has one clearly nearest
plate (by `NEAREST_MARGIN`) and the two nearest plates differ, so "its nearest plate" is unambiguous.
The assignment is resolved once, from the initial layout (tvars['plates']).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjx_envs import scene
from mjx_envs.tasks import layout
from mjx_envs.tasks.base import Task, fixture_label, label, on_fixture, wrap_quarter

PLACE_MARGIN = 0.004  # release height above the resting pose (m)
NEAREST_MARGIN = 0.025  # the nearest plate is at least this much nearer than the next one (m)
CANDIDATES = 16  # candidate layouts per episode


class PlaceCupsOnPlates(Task):
    """objs[k] (a cup) goes onto fixture plates[k], the plate nearest to it at reset, k = 0, 1."""

    name = "place_cups_on_plates"
    num_subtasks = 2
    num_roles = 2
    max_steps = 100

    _PHRASES = (
        "put each cup on the plate nearest to it",
        "place the two cups on their closest plates",
        "move the {0} cup and the {1} cup onto the plates closest to them",
        "put the {0} cup on its nearest plate, then do the same with the {1} cup",
        "set every cup down on the plate that is closest to it",
    )

    def scene_config(self):
        return scene.SceneConfig(
            blocks=(scene.cup("red"), scene.cup("blue")),
            fixtures=(scene.plate("white"), scene.plate("green"), scene.plate("yellow")),
            max_geom_pairs=12,
        )

    def sample_vars(self, rng, num_objects):
        first = jax.random.bernoulli(rng).astype(jnp.int32)  # which cup is placed first
        objs = jnp.stack([first, 1 - first])
        return {"perm": objs, "objs": objs, "plates": jnp.zeros(2, jnp.int32)}

    def layout(self, env, rng, tvars):
        n, f = env.num_objects, env.num_fixtures
        xy = jax.vmap(lambda k: layout.grid_cells(env, k, n + f))(jax.random.split(rng, CANDIDATES))

        def resolve(cand):
            d = jnp.linalg.norm(cand[:n, None] - cand[None, n:], axis=-1)  # [cups, plates]
            near, margin = jax.vmap(lambda row: layout.second_smallest_gap(row, jnp.ones(f, bool)))(d)
            valid = (near[0] != near[1]) & jnp.all(margin > NEAREST_MARGIN)
            return near, valid, jnp.min(margin)

        near, valid, score = jax.vmap(resolve)(xy)
        c = layout.best(valid, score)
        plates = near[c][tvars["objs"]]
        return xy[c, :n], xy[c, n:], {**tvars, "plates": plates.astype(jnp.int32)}

    def conditions(self, env, data, tvars):
        o, p = tvars["objs"], tvars["plates"]
        return jnp.stack([on_fixture(env, data, o[k], p[k], margin=0.015) for k in range(2)])

    def goal(self, env, data, tvars, k):
        obj, plate = tvars["objs"][k], tvars["plates"][k]
        half, yaw = jnp.asarray(env.obj_half), env.obj_yaw(data)
        top = jnp.asarray(env.fix_top)[plate]
        goal = env.fix_pos(data)[plate] + jnp.array([0.0, 0.0, 1.0]) * (top + half[obj] + PLACE_MARGIN)
        return obj, goal, wrap_quarter(-yaw[obj])

    def _names(self, env, tvars):
        cups = [env.obj_colors[int(i)] for i in tvars["objs"]]
        plates = [fixture_label(env, p) for p in tvars["plates"]]
        return cups, plates

    def instruction(self, env, tvars, seed):
        cups, _ = self._names(env, tvars)
        return self._PHRASES[seed % len(self._PHRASES)].format(*cups)

    def subtask_texts(self, env, tvars):
        _, plates = self._names(env, tvars)
        return [f"place the {label(env, o)} on the {p}" for o, p in zip(tvars["objs"], plates)]

    def goal_text(self, env, tvars, k):
        return f"on the {fixture_label(env, tvars['plates'][k])}, the plate nearest to it"
