"""Block tasks: `stack_blocks` (a three-block tower in a named colour order) and `place_a2b_left/right`."""

from __future__ import annotations

import jax.numpy as jnp

from mjx_envs.env import GRID_DY
from mjx_envs.tasks.base import Task, color_of, label, on_table, on_top, wrap_quarter

PLACE_MARGIN = 0.004  # release height above the resting pose (m)


class StackBlocks(Task):
    """Stack objs[1] on objs[0], then objs[2] on objs[1]; the fourth block is a distractor."""

    name = "stack_blocks"
    num_subtasks = 2
    num_roles = 3
    max_steps = 110
    num_blocks = 4

    _PHRASES = (
        "stack the {0} block, the {1} block and the {2} block, with {0} at the bottom and {2} on top",
        "build a tower: {0} at the bottom, {1} in the middle, {2} on top",
        "put the {1} block on the {0} block, then the {2} block on the {1} block",
        "stack the blocks from bottom to top in the order {0}, {1}, {2}",
    )

    def conditions(self, env, data, tvars):
        o = tvars["objs"]
        first = on_top(env, data, o[1], o[0]) & on_table(env, data, o[0])
        return jnp.stack([first, first & on_top(env, data, o[2], o[1])])

    def goal(self, env, data, tvars, k):
        o = tvars["objs"]
        obj, base = o[k + 1], o[k]
        pos, half, yaw = env.obj_pos(data), jnp.asarray(env.obj_half), env.obj_yaw(data)
        goal = pos[base] + jnp.array([0.0, 0.0, 1.0]) * (half[base] + half[obj] + PLACE_MARGIN)
        return obj, goal, wrap_quarter(yaw[base] - yaw[obj])

    def reference(self, env, data, tvars, k):
        return tvars["objs"][k].astype(jnp.int32)

    def instruction(self, env, tvars, seed):
        cols = [color_of(env, i) for i in tvars["objs"]]
        return self._PHRASES[seed % len(self._PHRASES)].format(*cols)

    def subtask_texts(self, env, tvars):
        c = [color_of(env, i) for i in tvars["objs"]]
        return [f"place the {c[1]} block on the {c[0]} block", f"place the {c[2]} block on the {c[1]} block"]

    def goal_text(self, env, tvars, k):
        return f"on top of the {label(env, tvars['objs'][k])}"


class PlaceA2B(Task):
    """Put block A (objs[0]) to the left (+y, ego view) or right (-y) of block B (objs[1])."""

    num_subtasks = 1
    num_roles = 2
    max_steps = 70
    num_blocks = 4

    def __init__(self, side: int):
        assert side in (1, -1)
        self.side = side
        self.layout_reserve = side
        self.word = "left" if side > 0 else "right"
        self.name = f"place_a2b_{self.word}"

    def sample_vars(self, rng, num_objects):
        tv = super().sample_vars(rng, num_objects)
        perm = tv["perm"]  # layout slot 0 (free neighbour on `side`) is B
        return {"perm": perm, "objs": jnp.stack([perm[1], perm[0]])}

    def conditions(self, env, data, tvars):
        a, b = tvars["objs"][0], tvars["objs"][1]
        pos = env.obj_pos(data)
        dy = self.side * (pos[a, 1] - pos[b, 1])
        dx = jnp.abs(pos[a, 0] - pos[b, 0])
        ok = (dy > 0.06) & (dy < 0.20) & (dx < 0.05) & on_table(env, data, a) & on_table(env, data, b)
        return ok[None]

    def goal(self, env, data, tvars, k):
        a, b = tvars["objs"][0], tvars["objs"][1]
        pos, half, yaw = env.obj_pos(data), jnp.asarray(env.obj_half), env.obj_yaw(data)
        goal = jnp.stack([pos[b, 0], pos[b, 1] + self.side * GRID_DY, half[a] + PLACE_MARGIN])
        return a, goal, wrap_quarter(yaw[b] - yaw[a])

    def reference(self, env, data, tvars, k):
        return tvars["objs"][1].astype(jnp.int32)

    def instruction(self, env, tvars, seed):
        a, b = (color_of(env, i) for i in tvars["objs"])
        phrases = (
            f"put the {a} block to the {self.word} of the {b} block",
            f"place the {a} block on the {self.word} side of the {b} block",
            f"move the {a} block so that it sits {self.word} of the {b} one",
            f"pick up the {a} block and set it down to the {self.word} of the {b} block",
        )
        return phrases[seed % len(phrases)]

    def subtask_texts(self, env, tvars):
        a, b = (color_of(env, i) for i in tvars["objs"])
        return [f"place the {a} block to the {self.word} of the {b} block"]

    def goal_text(self, env, tvars, k):
        return f"to the {self.word} of the {label(env, tvars['objs'][1])}"
