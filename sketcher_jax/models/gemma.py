"""Gemma decoder blocks arranged as pi0's mixture of transformers (MoT).

Several *streams* (here: the language backbone and the action expert) each have their own
weights (norms, projections, MLP) but share one self-attention over the concatenation of
their tokens. A stream may be absent from a call (`None`): reasoning decode runs the
backbone alone, action sampling runs the expert alone against the backbone's KV cache.

Parameter names follow the Gemma release (`q_einsum`, `kv_einsum`, `attn_vec_einsum`,
`gating_einsum`, `linear`, `pre_attention_norm`, `pre_ffw_norm`, `final_norm`,
`input_embedding`); stream i > 0 carries the suffix `_i`, as in openpi checkpoints.

KV cache: `k, v` are f32/bf16[layers, B, S, K, H]. A call with a cache either attends to
`concat(cache, new)` without changing it (`write_index=None`, used by action sampling), or
writes the new keys into the fixed-size buffer at `write_index` and attends to the buffer
(reasoning decode). The caller supplies the boolean attention mask over the keys.

Weights may be `quantize.Int8Weight`s (int8 weight-only inference, `quantize_params`): every matrix is
read through `quantize.qeinsum`, a plain einsum for float weights.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from sketcher_jax.models.common import Array, logical_param, remat_policy
from sketcher_jax.models.quantize import qeinsum, take_rows

REMAT_POLICIES = ("none", "full", "dots")


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    """One transformer stream. Streams of one MoT share depth, heads, kv heads and head_dim."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"GemmaConfig.{f.name} must be a positive int, got {v!r}")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"GemmaConfig: num_heads={self.num_heads} must be a multiple of "
                f"num_kv_heads={self.num_kv_heads}"
            )


GEMMA_2B = GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256)
GEMMA_300M = GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256)


def check_streams(configs: Sequence[GemmaConfig]) -> None:
    """Streams that share attention must agree on the attention geometry."""
    first = configs[0]
    for i, c in enumerate(configs[1:], 1):
        for name in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            if getattr(c, name) != getattr(first, name):
                raise ValueError(
                    f"stream {i} has {name}={getattr(c, name)} but stream 0 has {getattr(first, name)}; "
                    "mixture-of-transformers streams share attention and depth"
                )


def _suffix(i: int) -> str:
    return "" if i == 0 else f"_{i}"


class RMSNorm(nn.Module):
    """Gemma RMSNorm: x * rsqrt(mean(x^2) + eps) * (1 + scale), statistics in fp32."""

    param_dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        scale = logical_param(
            self, "scale", nn.initializers.zeros, (x.shape[-1],), ("norm",), self.param_dtype
        )
        x32 = x.astype(jnp.float32)
        y = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + 1e-6)
        return (y * (1.0 + scale.astype(jnp.float32))).astype(x.dtype)


def apply_rope(x: Array, positions: Array, max_wavelength: float = 10_000.0) -> Array:
    """Rotary embedding of x [B, T, N, H] at integer positions [B, T] (half-split layout)."""
    half = x.shape[-1] // 2
    freq = max_wavelength ** (-jnp.arange(half, dtype=jnp.float32) * 2.0 / x.shape[-1])
    angle = positions[..., None].astype(jnp.float32) * freq  # [B, T, half]
    sin, cos = jnp.sin(angle)[..., None, :], jnp.cos(angle)[..., None, :]
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


def attention_impl(name: str, dtype, q_len: int = 0, kv_len: int = 0) -> str | None:
    """'auto' picks cuDNN's fused kernel on GPU for half-precision compute, XLA elsewhere. cuDNN's
    masked backward pass needs even query and key lengths, so odd lengths also take the XLA path."""
    if name == "auto":
        half = jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
        even = q_len % 2 == 0 and kv_len % 2 == 0
        return "cudnn" if half and even and jax.default_backend() == "gpu" else "xla"
    if name not in ("xla", "cudnn"):
        raise ValueError(f"attention implementation must be 'auto', 'xla' or 'cudnn', got {name!r}")
    return name


def _constant_head(x: Array, n: int) -> Array:
    """x [B, S, ...] with its first n rows under stop_gradient."""
    return jnp.concatenate([jax.lax.stop_gradient(x[:, :n]), x[:, n:]], axis=1)


