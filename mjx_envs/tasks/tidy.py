"""`tidy_table`: put every object on the table (3 to 5 of them) into a tray, one pick and one place
subtask per object (6 to 10 subtasks).

Five objects exist in the scene; an episode uses the first `tvars['num']` of `tvars['objs']` and parks
the others off the table (behind the camera, out of reach), so the count varies without changing array
shapes: the unused subtasks start done (`active_subtasks`). Object objs[i] has its own slot in the
tray (`SLOTS`, spaced so that opening fingers clear the neighbours); subtask 2i ("pick up") is done
once it is held above the table, subtask 2i+1 ("put in the tray") once it rests inside the walls.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mjx_envs import scene
from mjx_envs.tasks import layout
from mjx_envs.tasks.base import Task, held, label, on_fixture, wrap_quarter

MIN_OBJECTS, MAX_OBJECTS = 3, 5
PLACE_MARGIN = 0.004
PICK_LIFT = 0.05  # the pick subtask's goal: this far above the object's resting height (m)
TRAY = scene.FixtureSpec("tray", "wood", (0.085, 0.07, 0.018))
# Slot centres in the tray frame: two columns in y (fingers open along y at placement), three rows in x.
SLOTS = np.array([(0.055, 0.0425), (0.055, -0.0425), (0.0, 0.0425), (0.0, -0.0425), (-0.055, 0.0425)])
TRAY_X, TRAY_Y = (-0.05, 0.05), (-0.12, 0.0, 0.12)  # tray centres: each covers 2 x 2 grid cells
CELL_CLEARANCE = 0.035  # object cells stay this far outside the tray's footprint (m)


class TidyTable(Task):
    """objs[i] (i < num) goes into the tray at SLOTS[i]: pick up (2i), then place in the tray (2i+1)."""

    name = "tidy_table"
    num_subtasks = 2 * MAX_OBJECTS
    num_roles = MAX_OBJECTS
    max_steps = 260
    pick_subtasks = tuple(range(0, 2 * MAX_OBJECTS, 2))

    def scene_config(self):
        blocks = (
            scene.DEFAULT_BLOCKS[0],
            scene.DEFAULT_BLOCKS[1],
            scene.cup("blue"),
            scene.DEFAULT_BLOCKS[3],
            scene.cup("purple"),
        )
        return scene.SceneConfig(blocks=blocks, fixtures=(TRAY,), max_geom_pairs=24, max_contact_points=64)

    def sample_vars(self, rng, num_objects):
        k_perm, k_num = jax.random.split(rng)
        perm = jax.random.permutation(k_perm, num_objects).astype(jnp.int32)
        num = jax.random.randint(k_num, (), MIN_OBJECTS, MAX_OBJECTS + 1).astype(jnp.int32)
        return {"perm": perm, "objs": perm, "num": num}

    def layout(self, env, rng, tvars):
        k_tray, k_jit, k_cells = jax.random.split(rng, 3)
        centres = jnp.asarray([(x, y) for x in TRAY_X for y in TRAY_Y], jnp.float32)
        jit = env.config.layout_jitter
        tray = centres[jax.random.randint(k_tray, (), 0, len(centres))]
        tray = tray + jax.random.uniform(k_jit, (2,), minval=-jit, maxval=jit)
        allowed = layout.cells_clear_of(env, tray, TRAY.footprint, CELL_CLEARANCE)
        slot_xy = layout.grid_cells(env, k_cells, env.num_objects, allowed)
        used = jnp.arange(env.num_objects) < tvars["num"]
        slot_xy = jnp.where(used[:, None], slot_xy, layout.parked(env.num_objects))
        xy = jnp.zeros((env.num_objects, 2)).at[tvars["objs"]].set(slot_xy)
        return xy, tray[None], tvars

    def active_subtasks(self, tvars):
        return jnp.arange(self.num_subtasks) < 2 * tvars["num"]

    def _in_tray(self, env, data, obj):
        return on_fixture(env, data, obj, 0, margin=TRAY.wall + 0.008)

    def conditions(self, env, data, tvars):
        placed = jnp.stack([self._in_tray(env, data, o) for o in tvars["objs"]])  # bool[MAX]
        lifted = jnp.stack([held(env, data, o) for o in tvars["objs"]])
        pick, place = lifted | placed, placed
        unused = jnp.arange(MAX_OBJECTS) >= tvars["num"]
        return jnp.stack([pick | unused, place | unused], axis=1).reshape(-1)

    def goal(self, env, data, tvars, k):
        i = k // 2
        obj = tvars["objs"][i]
        pos, half, yaw = env.obj_pos(data), jnp.asarray(env.obj_half), env.obj_yaw(data)
        up = jnp.concatenate([pos[obj, :2], (half[obj] + PICK_LIFT)[None]])
        slot = env.fix_pos(data)[0, :2] + jnp.asarray(SLOTS, jnp.float32)[i]
        place = jnp.concatenate([slot, (half[obj] + PLACE_MARGIN)[None]])
        is_pick = k % 2 == 0
        return obj, jnp.where(is_pick, up, place), jnp.where(is_pick, 0.0, wrap_quarter(-yaw[obj]))

    def _labels(self, env, tvars):
        return [label(env, o) for o in tvars["objs"][: int(tvars["num"])]]

    def instruction(self, env, tvars, seed):
        names = self._labels(env, tvars)
        listed = ", ".join(f"the {n}" for n in names[:-1]) + f" and the {names[-1]}"
        phrases = (
            "tidy up the table: put everything into the tray",
            "put all the objects on the table into the tray",
            f"clear the table by putting {listed} in the tray",
            f"put {listed} into the tray one by one",
            "clean up the table and put every object in the tray",
        )
        return phrases[seed % len(phrases)]

    def subtask_texts(self, env, tvars):
        texts = []
        for n in self._labels(env, tvars):
            texts += [f"pick up the {n}", f"put the {n} in the tray"]
        return texts

    def goal_text(self, env, tvars, k):
        return "just above where it stands, lifted off the table" if k % 2 == 0 else "inside the tray"

    def scene_objects(self, env, tvars):
        return [label(env, o) for o in tvars["objs"][: int(tvars["num"])]] + ["tray"]
