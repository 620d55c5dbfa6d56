"""Data: the episode schema and storage, automatic annotation, training samples, norm stats, the
grain pipeline (mode-balanced reasoning/action sampling), stage corpora and the external readers
(RLDS/TFDS episodes, LLaVA-JSON conversations)."""

from sketcher_jax.data.annotate import (
    GripperConfig,
    ObjectInfo,
    SketchComparison,
    annotate,
    compare_annotations,
    compare_sketches,
    segment_by_gripper,
)
from sketcher_jax.data.corpora import (
    CorpusReader,
    TextSampleBuilder,
    build_corpus,
    build_stage1_corpus,
    ensure_corpus,
    reasoning_dataset,
    stage1_samples,
    stage_dataset,
    text_dataset,
)
from sketcher_jax.data.episodes import (
    Annotation,
    DatasetError,
    DatasetNotFoundError,
    Episode,
    EpisodeReader,
    Subtask,
    read_info,
    write_dataset,
)
from sketcher_jax.data.llava import LlavaFormatError, TextSample, llava_samples, read_llava
from sketcher_jax.data.normalize import DimStats, NormStats, compute_stats, normalize, unnormalize
from sketcher_jax.data.pipeline import (
    PipelineConfig,
    device_put,
    make_dataset,
    measure_throughput,
    mode_balanced,
)
from sketcher_jax.data.rlds import (
    LIBERO,
    SKETCHER,
    RLDSMapping,
    RLDSMappingError,
    RLDSReader,
    write_rlds,
)
from sketcher_jax.data.samples import SampleBuilder, SampleConfig, model_batch, sample_refs, sketch_arrays

__all__ = [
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
    "model_batch",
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
    "write_dataset",
    "write_rlds",
]
