"""SigLIP-style ViT image encoder (flax linen) for the Action-Sketcher model.

Every image of a sample (the camera views plus the rendered sketch image) is encoded independently into
`num_patches` tokens; no pooling. A Dense head projects the tokens to the backbone width so they can be
placed at the front of the model sequence (pi0 layout).

Precision: matmuls (conv, Dense, attention einsums) run in `dtype` (bf16 on GPU), parameters are stored in
`param_dtype`; LayerNorm statistics, softmax and the residual stream are float32.

Sharding: every parameter carries logical axis names (vocabulary and rules in `sketcher_jax.sharding`):

    patch_embed/kernel       (None, None, None, "embed")        conv [p, p, 3, width]
    patch_embed/bias         ("embed",)
    pos_embedding            ("patch", "embed")                 [num_patches, width]
    <block>/ln_*/{scale,bias} ("norm",)
    <block>/attn/{query,key,value}_kernel ("embed", "heads", "head_dim"), *_bias ("heads", "head_dim")
    <block>/attn/out_kernel  ("heads", "head_dim", "embed"), out_bias ("embed",)
    <block>/mlp/fc1/kernel   ("embed", "mlp"), bias ("mlp",)
    <block>/mlp/fc2/kernel   ("mlp", "embed"), bias ("embed",)
    encoder_norm/{scale,bias} ("norm",)
    head/kernel              (None, "embed")                    [width, out_width]: out_width is the
                                                               backbone's "embed"; bias ("embed",)

With `scan=True` the blocks live under `encoder/blocks` with a leading "layers" axis (depth); with
`scan=False` they are `encoder/blocks_0 ... blocks_{depth-1}`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any

# Remat policy names -> `jax.checkpoint` policies (None = no rematerialisation).
#   "none":                                   keep all activations (fastest, most memory).
#   "full" / "nothing_saveable":              save only each block's input, recompute the whole block in
#                                              the backward pass (least memory).
#   "dots" / "dots_with_no_batch_dims_saveable": save matmul outputs without batch dims (weights x
#                                              activations), recompute the cheap elementwise ops.
REMAT_POLICIES: dict[str, Callable[..., Any] | None] = {
    "none": None,
    "full": jax.checkpoint_policies.nothing_saveable,
    "nothing_saveable": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
    "dots_with_no_batch_dims_saveable": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}


@dataclasses.dataclass(frozen=True)
class VisionConfig:
    """ViT size. `image_size` must be a multiple of `patch_size`; tokens per image = num_patches."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    patch_size: int
    image_size: int

    def __post_init__(self):
        if self.image_size % self.patch_size:
            raise ValueError(
                f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}"
            )
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} is not divisible by num_heads {self.num_heads}")

    @property
    def grid_size(self) -> int:
        """Patches per image side."""
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        """Tokens per image."""
        return self.grid_size**2

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads


# SigLIP So400m/14 at 224 px: 16x16 = 256 tokens per image (pi0's vision tower).
SO400M_14 = VisionConfig(width=1152, depth=27, mlp_dim=4304, num_heads=16, patch_size=14, image_size=224)
# ViT-S/16 class for one-GPU experiments; use dataclasses.replace(VIT_S_16, image_size=128) for fewer tokens.
VIT_S_16 = VisionConfig(width=384, depth=12, mlp_dim=1536, num_heads=6, patch_size=16, image_size=224)
# CPU learning runs (`mini`): 64 px images in 8-px patches -> 8x8 = 64 tokens per image.
MINI = VisionConfig(width=96, depth=3, mlp_dim=192, num_heads=3, patch_size=8, image_size=64)
# CPU tests and the quickstart: 64 px images -> 4x4 = 16 tokens per image.
TINY = VisionConfig(width=64, depth=2, mlp_dim=128, num_heads=2, patch_size=16, image_size=64)

_xavier = nn.initializers.xavier_uniform()
_small_bias = nn.initializers.normal(stddev=1e-6)


def _p(init: Callable[..., Any], names: tuple[str | None, ...]) -> Callable[..., Any]:
    """Initializer boxed with logical axis names."""
    return nn.with_logical_partitioning(init, names)


