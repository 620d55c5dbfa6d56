"""Hand-written openpi layout of the `tiny` variant, independent of the mapping table, and tree helpers.

tiny: SigLIP width 64, depth 2, mlp 128, 2 heads (head_dim 32), 16 px patches on 64 px images (16
tokens); backbone width 64 / mlp 128, expert width 32 / mlp 64, both depth 2 with 2 query heads, 1 kv
head, head_dim 32; vocabulary 1024; action_dim 16.
"""

import jax
import numpy as np
import orbax.checkpoint as ocp

V = "PaliGemma/img/Transformer/encoderblock"
A = f"{V}/MultiHeadDotProductAttention_0"
G = "PaliGemma/llm/layers"

# openpi path -> (shape, our path)
OPENPI_TINY = {
    "PaliGemma/img/embedding/kernel": ((16, 16, 3, 64), "img/patch_embed/kernel"),
    "PaliGemma/img/embedding/bias": ((64,), "img/patch_embed/bias"),
    "PaliGemma/img/pos_embedding": ((1, 16, 64), "img/pos_embedding"),
    f"{V}/LayerNorm_0/scale": ((2, 64), "img/encoder/blocks/ln_attn/scale"),
    f"{V}/LayerNorm_0/bias": ((2, 64), "img/encoder/blocks/ln_attn/bias"),
    f"{V}/LayerNorm_1/scale": ((2, 64), "img/encoder/blocks/ln_mlp/scale"),
    f"{V}/LayerNorm_1/bias": ((2, 64), "img/encoder/blocks/ln_mlp/bias"),
    f"{A}/query/kernel": ((2, 64, 2, 32), "img/encoder/blocks/attn/query_kernel"),
    f"{A}/query/bias": ((2, 2, 32), "img/encoder/blocks/attn/query_bias"),
    f"{A}/key/kernel": ((2, 64, 2, 32), "img/encoder/blocks/attn/key_kernel"),
    f"{A}/key/bias": ((2, 2, 32), "img/encoder/blocks/attn/key_bias"),
    f"{A}/value/kernel": ((2, 64, 2, 32), "img/encoder/blocks/attn/value_kernel"),
    f"{A}/value/bias": ((2, 2, 32), "img/encoder/blocks/attn/value_bias"),
    f"{A}/out/kernel": ((2, 2, 32, 64), "img/encoder/blocks/attn/out_kernel"),
    f"{A}/out/bias": ((2, 64), "img/encoder/blocks/attn/out_bias"),
    f"{V}/MlpBlock_0/Dense_0/kernel": ((2, 64, 128), "img/encoder/blocks/mlp/fc1/kernel"),
    f"{V}/MlpBlock_0/Dense_0/bias": ((2, 128), "img/encoder/blocks/mlp/fc1/bias"),
    f"{V}/MlpBlock_0/Dense_1/kernel": ((2, 128, 64), "img/encoder/blocks/mlp/fc2/kernel"),
    f"{V}/MlpBlock_0/Dense_1/bias": ((2, 64), "img/encoder/blocks/mlp/fc2/bias"),
    "PaliGemma/img/Transformer/encoder_norm/scale": ((64,), "img/encoder/encoder_norm/scale"),
    "PaliGemma/img/Transformer/encoder_norm/bias": ((64,), "img/encoder/encoder_norm/bias"),
    "PaliGemma/img/head/kernel": ((64, 64), "img/head/kernel"),
    "PaliGemma/img/head/bias": ((64,), "img/head/bias"),
    "PaliGemma/llm/embedder/input_embedding": ((1024, 64), "llm/input_embedding"),
    f"{G}/attn/q_einsum/w": ((2, 2, 64, 32), "llm/layers/attn/q_einsum"),
    f"{G}/attn/kv_einsum/w": ((2, 2, 1, 64, 32), "llm/layers/attn/kv_einsum"),
    f"{G}/attn/attn_vec_einsum/w": ((2, 2, 32, 64), "llm/layers/attn/attn_vec_einsum"),
    f"{G}/mlp/gating_einsum": ((2, 2, 64, 128), "llm/layers/mlp/gating_einsum"),
    f"{G}/mlp/linear": ((2, 128, 64), "llm/layers/mlp/linear"),
    f"{G}/pre_attention_norm/scale": ((2, 64), "llm/layers/pre_attention_norm/scale"),
    f"{G}/pre_ffw_norm/scale": ((2, 64), "llm/layers/pre_ffw_norm/scale"),
    "PaliGemma/llm/final_norm/scale": ((64,), "llm/final_norm/scale"),
    f"{G}/attn/q_einsum_1/w": ((2, 2, 32, 32), "llm/layers/attn/q_einsum_1"),
    f"{G}/attn/kv_einsum_1/w": ((2, 2, 1, 32, 32), "llm/layers/attn/kv_einsum_1"),
    f"{G}/attn/attn_vec_einsum_1/w": ((2, 2, 32, 32), "llm/layers/attn/attn_vec_einsum_1"),
    f"{G}/mlp_1/gating_einsum": ((2, 2, 32, 64), "llm/layers/mlp_1/gating_einsum"),
    f"{G}/mlp_1/linear": ((2, 64, 32), "llm/layers/mlp_1/linear"),
    f"{G}/pre_attention_norm_1/scale": ((2, 32), "llm/layers/pre_attention_norm_1/scale"),
    f"{G}/pre_ffw_norm_1/scale": ((2, 32), "llm/layers/pre_ffw_norm_1/scale"),
    "PaliGemma/llm/final_norm_1/scale": ((32,), "llm/final_norm_1/scale"),
    "state_proj/kernel": ((16, 32), "state_proj/kernel"),
    "state_proj/bias": ((32,), "state_proj/bias"),
    "action_in_proj/kernel": ((16, 32), "action_in_proj/kernel"),
    "action_in_proj/bias": ((32,), "action_in_proj/bias"),
    "action_time_mlp_in/kernel": ((64, 32), "action_time_mlp_in/kernel"),
    "action_time_mlp_in/bias": ((32,), "action_time_mlp_in/bias"),
    "action_time_mlp_out/kernel": ((32, 32), "action_time_mlp_out/kernel"),
    "action_time_mlp_out/bias": ((32,), "action_time_mlp_out/bias"),
    "action_out_proj/kernel": ((32, 16), "action_out_proj/kernel"),
    "action_out_proj/bias": ((16,), "action_out_proj/bias"),
}


