"""Stage 2: reasoning-to-sketch samples only; LR ViT 1e-6 / LLM 5e-5, cosine, 3 % warmup, batch 32,
length 8192, accumulation 2. The action expert is not trained (frozen: no reasoning sample uses it)."""

from configs.base import get_base_config


def get_config(variant: str = "pi0"):
    c = get_base_config(variant or "pi0")
    c.stage = 2
    c.data.mode_balanced = False
    c.optimizer.lr.vision, c.optimizer.lr.llm = 1e-6, 5e-5
    c.optimizer.frozen = ("expert",)
    c.optimizer.schedule = "cosine"
    c.optimizer.warmup_fraction = 0.03
    c.loss.action = 0.0
    c.augment.perturb = False
    if c.variant == "pi0":
        c.data.max_len = 8192
    return c
