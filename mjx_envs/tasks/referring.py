"""`pick_place_referring`: put the block named by a referring expression into the bin.

The instruction names the block only by its relation to another object: the block closest to / farthest
from the cup, or the block (just) left / right of a coloured block, left and right as seen in the ego
view (+y is left). The relation and the reference are sampled, then the layout is drawn so that exactly
one block fits (superlatives win by `REFER_MARGIN`; "left of" means the one block in the reference's row
on that side), and the target is resolved from it (tvars['objs'] = [target, reference]). Subtask texts
name the resolved block, so the reasoning is where the reference gets resolved.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjx_envs import scene
from mjx_envs.tasks import layout
from mjx_envs.tasks.base import Task, label, on_fixture, wrap_quarter

PLACE_MARGIN = 0.004
REFER_MARGIN = 0.03  # superlatives: the target beats the runner-up by this much (m)
ROW_DX = 0.05  # "left of": same row means |dx| below this (grid rows are 0.10 apart)
SIDE_DY = 0.06  # ... and at least this far to the side
CANDIDATES = 32
CLOSEST, FARTHEST, LEFT_OF, RIGHT_OF = range(4)
RELATIONS = ("closest", "farthest", "left", "right")
BIN = scene.FixtureSpec("tray", "wood", (0.05, 0.05, 0.018), noun="bin")


class PickPlaceReferring(Task):
    """Object 0 is a cup (the reference of closest / farthest), objects 1-4 are blocks."""

    name = "pick_place_referring"
    num_subtasks = 1
    num_roles = 2
    max_steps = 60

    _PHRASES = {
        CLOSEST: (
            "put the block closest to the cup in the bin",
            "pick up the block that is nearest to the cup and drop it into the bin",
            "move the item next to the cup into the bin",
            "find the block nearest the cup and put it in the bin",
        ),
        FARTHEST: (
            "put the block farthest from the cup in the bin",
            "pick up the block that is furthest away from the cup and put it into the bin",
            "take the block at the greatest distance from the cup and put it into the bin",
            "find the block farthest from the cup and drop it in the bin",
        ),
        LEFT_OF: (
            "put the block to the left of the {ref} in the bin",
            "move the block left of the {ref} into the bin",
            "pick up the block just left of the {ref} and drop it into the bin",
            "find the block on the left side of the {ref} and put it in the bin",
        ),
        RIGHT_OF: (
            "put the block to the right of the {ref} in the bin",
            "move the block right of the {ref} into the bin",
            "pick up the block just right of the {ref} and drop it into the bin",
            "find the block on the right side of the {ref} and put it in the bin",
        ),
    }

    def scene_config(self):
        blocks = (scene.cup("purple"),) + tuple(scene.DEFAULT_BLOCKS[:4])
        return scene.SceneConfig(blocks=blocks, fixtures=(BIN,), max_geom_pairs=16)

    def sample_vars(self, rng, num_objects):
        rel = jax.random.randint(rng, (), 0, len(RELATIONS)).astype(jnp.int32)
        z = jnp.zeros((), jnp.int32)
        return {"perm": jnp.arange(num_objects, dtype=jnp.int32), "objs": jnp.stack([z, z]), "relation": rel}

    def _resolve(self, xy, ref, rel):
        """(target, valid, score) of one candidate layout (object xy f32[N, 2])."""
        n = xy.shape[0]
        ids = jnp.arange(n)
        blocks = (ids >= 1) & (ids != ref)
        d = jnp.linalg.norm(xy - xy[ref], axis=1)
        near, near_margin = layout.second_smallest_gap(d, blocks)
        far, far_margin = layout.second_smallest_gap(-d, blocks)
        dx, dy = xy[:, 0] - xy[ref, 0], xy[:, 1] - xy[ref, 1]
        side = jnp.where(rel == LEFT_OF, 1.0, -1.0)
        beside = blocks & (jnp.abs(dx) < ROW_DX) & (side * dy > SIDE_DY)
        beside_t = jnp.argmax(beside).astype(jnp.int32)
        target = jnp.select([rel == CLOSEST, rel == FARTHEST], [near, far], beside_t)
        margin = jnp.select([rel == CLOSEST, rel == FARTHEST], [near_margin, far_margin], 1.0)
        valid = jnp.where(rel <= FARTHEST, margin > REFER_MARGIN, jnp.sum(beside) == 1)
        return target, valid, margin

    def layout(self, env, rng, tvars):
        n = env.num_objects
        k_ref, k_xy = jax.random.split(rng)
        rel = tvars["relation"]
        refs = jnp.where(rel <= FARTHEST, 0, jax.random.randint(k_ref, (CANDIDATES,), 1, n))
        xy = jax.vmap(lambda k: layout.grid_cells(env, k, n + 1))(jax.random.split(k_xy, CANDIDATES))
        target, valid, score = jax.vmap(self._resolve, in_axes=(0, 0, None))(xy[:, :n], refs, rel)
        c = layout.best(valid, score)
        objs = jnp.stack([target[c], refs[c]]).astype(jnp.int32)
        return xy[c, :n], xy[c, n:], {**tvars, "objs": objs}

    def conditions(self, env, data, tvars):
        target = tvars["objs"][0]
        return on_fixture(env, data, target, 0, margin=BIN.wall + 0.01)[None]

    def goal(self, env, data, tvars, k):
        target = tvars["objs"][0]
        half, yaw = jnp.asarray(env.obj_half), env.obj_yaw(data)
        goal = env.fix_pos(data)[0] + jnp.array([0.0, 0.0, 1.0]) * (half[target] + PLACE_MARGIN)
        return target, goal, wrap_quarter(-yaw[target])

    def instruction(self, env, tvars, seed):
        phrases = self._PHRASES[int(tvars["relation"])]
        return phrases[seed % len(phrases)].format(ref=label(env, tvars["objs"][1]))

    def subtask_texts(self, env, tvars):
        target, ref = (label(env, o) for o in tvars["objs"])
        how = ("closest to", "farthest from", "left of", "right of")[int(tvars["relation"])]
        return [f"put the {target}, the block {how} the {ref}, in the bin"]

    def goal_text(self, env, tvars, k):
        return "inside the bin"
