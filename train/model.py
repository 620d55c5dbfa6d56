"""The run's tokenizer and model, from its config: the variant's sizes, the config's numerics, the
tokenizer's gate ids (shared by `train.main` and `train.pretrain_vision`, so both build the same tree)."""

from __future__ import annotations

import ml_collections

from sketcher_jax.models import ModelConfig, SketcherModel, get_model_config
from sketcher_jax.text import Tokenizer
from train.input import ConfigError


def model_config(cfg: ml_collections.ConfigDict, tokenizer: Tokenizer) -> ModelConfig:
    """The ModelConfig of the run: the variant, the config's numerics, the tokenizer's gate ids."""
    m = cfg.model
    base = get_model_config(m.variant)
    special = tokenizer.special
    vocab = max(base.vocab_size, tokenizer.vocab_size)
    try:
        return base.replace(
            dtype=m.dtype,
            param_dtype=m.param_dtype,
            remat=m.remat,
            attention=m.attention,
            knowledge_insulation=bool(m.get("knowledge_insulation", False)),
            num_images=m.num_images,
            vocab_size=vocab,
            bor_id=special.bor,
            eor_id=special.eor,
            boa_id=special.boa,
            pad_id=special.pad,
        )
    except ValueError as e:
        raise ConfigError(f"model: {e}") from None


def make_model(cfg: ml_collections.ConfigDict) -> tuple[Tokenizer, SketcherModel]:
    """The run's tokenizer (built-in, a SentencePiece file, or PaliGemma's) and model."""
    numbers = cfg.get("tokenizer_numbers", 0)
    if cfg.tokenizer_preset == "paligemma":
        tokenizer = Tokenizer.paligemma(cfg.tokenizer, numbers=numbers)
    else:
        tokenizer = Tokenizer(cfg.tokenizer or None, numbers=numbers)
    return tokenizer, SketcherModel(model_config(cfg, tokenizer))