class Attention(nn.Module):
    """Self-attention shared by all present streams; per-stream projections. With `layer` (unrolled
    decoding) `cache` holds every layer's buffer [L, B, S, K, H] and this layer writes its rows in place.
    `insulate`: gradients do not flow from the later streams into stream 0 through its keys and values
    (the forward pass is unchanged)."""

    configs: Sequence[GemmaConfig]
    dtype: jnp.dtype = jnp.float32
    param_dtype: jnp.dtype = jnp.float32
    implementation: str = "auto"
    insulate: bool = False

    @nn.compact
    def __call__(self, xs, positions, mask, cache, write_index, layer=None):
        c0 = self.configs[0]
        N, K, H = c0.num_heads, c0.num_kv_heads, c0.head_dim
        init = nn.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=())
        qs, ks, vs = [], [], []
        for i, (x, c) in enumerate(zip(xs, self.configs)):
            if x is None:
                continue
            wq = logical_param(
                self,
                f"q_einsum{_suffix(i)}",
                init,
                (N, c.width, H),
                ("heads", "embed", "head_dim"),
                self.param_dtype,
            )
            wkv = logical_param(
                self,
                f"kv_einsum{_suffix(i)}",
                nn.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0,)),
                (2, K, c.width, H),
                (None, "kv_heads", "embed", "head_dim"),
                self.param_dtype,
            )
            x = x.astype(self.dtype)
            qs.append(qeinsum("BTD,NDH->BTNH", x, wq, self.dtype))
            kv = qeinsum("BSD,CKDH->CBSKH", x, wkv, self.dtype)
            ks.append(kv[0])
            vs.append(kv[1])
        q = apply_rope(jnp.concatenate(qs, axis=1), positions) * jnp.asarray(H**-0.5, self.dtype)
        k = apply_rope(jnp.concatenate(ks, axis=1), positions)
        v = jnp.concatenate(vs, axis=1)

        if cache is None:
            new_cache, keys, values = (k, v), k, v
        elif write_index is None:
            keys = jnp.concatenate([cache[0].astype(self.dtype), k], axis=1)
            values = jnp.concatenate([cache[1].astype(self.dtype), v], axis=1)
            new_cache = (k, v)
        elif layer is not None:  # the buffer of every layer [L, B, S, K, H]: write this layer's rows in place
            at = (layer, 0, write_index, 0, 0)
            ck = jax.lax.dynamic_update_slice(cache[0], k[None].astype(cache[0].dtype), at)
            cv = jax.lax.dynamic_update_slice(cache[1], v[None].astype(cache[1].dtype), at)
            new_cache, keys, values = (ck, cv), ck[layer].astype(self.dtype), cv[layer].astype(self.dtype)
        else:
            ck = jax.lax.dynamic_update_slice_in_dim(cache[0], k.astype(cache[0].dtype), write_index, axis=1)
            cv = jax.lax.dynamic_update_slice_in_dim(cache[1], v.astype(cache[1].dtype), write_index, axis=1)
            new_cache, keys, values = (ck, cv), ck.astype(self.dtype), cv.astype(self.dtype)

        T0 = 0 if xs[0] is None else xs[0].shape[1]
        if self.insulate and cache is None and 0 < T0 < q.shape[1]:
            # Knowledge insulation: the later streams read stream 0's keys and values as constants, so
            # their losses train their own weights and not the backbone (or the tower below it).
            out = jnp.concatenate(
                [
                    self._attend(q[:, :T0], keys, values, mask[:, :T0]),
                    self._attend(
                        q[:, T0:], _constant_head(keys, T0), _constant_head(values, T0), mask[:, T0:]
                    ),
                ],
                axis=1,
            )
        else:
            out = self._attend(q, keys, values, mask)  # [B, T, N, H]

        outs, start = [], 0
        for i, (x, c) in enumerate(zip(xs, self.configs)):
            if x is None:
                outs.append(None)
                continue
            wo = logical_param(
                self,
                f"attn_vec_einsum{_suffix(i)}",
                init,
                (N, H, c.width),
                ("heads", "head_dim", "embed"),
                self.param_dtype,
            )
            seg = out[:, start : start + x.shape[1]]
            start += x.shape[1]
            outs.append(qeinsum("BTNH,NHD->BTD", seg, wo, self.dtype))
        return outs, new_cache

    def _attend(self, q, keys, values, mask):
        """[B, T, N, H] attention of queries q to keys / values [B, S, K, H] under mask bool[B, T, S]."""
        return jax.nn.dot_product_attention(
            q,
            keys,
            values,
            mask=mask[:, None],
            scale=1.0,
            implementation=attention_impl(self.implementation, self.dtype, q.shape[1], keys.shape[1]),
        )


class FeedForward(nn.Module):
    """GeGLU MLP: linear(gelu(x W_gate) * (x W_up))."""

    config: GemmaConfig
    dtype: jnp.dtype = jnp.float32
    param_dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        c = self.config
        w_gating = logical_param(
            self,
            "gating_einsum",
            nn.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0,)),
            (2, c.width, c.mlp_dim),
            (None, "embed", "mlp"),
            self.param_dtype,
        )
        w_linear = logical_param(
            self,
            "linear",
            nn.initializers.lecun_normal(),
            (c.mlp_dim, c.width),
            ("mlp", "embed"),
            self.param_dtype,
        )
        h = qeinsum("BTD,CDF->CBTF", x.astype(self.dtype), w_gating, self.dtype)
        h = jax.nn.gelu(h[0], approximate=True) * h[1]
        return qeinsum("BTF,FD->BTD", h, w_linear, self.dtype)


