"""Int8 weight-only quantisation of the Gemma matrices for inference (issue 15).

Decoding at batch 1 reads every weight once per token, so most of its time is the weight read: about
5 GB of bf16 per token for pi0, 1.72 of its 2.66 ms on an H100. Storing the trunk's matrices as int8 with
one fp32 scale per output channel halves the bytes to read. `quantize_params(params)` turns every trunk
matrix (attention, MLP, the tied embedding; every stream, so the action expert too) into an `Int8Weight`;
the Gemma modules multiply by every matrix through `qeinsum(spec, x, w, dtype)`, so one model definition
serves both layouts. It feeds the matmul the int8 values converted to the compute dtype and rescales its
output, so that XLA can fuse the conversion into the matmul's weight read (`benchmarks/agent_bench.py
--quantize int8` shows whether it does). The vision tower and the small action heads stay as they are
(they run once per decision, not once per token).

Scales are symmetric absmax over each matrix's contracted axes (kept as size-1 axes), so the scale
broadcasts against the int8 values whatever the leading layer or stream axes are.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
from flax import struct, traverse_util

QUANTIZE_MODES = (None, "int8")

# Trunk matrix name (without the stream suffix `_1`, ...) -> its contracted axes, counted from the end,
# so that stacked layers ([L, ...]) and unrolled ones share the table.
CONTRACTED = {
    "q_einsum": (-2,),  # [N, D, H]
    "kv_einsum": (-2,),  # [2, K, D, H]
    "attn_vec_einsum": (-3, -2),  # [N, H, D]
    "gating_einsum": (-2,),  # [2, D, F]
    "linear": (-2,),  # [F, D]
    "input_embedding": (-1,),  # [V, D]: rows are looked up and contracted over D for the logits
}
_NAME = re.compile(r"^(?P<base>[a-z_]+?)(_\d+)?$")


@struct.dataclass
class Int8Weight:
    """A matrix as int8 values and an fp32 scale with the contracted axes kept at size 1."""

    q: jax.Array  # int8, the matrix's shape
    scale: jax.Array  # float32, the matrix's shape with contracted axes of size 1

    @property
    def shape(self) -> tuple[int, ...]:
        return self.q.shape


def quantize(w: jax.Array, axes: tuple[int, ...]) -> Int8Weight:
    """Symmetric absmax int8 of `w` with one scale per slice over `axes`; all-zero slices get scale 1."""
    w = jnp.asarray(w, jnp.float32)
    amax = jnp.max(jnp.abs(w), axis=axes, keepdims=True)
    scale = jnp.where(amax > 0, amax / 127.0, 1.0)
    q = jnp.clip(jnp.round(w / scale), -127, 127).astype(jnp.int8)
    return Int8Weight(q, scale)


def qeinsum(spec: str, x: jax.Array, w, dtype) -> jax.Array:
    """`jnp.einsum(spec, x, w.astype(dtype))` for a float `w`. For an `Int8Weight`, the int8 values enter
    the matmul converted to `dtype` and the per-channel scale multiplies its fp32 output: a bare convert
    is what XLA fuses into the GEMM's operand read, while a rescale before the matmul made it write a
    dequantised copy of every matrix per call (H100, 2026-12-22: 6.29 ms/token against bf16's 2.69).
    `spec`'s second operand must be `w`, with its scale's contracted axes the ones missing from the output.
    """
    if not isinstance(w, Int8Weight):
        return jnp.einsum(spec, x, w.astype(dtype))
    inputs, out = spec.replace(" ", "").split("->")
    w_axes = inputs.split(",")[1]
    if len(w_axes) != w.scale.ndim or any(n != 1 for a, n in zip(w_axes, w.scale.shape) if a not in out):
        raise ValueError(f"qeinsum: {spec!r} contracts other axes of w than its scale {w.scale.shape}")
    y = jnp.einsum(spec, x, w.q.astype(dtype), preferred_element_type=jnp.float32)
    kept = "".join(a for a in w_axes if a in out)
    order = "".join(a for a in out if a in kept)
    scale = jnp.einsum(f"{kept}->{order}", w.scale.reshape([w.scale.shape[w_axes.index(a)] for a in kept]))
    scale = scale.reshape([scale.shape[order.index(a)] if a in order else 1 for a in out])
    return (y * scale).astype(jnp.result_type(x.dtype, dtype))


def take_rows(w, rows: jax.Array) -> jax.Array:
    """`w[rows]` in fp32 for an embedding table, quantised or not (the lookup reads int8 rows)."""
    if isinstance(w, Int8Weight):
        return jnp.take(w.q, rows, axis=0).astype(jnp.float32) * jnp.take(w.scale, rows, axis=0)
    return jnp.take(w, rows, axis=0).astype(jnp.float32)


def contracted_axes(path: str) -> tuple[int, ...] | None:
    """The contracted axes of the trunk matrix at flat param `path` (`.../attn/q_einsum`), or None
    for a parameter that is not quantised (norms, the vision tower, the action heads)."""
    parts = path.split("/")
    if parts[0] != "llm":
        return None
    m = _NAME.match(parts[-1])
    return CONTRACTED.get(m["base"]) if m else None


def check_mode(mode: str | None) -> str | None:
    if mode not in QUANTIZE_MODES:
        raise ValueError(f"quantize must be one of {QUANTIZE_MODES}, got {mode!r}")
    return mode


@jax.jit
def _quantize_flat(flat: dict) -> dict:
    return {p: quantize(v, axes) if (axes := contracted_axes(p)) else v for p, v in flat.items()}


def quantize_params(params, mode: str | None = "int8"):
    """`params` with every trunk matrix as an `Int8Weight` (mode "int8"), or unchanged (mode None).
    Runs jitted on the device the params are on."""
    if check_mode(mode) is None:
        return params
    flat = traverse_util.flatten_dict(params, sep="/")
    if not any(contracted_axes(p) for p in flat):
        raise ValueError("quantize_params: no Gemma trunk matrices (llm/...) in these params")
    return traverse_util.unflatten_dict(_quantize_flat(flat), sep="/")
