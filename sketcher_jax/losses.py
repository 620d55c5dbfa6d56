"""Action-Sketcher losses: text cross-entropy (gate + reasoning) and flow-matching MSE.

Both are masked per sample so one batch mixes reasoning and action samples:
  loss = w_text * CE(gate + reasoning tokens) + w_action * MSE(velocity),
each term a mean over its own valid elements (0 when a batch has none).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def shifted_targets(tokens: jax.Array, loss_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Position i predicts token i+1: (targets i32[B, L], weights f32[B, L]); last weight is 0."""
    targets = jnp.concatenate([tokens[:, 1:], jnp.zeros_like(tokens[:, :1])], axis=1)
    weights = jnp.concatenate([loss_mask[:, 1:], jnp.zeros_like(loss_mask[:, :1])], axis=1)
    return targets, weights.astype(jnp.float32)


def chunked_cross_entropy(
    hidden: jax.Array, embedding: jax.Array, targets: jax.Array, weights: jax.Array, chunk: int = 128
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Sum of weighted CE, count of correct argmax predictions, per-position argmax.

    hidden f32/bf16[B, L, D], embedding [V, D] (tied logits), targets i32[B, L], weights f32[B, L].
    Logits are computed in fp32 a chunk of positions at a time under `jax.checkpoint`, so the
    [B, L, V] tensor is never stored for the backward pass (V is 257k for PaliGemma).
    Returns (ce_sum f32[], correct f32[], argmax i32[B, L]).
    """
    B, L, D = hidden.shape
    chunk = min(chunk, L)
    pad = (-L) % chunk
    if pad:
        hidden = jnp.pad(hidden, ((0, 0), (0, pad), (0, 0)))
        targets = jnp.pad(targets, ((0, 0), (0, pad)))
        weights = jnp.pad(weights, ((0, 0), (0, pad)))
    n = hidden.shape[1] // chunk

    def split(x):
        return jnp.moveaxis(x.reshape(B, n, chunk, *x.shape[2:]), 1, 0)

    @jax.checkpoint
    def one(args):
        h, y, w = args
        logits = jnp.einsum("BTD,VD->BTV", h.astype(jnp.float32), embedding.astype(jnp.float32))
        logp = jax.nn.log_softmax(logits, axis=-1)
        nll = -jnp.take_along_axis(logp, y[..., None], axis=-1)[..., 0]
        pred = jnp.argmax(logits, axis=-1)
        return jnp.sum(nll * w), jnp.sum((pred == y) * w), pred

    ce, correct, pred = jax.lax.map(one, (split(hidden), split(targets), split(weights)))
    pred = jnp.moveaxis(pred, 0, 1).reshape(B, -1)[:, :L]
    return ce.sum(), correct.sum(), pred


def flow_matching_loss(
    velocity: jax.Array, target: jax.Array, mask: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Mean squared velocity error over valid elements: velocity/target f32[B, H, A], mask bool[B, H, A].
    Returns (loss, number of valid elements)."""
    mask = mask.astype(jnp.float32)
    count = mask.sum()
    err = jnp.square(velocity.astype(jnp.float32) - target.astype(jnp.float32))
    return jnp.sum(err * mask) / jnp.maximum(count, 1.0), count