def _act(x: jax.Array) -> jax.Array:
    """Activation sharding hint [batch, seq, embed]; a no-op unless logical rules and a mesh are active."""
    return nn.with_logical_constraint(x, ("act_batch", "act_seq", "act_embed"))


def _layer_norm(param_dtype: Dtype, name: str) -> nn.LayerNorm:
    """LayerNorm (eps 1e-6) computed in float32 (feed it float32; it returns float32)."""
    return nn.LayerNorm(
        epsilon=1e-6,
        dtype=jnp.float32,
        param_dtype=param_dtype,
        scale_init=_p(nn.initializers.ones_init(), ("norm",)),
        bias_init=_p(nn.initializers.zeros_init(), ("norm",)),
        name=name,
    )


class Attention(nn.Module):
    """Bidirectional multi-head self-attention; logits and softmax in float32."""

    num_heads: int
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [B, T, D] -> [B, T, D] in `dtype`."""
        width = x.shape[-1]
        head_dim = width // self.num_heads

        def param(name: str, init, shape: tuple[int, ...], names: tuple[str, ...]) -> jax.Array:
            return self.param(name, _p(init, names), shape, self.param_dtype).astype(self.dtype)

        # Explicit einsum params (not DenseGeneral): the init of DenseGeneral reshapes a boxed 2-D kernel,
        # which breaks its logical constraint when rules and a mesh are active.
        qkv_init = nn.initializers.xavier_uniform(in_axis=0, out_axis=(1, 2))
        zeros = nn.initializers.zeros_init()
        heads = (self.num_heads, head_dim)
        x = x.astype(self.dtype)
        qkv = []
        for n in ("query", "key", "value"):
            w = param(f"{n}_kernel", qkv_init, (width, *heads), ("embed", "heads", "head_dim"))
            b = param(f"{n}_bias", zeros, heads, ("heads", "head_dim"))
            qkv.append(jnp.einsum("btd,dnh->btnh", x, w) + b)  # [B, T, H, hd]
        q, k, v = qkv
        q = q * jnp.asarray(head_dim**-0.5, q.dtype)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
        probs = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
        out = jnp.einsum("bhqk,bkhd->bqhd", probs, v)  # [B, T, H, hd]
        out_init = nn.initializers.xavier_uniform(in_axis=(0, 1), out_axis=2)
        w_out = param(
            "out_kernel", out_init, (self.num_heads, head_dim, width), ("heads", "head_dim", "embed")
        )
        return jnp.einsum("bqnh,nhd->bqd", out, w_out) + param("out_bias", zeros, (width,), ("embed",))


class MlpBlock(nn.Module):
    """Dense -> GELU (tanh approximation) -> Dense."""

    mlp_dim: int
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [B, T, D] -> [B, T, D] in `dtype`."""
        width = x.shape[-1]
        h = nn.Dense(
            self.mlp_dim,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            kernel_init=_p(_xavier, ("embed", "mlp")),
            bias_init=_p(_small_bias, ("mlp",)),
            name="fc1",
        )(x)
        h = nn.gelu(h, approximate=True)
        return nn.Dense(
            width,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            kernel_init=_p(_xavier, ("mlp", "embed")),
            bias_init=_p(_small_bias, ("embed",)),
            name="fc2",
        )(h)


class EncoderBlock(nn.Module):
    """Pre-norm transformer block on a float32 residual stream. Scan-compatible: (x, _) -> (x, None)."""

    config: VisionConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, _: Any = None) -> tuple[jax.Array, None]:
        """x: f32[B, T, D] -> (f32[B, T, D], None)."""
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        y = _layer_norm(self.param_dtype, "ln_attn")(x).astype(self.dtype)
        x = x + Attention(self.config.num_heads, **kw, name="attn")(y).astype(jnp.float32)
        y = _layer_norm(self.param_dtype, "ln_mlp")(x).astype(self.dtype)
        x = x + MlpBlock(self.config.mlp_dim, **kw, name="mlp")(y).astype(jnp.float32)
        return _act(x), None


