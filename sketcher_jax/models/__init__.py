"""The Action-Sketcher model: SigLIP vision, Gemma backbone + action expert (MoT), pure functions."""

from sketcher_jax.models.config import VARIANTS, ModelConfig, get_model_config
from sketcher_jax.models.model import Batch, KVCache, LossWeights, Observation, SketcherModel

__all__ = [
    "VARIANTS",
    "Batch",
    "KVCache",
    "LossWeights",
    "ModelConfig",
    "Observation",
    "SketcherModel",
    "get_model_config",
]
