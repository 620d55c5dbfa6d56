"""Data: the episode schema and storage, automatic annotation, training samples, norm stats, the
grain pipeline (mode-balanced reasoning/action sampling), stage corpora and the external readers
(RLDS/TFDS episodes, LLaVA-JSON conversations).

The names of the TFDS-backed modules (corpora, llava, rlds) load on first use (PEP 562), so that their
`python -m sketcher_jax.data.<module>` CLIs run without the package having imported them first, and
`import sketcher_jax.data` does not pull in tensorflow_datasets.
"""

import importlib

from sketcher_jax.data.annotate import (
    GripperConfig,
    ObjectInfo,
    SketchComparison,
    annotate,
    compare_annotations,
    compare_sketches,
    segment_by_gripper,
)
from sketcher_jax.data.episodes import (
    Annotation,
    DatasetError,
    DatasetNotFoundError,
    Episode,
    EpisodeReader,
    Subtask,
    merge_datasets,
    read_info,
    write_dataset,
)
from sketcher_jax.data.normalize import DimStats, NormStats, compute_stats, normalize, unnormalize
from sketcher_jax.data.pipeline import (
    PipelineConfig,
    TrimText,
    device_put,
    make_dataset,
    measure_throughput,
    mode_balanced,
    mode_split,
)
from sketcher_jax.data.samples import (
    Ablation,
    SampleBuilder,
    SampleConfig,
    sample_refs,
    sketch_arrays,
)
from sketcher_jax.data.transforms import PolicyIO, policy_norm_stats

_LAZY = {
    "CorpusReader": "corpora",
    "TextSampleBuilder": "corpora",
    "build_corpus": "corpora",
    "build_stage1_corpus": "corpora",
    "ensure_corpus": "corpora",
    "reasoning_dataset": "corpora",
    "stage1_samples": "corpora",
    "stage_dataset": "corpora",
    "text_dataset": "corpora",
    "LlavaFormatError": "llava",
    "TextSample": "llava",
    "llava_samples": "llava",
    "read_llava": "llava",
    "LIBERO": "rlds",
    "RLDSMapping": "rlds",
    "RLDSMappingError": "rlds",
    "RLDSReader": "rlds",
    "SKETCHER": "rlds",
    "write_rlds": "rlds",
}
__all__ = [
    "Ablation",
    "Annotation",
    "CorpusReader",
    "DatasetError",
    "DatasetNotFoundError",
    "DimStats",
    "Episode",
    "EpisodeReader",
    "GripperConfig",
    "LIBERO",
    "LlavaFormatError",
    "NormStats",
    "ObjectInfo",
    "PipelineConfig",
    "PolicyIO",
    "RLDSMapping",
    "RLDSMappingError",
    "RLDSReader",
    "SKETCHER",
    "SampleBuilder",
    "SampleConfig",
    "SketchComparison",
    "Subtask",
    "TextSample",
    "TextSampleBuilder",
    "TrimText",
    "annotate",
    "build_corpus",
    "build_stage1_corpus",
    "compare_annotations",
    "compare_sketches",
    "compute_stats",
    "device_put",
    "ensure_corpus",
    "llava_samples",
    "make_dataset",
    "measure_throughput",
    "mode_balanced",
    "mode_split",
    "policy_norm_stats",
    "normalize",
    "read_info",
    "read_llava",
    "reasoning_dataset",
    "sample_refs",
    "segment_by_gripper",
    "sketch_arrays",
    "stage1_samples",
    "stage_dataset",
    "text_dataset",
    "unnormalize",
    "merge_datasets",
    "write_dataset",
    "write_rlds",
]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f"sketcher_jax.data.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'sketcher_jax.data' has no attribute {name!r}")


def __dir__():
    return __all__