class Encoder(nn.Module):
    """Stack of `depth` blocks (scanned or unrolled, optionally rematerialised) + final LayerNorm."""

    config: VisionConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    remat_policy: str = "none"
    scan: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: f32[B, T, D] -> f32[B, T, D]."""
        if self.remat_policy not in REMAT_POLICIES:
            raise ValueError(
                f"unknown remat_policy {self.remat_policy!r}; choose from {sorted(REMAT_POLICIES)}"
            )
        block_cls = EncoderBlock
        if self.remat_policy != "none":
            # prevent_cse is unnecessary inside scan (and slows it down); keep it for the unrolled loop.
            block_cls = nn.remat(
                block_cls, policy=REMAT_POLICIES[self.remat_policy], prevent_cse=not self.scan
            )
        kw = dict(config=self.config, dtype=self.dtype, param_dtype=self.param_dtype)
        if self.scan:
            blocks = nn.scan(
                block_cls,
                variable_axes={"params": 0},
                split_rngs={"params": True},
                length=self.config.depth,
                metadata_params={nn.PARTITION_NAME: "layers"},
            )(**kw, name="blocks")
            x, _ = blocks(x, None)
        else:
            for i in range(self.config.depth):
                x, _ = block_cls(**kw, name=f"blocks_{i}")(x, None)
        return _layer_norm(self.param_dtype, "encoder_norm")(x)


class VisionEncoder(nn.Module):
    """SigLIP ViT: N images per sample -> N * num_patches tokens of width `out_width`.

    Attributes:
      config: ViT size.
      out_width: width of the backbone the tokens are projected to (the "head" Dense).
      dtype: compute dtype of the matmuls (bf16 on GPU); float32 by default.
      param_dtype: storage dtype of the parameters.
      remat_policy: one of REMAT_POLICIES ("none", "full"/"nothing_saveable",
        "dots"/"dots_with_no_batch_dims_saveable"), applied per block.
      scan: scan the blocks (params stacked on a leading "layers" axis; one compiled block).
    """

    config: VisionConfig
    out_width: int
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    remat_policy: str = "none"
    scan: bool = True

    @nn.compact
    def __call__(self, images: jax.Array, *, train: bool = False) -> jax.Array:
        """images: f32[B, N, H, W, 3] in [-1, 1] -> [B, N * num_patches, out_width] in `dtype`.

        `train` is accepted for interface uniformity; the encoder has no dropout, so it changes nothing.
        """
        del train
        cfg = self.config
        if images.ndim != 5 or images.shape[2:] != (cfg.image_size, cfg.image_size, 3):
            raise ValueError(
                f"images must be [B, N, {cfg.image_size}, {cfg.image_size}, 3], got shape {images.shape}"
            )
        b, n = images.shape[:2]
        x = images.reshape(b * n, *images.shape[2:]).astype(self.dtype)  # fold views into the batch
        x = nn.Conv(
            cfg.width,
            kernel_size=(cfg.patch_size, cfg.patch_size),
            strides=(cfg.patch_size, cfg.patch_size),
            padding="VALID",
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            kernel_init=_p(nn.initializers.lecun_normal(), (None, None, None, "embed")),
            bias_init=_p(nn.initializers.zeros_init(), ("embed",)),
            name="patch_embed",
        )(x)  # [B*N, g, g, D]
        x = x.reshape(b * n, cfg.num_patches, cfg.width).astype(jnp.float32)
        pos = self.param(
            "pos_embedding",
            _p(nn.initializers.normal(stddev=cfg.width**-0.5), ("patch", "embed")),
            (cfg.num_patches, cfg.width),
            self.param_dtype,
        )
        x = _act(x + pos.astype(jnp.float32)[None])
        x = Encoder(
            cfg,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            remat_policy=self.remat_policy,
            scan=self.scan,
            name="encoder",
        )(x)
        x = nn.Dense(
            self.out_width,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            kernel_init=_p(nn.initializers.lecun_normal(), (None, "embed")),
            bias_init=_p(nn.initializers.zeros_init(), ("embed",)),
            name="head",
        )(x.astype(self.dtype))  # [B*N, P, out_width]
        return _act(x.reshape(b, n * cfg.num_patches, self.out_width))
