"""Data: the episode schema and storage, automatic annotation, training samples, norm stats and the
grain pipeline (mode-balanced reasoning/action sampling)."""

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
    read_info,
    write_dataset,
)
from sketcher_jax.data.normalize import DimStats, NormStats, compute_stats, normalize, unnormalize
from sketcher_jax.data.pipeline import (
    PipelineConfig,
    device_put,
    make_dataset,
    measure_throughput,
    mode_balanced,
)
from sketcher_jax.data.samples import SampleBuilder, SampleConfig, model_batch, sample_refs, sketch_arrays

__all__ = [
    "Annotation",
    "DatasetError",
    "DatasetNotFoundError",
    "DimStats",
    "Episode",
    "EpisodeReader",
    "GripperConfig",
    "NormStats",
    "ObjectInfo",
    "PipelineConfig",
    "SampleBuilder",
    "SampleConfig",
    "SketchComparison",
    "Subtask",
    "annotate",
    "compare_annotations",
    "compare_sketches",
    "compute_stats",
    "device_put",
    "make_dataset",
    "measure_throughput",
    "mode_balanced",
    "model_batch",
    "normalize",
    "read_info",
    "sample_refs",
    "segment_by_gripper",
    "sketch_arrays",
    "unnormalize",
    "write_dataset",
]