def random_openpi_tiny(seed: int = 0, scale: float = 0.05) -> dict[str, np.ndarray]:
    """Flat random tree with the hand-written tiny openpi layout (float32)."""
    rng = np.random.default_rng(seed)
    return {k: (rng.normal(size=s) * scale).astype(np.float32) for k, (s, _) in OPENPI_TINY.items()}


def nest(flat: dict) -> dict:
    out: dict = {}
    for path, v in flat.items():
        node = out
        *parents, last = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = v
    return out


def flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(flat(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = v
    return out


def write_openpi_checkpoint(ckpt_dir, flat_tree: dict, *, nnx_value: bool = False):
    """Writes `{"params": tree}` of jax arrays with Orbax at ckpt_dir/params, as openpi's training and
    releases do (NNX-state trees end every leaf path in `value`)."""
    flat_tree = {f"{k}/value" if nnx_value else k: jax.numpy.asarray(v) for k, v in flat_tree.items()}
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(ckpt_dir / "params", {"params": nest(flat_tree)})
    return ckpt_dir / "params"


def random_ours(abstract: dict, seed: int = 0, scale: float = 0.05) -> dict:
    """Random nested params of our layout from {path: ShapeDtypeStruct}."""
    rng = np.random.default_rng(seed)
    return nest({p: (rng.normal(size=a.shape) * scale).astype(a.dtype) for p, a in abstract.items()})


def assert_trees_equal(a: dict, b: dict):
    fa, fb = flat(a), flat(b)
    assert sorted(fa) == sorted(fb)
    for k in fa:
        x, y = np.asarray(fa[k]), np.asarray(fb[k])
        assert x.dtype == y.dtype, (k, x.dtype, y.dtype)
        assert x.shape == y.shape, (k, x.shape, y.shape)
        assert np.array_equal(x, y), k


def tiny_forward(model):
    """One jitted forward per model config for the whole session (compiles are the slow part on CPU)."""
    if model not in _FORWARDS:
        _FORWARDS[model] = jax.jit(model.forward)
    return _FORWARDS[model]


_FORWARDS: dict = {}
