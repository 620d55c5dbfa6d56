"""Batched expert rollouts: vmap over envs, lax.scan over control steps, one jit per (env, steps)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjx_envs import expert


def expert_rollout_fn(env, num_steps: int, trace: bool = False):
    """Jitted fn(rngs u32[B, 2]) -> (final State, final ExpertState, trace dict of [T, B, ...] arrays).

    The trace holds per-step subtask index, expert phase, success and (when `trace`) the actions and
    the tool centre point, enough for metrics and for ground-truth annotation replays.
    """

    def one_step(carry, _):
        state, es = carry
        action, es = expert.act(env, state, es)
        state = env.step(state, action)
        out = {
            "subtask": state.info["subtask"],
            "phase": es.phase,
            "success": state.metrics["success"],
        }
        if trace:
            out["action"] = action
            out["ee"] = state.data.qpos[:3]
        return (state, es), out

    def run_one(rng):
        state = env.reset(rng)
        es = expert.init(env, state)
        (state, es), tr = jax.lax.scan(one_step, (state, es), None, length=num_steps)
        return state, es, tr

    @jax.jit
    def run(rngs):
        state, es, tr = jax.vmap(run_one)(rngs)
        return state, es, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), tr)

    return run