class Block(nn.Module):
    """One MoT layer: per-stream pre-norms and MLPs around the shared attention."""

    configs: Sequence[GemmaConfig]
    dtype: jnp.dtype = jnp.float32
    param_dtype: jnp.dtype = jnp.float32
    implementation: str = "auto"
    insulate: bool = False

    @nn.compact
    def __call__(self, xs, positions, mask, cache, write_index, layer=None):
        normed = [
            None if x is None else RMSNorm(self.param_dtype, name=f"pre_attention_norm{_suffix(i)}")(x)
            for i, x in enumerate(xs)
        ]
        attn, new_cache = Attention(
            self.configs, self.dtype, self.param_dtype, self.implementation, self.insulate, name="attn"
        )(normed, positions, mask, cache, write_index, layer)
        out = []
        for i, (x, a, c) in enumerate(zip(xs, attn, self.configs)):
            if x is None:
                out.append(None)
                continue
            x = x + a.astype(x.dtype)
            h = RMSNorm(self.param_dtype, name=f"pre_ffw_norm{_suffix(i)}")(x)
            h = FeedForward(c, self.dtype, self.param_dtype, name=f"mlp{_suffix(i)}")(h)
            out.append(x + h.astype(x.dtype))
        return out, new_cache


class MixtureOfTransformers(nn.Module):
    """The Gemma trunk over several streams: embedder (stream 0's vocabulary), layers, final norms.

    `__call__(xs, positions, mask, cache=None, write_index=None)`:
      xs: per-stream embeddings [B, T_i, width_i] or None; positions i32[B, sum T_i];
      mask bool[B, sum T_i, S_keys]; returns (per-stream outputs after the final norm,
      KV for the new tokens or the updated buffer, stacked over layers).
    """

    configs: Sequence[GemmaConfig]
    vocab_size: int
    dtype: jnp.dtype = jnp.float32
    param_dtype: jnp.dtype = jnp.float32
    remat: str = "none"
    scan: bool = True
    implementation: str = "auto"
    insulate: bool = False  # knowledge insulation of stream 0 (`Attention`)

    def setup(self):
        check_streams(self.configs)
        c0 = self.configs[0]
        self.input_embedding = self.param(
            "input_embedding",
            nn.with_logical_partitioning(nn.initializers.normal(stddev=c0.width**-0.5), ("vocab", "embed")),
            (self.vocab_size, c0.width),
            self.param_dtype,
        )
        block = Block
        if self.remat != "none":
            block = nn.remat(block, policy=remat_policy(self.remat), prevent_cse=not self.scan)
        kwargs = dict(
            configs=self.configs,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            implementation=self.implementation,
            insulate=self.insulate,
        )
        if self.scan:
            self.layers = nn.scan(
                block,
                variable_axes={"params": 0},
                split_rngs={"params": True},
                in_axes=(nn.broadcast, nn.broadcast, 0, nn.broadcast),
                length=c0.depth,
                metadata_params={nn.PARTITION_NAME: "layers"},
            )(**kwargs)
        else:
            for i in range(c0.depth):
                setattr(self, f"layers_{i}", block(**kwargs))
        for i in range(len(self.configs)):
            setattr(self, f"final_norm{_suffix(i)}", RMSNorm(self.param_dtype))

    def embed(self, tokens: Array) -> Array:
        """Token ids [B, T] -> embeddings scaled by sqrt(width) (Gemma), in the compute dtype."""
        emb = take_rows(self.input_embedding, tokens)
        return (emb * self.configs[0].width ** 0.5).astype(self.dtype)  # scale in fp32, as openpi

    def logits(self, x: Array) -> Array:
        """Tied-embedding logits in fp32: [B, T, width] -> [B, T, vocab]."""
        return qeinsum("BTD,VD->BTV", x.astype(jnp.float32), self.input_embedding, jnp.float32)

    def __call__(self, xs, positions, mask, cache=None, write_index=None):
        xs = list(xs)
        if len(xs) != len(self.configs):
            raise ValueError(f"expected {len(self.configs)} streams (None for absent), got {len(xs)}")
        xs = [None if x is None else x.astype(self.dtype) for x in xs]
        if self.scan:
            xs, new_cache = self.layers(xs, positions, mask, cache, write_index)
        elif cache is not None and write_index is not None:  # decoding: each layer writes the buffer in place
            new_cache = cache
            for i in range(self.configs[0].depth):
                xs, new_cache = getattr(self, f"layers_{i}")(xs, positions, mask, new_cache, write_index, i)
        else:
            layer_caches = []
            for i in range(self.configs[0].depth):
                blk = getattr(self, f"layers_{i}")
                layer_cache = None if cache is None else jax.tree.map(lambda c, i=i: c[i], cache)
                xs, kv = blk(xs, positions, mask, layer_cache, write_index)
                layer_caches.append(kv)
            new_cache = jax.tree.map(lambda *c: jnp.stack(c), *layer_caches)
        outs = [None if x is None else getattr(self, f"final_norm{_suffix(i)}")(x) for i, x in enumerate(xs)]
        return outs, new_cache
