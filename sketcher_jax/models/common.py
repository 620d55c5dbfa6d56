"""Small helpers shared by the model modules: logical-axis params and remat policies."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax

Array = jax.Array

_POLICIES: dict[str, Callable | None] = {
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}


def remat_policy(name: str) -> Callable | None:
    """'full' recomputes everything in the backward pass; 'dots' keeps matmul outputs."""
    if name not in _POLICIES:
        raise ValueError(f"unknown remat policy {name!r}; expected 'none' or one of {sorted(_POLICIES)}")
    return _POLICIES[name]


def logical_param(
    module: nn.Module, name: str, init: Callable, shape: Sequence[int], axes: Sequence[str | None], dtype
) -> Array:
    """A parameter whose dimensions carry logical axis names (mapped to the mesh by sharding.py)."""
    return module.param(name, nn.with_logical_partitioning(init, tuple(axes)), tuple(shape), dtype)
