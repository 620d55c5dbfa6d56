"""Helpers shared by the model tests."""

import jax.numpy as jnp
import numpy as np

PREFIX = (5, 6)  # prefix lengths of sample 0 (reasoning) and sample 1 (action) in the shared batch


def prefix_obs(obs, lengths, extra: int = 0):
    """The observation cut to its first `lengths[i] + extra` text tokens (ar on the extra ones)."""
    L_ = obs.tokens.shape[1]
    n = np.asarray(lengths)[:, None]
    keep = np.arange(L_)[None] < n + extra
    gen = keep & (np.arange(L_)[None] >= n)
    return obs.replace(
        tokens=jnp.where(keep, obs.tokens, 0), input_mask=jnp.asarray(keep), ar_mask=jnp.asarray(gen)
    )
