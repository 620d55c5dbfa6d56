"""Layout helpers for tasks that place fixtures or need a layout with a geometric property.

Layouts stay on the env's grid of cells (distinct cells keep open fingers clear of neighbours). A task
that needs a property of the layout (e.g. "each cup has one clearly nearest plate") draws K candidate
layouts at once and keeps the best valid one (`best`): vectorised rejection sampling, branch-free.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

PARK_X = -0.8  # objects an episode does not use wait here: behind the ego camera, out of reach


def grid_cells(env, rng: jax.Array, n: int, allowed: jax.Array | None = None) -> jax.Array:
    """f32[n, 2]: n distinct random grid cells (jittered), taken from the `allowed` ones (bool[C]) first."""
    k_pick, k_jit = jax.random.split(rng)
    score = jax.random.uniform(k_pick, (len(env.cells),))
    if allowed is not None:
        score = jnp.where(allowed, score, score - 2.0)
    _, idx = jax.lax.top_k(score, n)
    jit = env.config.layout_jitter
    return jnp.asarray(env.cells)[idx] + jax.random.uniform(k_jit, (n, 2), minval=-jit, maxval=jit)


def cells_clear_of(env, centre: jax.Array, footprint, clearance: float) -> jax.Array:
    """bool[C]: cells whose centre is more than `clearance` outside the rectangle of half-extent
    `footprint` (x, y) around `centre` (xy)."""
    rel = jnp.abs(jnp.asarray(env.cells) - centre) - jnp.asarray(footprint)
    return jnp.max(rel, axis=1) > clearance


def best(valid: jax.Array, score: jax.Array) -> jax.Array:
    """int32[]: index of the valid candidate with the highest score (candidate 0 if none is valid)."""
    return jnp.argmax(jnp.where(valid, score, -jnp.inf)).astype(jnp.int32)


def parked(num: int) -> jax.Array:
    """f32[num, 2]: parking spots off the table for objects an episode does not use."""
    return jnp.stack([jnp.full((num,), PARK_X), -0.3 + 0.15 * jnp.arange(num)], axis=1)


def second_smallest_gap(d: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(argmin, margin) of d[M] over `mask`: the smallest entry and how much smaller it is than the next."""
    d = jnp.where(mask, d, jnp.inf)
    i = jnp.argmin(d)
    second = jnp.min(jnp.where(jnp.arange(d.shape[0]) == i, jnp.inf, d))
    return i.astype(jnp.int32), second - d[i]
