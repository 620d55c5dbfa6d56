"""Model configuration and the size variants `pi0`, `small`, `tiny` (ARCHITECTURE.md section 4)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from sketcher_jax.models import siglip
from sketcher_jax.models.gemma import GEMMA_2B, GEMMA_300M, GemmaConfig, check_streams

PALIGEMMA_VOCAB = 257_152
BUILTIN_VOCAB = 1024
DTYPES = ("float32", "bfloat16", "float16")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes the parameter shapes and the numerics of `ActionSketcher`.

    Attributes:
      vision / backbone / expert: the three towers; backbone and expert share attention.
      vocab_size: backbone vocabulary (PaliGemma's 257,152 for `pi0`, the built-in 1,024 otherwise).
      bor_id / boa_id: the gate tokens the first generated token is restricted to.
      eor_id / pad_id: stop and padding tokens for reasoning decode.
      num_images: image slots per sample (camera views + the sketch image), each with a mask.
      action_dim: actions and states are zero-padded to this many dimensions (with a mask).
      action_horizon: H, the length of an action chunk.
      dtype / param_dtype: compute and parameter dtypes ("float32", "bfloat16", "float16").
      remat: "none", "full" or "dots" rematerialisation of every layer.
      scan: layers under `nn.scan` (one compiled layer body) instead of unrolled.
      attention: "auto" (cuDNN on GPU for half precision, else XLA), "xla" or "cudnn".
      knowledge_insulation: the action expert reads the backbone's keys and values without training
        them: the flow-matching loss updates only the expert and the action head, the text loss
        everything else (what the model computes is unchanged).
    """

    vision: siglip.VisionConfig
    backbone: GemmaConfig
    expert: GemmaConfig
    vocab_size: int = BUILTIN_VOCAB
    bor_id: int = 4
    eor_id: int = 5
    boa_id: int = 6
    pad_id: int = 0
    num_images: int = 3
    action_dim: int = 32
    action_horizon: int = 50
    dtype: str = "float32"
    param_dtype: str = "float32"
    remat: str = "none"
    scan: bool = True
    attention: str = "auto"
    knowledge_insulation: bool = False

    def __post_init__(self):
        check_streams([self.backbone, self.expert])
        for name in ("dtype", "param_dtype"):
            if getattr(self, name) not in DTYPES:
                raise ValueError(f"ModelConfig.{name} must be one of {DTYPES}, got {getattr(self, name)!r}")
        if self.remat not in ("none", "full", "dots"):
            raise ValueError(f"ModelConfig.remat must be 'none', 'full' or 'dots', got {self.remat!r}")
        if self.attention not in ("auto", "xla", "cudnn"):
            raise ValueError(
                f"ModelConfig.attention must be 'auto', 'xla' or 'cudnn', got {self.attention!r}"
            )
        for name in ("bor_id", "eor_id", "boa_id", "pad_id"):
            if not 0 <= getattr(self, name) < self.vocab_size:
                raise ValueError(
                    f"ModelConfig.{name}={getattr(self, name)} outside vocab_size={self.vocab_size}"
                )
        for name in ("num_images", "action_dim", "action_horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def compute_dtype(self):
        return jnp.dtype(self.dtype)

    @property
    def weights_dtype(self):
        return jnp.dtype(self.param_dtype)

    @property
    def image_tokens(self) -> int:
        """Tokens of all image slots of one sample."""
        return self.num_images * self.vision.num_patches

    def replace(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """JSON-ready nested dict (towers as dicts of their fields); inverse of `from_dict`."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        """Rebuilds a config from `to_dict` output; unknown or missing fields are an error naming them."""
        if not isinstance(data, dict):
            raise ValueError(f"ModelConfig.from_dict expects a dict, got {type(data).__name__}")

        def build(kind, d, where):
            if not isinstance(d, dict):
                raise ValueError(f"ModelConfig field {where!r} must be a dict, got {type(d).__name__}")
            names = {f.name for f in dataclasses.fields(kind)}
            required = {
                f.name
                for f in dataclasses.fields(kind)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            }
            if unknown := sorted(set(d) - names):
                raise ValueError(f"unknown {kind.__name__} fields at {where!r}: {unknown}")
            if missing := sorted(required - set(d)):
                raise ValueError(f"missing {kind.__name__} fields at {where!r}: {missing}")
            return d

        d = dict(build(cls, data, "<root>"))
        d["vision"] = siglip.VisionConfig(**build(siglip.VisionConfig, d["vision"], "vision"))
        for name in ("backbone", "expert"):
            d[name] = GemmaConfig(**build(GemmaConfig, d[name], name))
        return cls(**d)


VARIANTS: dict[str, ModelConfig] = {
    # The paper's model: PaliGemma-3B (SigLIP So400m/14 + Gemma 2B) + Gemma-300M action expert.
    "pi0": ModelConfig(
        vision=siglip.SO400M_14,
        backbone=GEMMA_2B,
        expert=GEMMA_300M,
        vocab_size=PALIGEMMA_VOCAB,
        bor_id=257_020,
        eor_id=257_021,
        boa_id=257_022,
        pad_id=0,
        dtype="bfloat16",
        remat="full",
    ),
    # One-GPU experiments: ViT-S at 112 px in 14-px patches (64 tokens/image, a block spans about one
    # patch) + 8-layer Gemma-style streams.
    "small": ModelConfig(
        vision=dataclasses.replace(siglip.VIT_S_16, patch_size=14, image_size=112),
        backbone=GemmaConfig(width=512, depth=8, mlp_dim=2048, num_heads=8, num_kv_heads=1, head_dim=64),
        expert=GemmaConfig(width=256, depth=8, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=64),
        action_horizon=10,
        dtype="bfloat16",
    ),
    # Learns closed loop on a 2-core CPU within the hour: 8-px patches (64 tokens per 64-px image) so
    # that a block (about 6 px) is resolved, 3-layer streams.
    "mini": ModelConfig(
        vision=siglip.MINI,
        backbone=GemmaConfig(width=128, depth=3, mlp_dim=256, num_heads=4, num_kv_heads=1, head_dim=32),
        expert=GemmaConfig(width=64, depth=3, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=32),
        action_dim=16,
        action_horizon=4,
    ),
    # CPU tests and the quickstart.
    "tiny": ModelConfig(
        vision=siglip.TINY,
        backbone=GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=32),
        expert=GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=32),
        action_dim=16,
        action_horizon=4,
    ),
}


def get_model_config(variant: str) -> ModelConfig:
    """The `ModelConfig` of a named variant; unknown names are an error listing the variants."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown model variant {variant!r}; expected one of {sorted(VARIANTS)}")
    return VARIANTS[variant]
