"""Data: the episode schema and storage, automatic annotation, training samples, norm stats, the
grain pipeline (mode-balanced reasoning/action sampling), stage corpora and the external readers
(RLDS/TFDS episodes, LLaVA-JSON conversations).

Names are loaded on first use (PEP 562), so that `python -m sketcher_jax.data.<module>` CLIs run
without the package having imported their module first, and `import sketcher_jax.data` stays cheap.
"""

import importlib

_EXPORTS = {
    "Annotation": "episodes",
    "CorpusReader": "corpora",
    "DatasetError": "episodes",
    "DatasetNotFoundError": "episodes",
    "DimStats": "normalize",
    "Episode": "episodes",
    "EpisodeReader": "episodes",
    "GripperConfig": "annotate",
    "LIBERO": "rlds",
    "LlavaFormatError": "llava",
    "NormStats": "normalize",
    "ObjectInfo": "annotate",
    "PipelineConfig": "pipeline",
    "RLDSMapping": "rlds",
    "RLDSMappingError": "rlds",
    "RLDSReader": "rlds",
    "SKETCHER": "rlds",
    "SampleBuilder": "samples",
    "SampleConfig": "samples",
    "SketchComparison": "annotate",
    "Subtask": "episodes",
    "TextSample": "llava",
    "TextSampleBuilder": "corpora",
    "annotate": "annotate",
    "build_corpus": "corpora",
    "build_stage1_corpus": "corpora",
    "compare_annotations": "annotate",
    "compare_sketches": "annotate",
    "compute_stats": "normalize",
    "device_put": "pipeline",
    "ensure_corpus": "corpora",
    "llava_samples": "llava",
    "make_dataset": "pipeline",
    "measure_throughput": "pipeline",
    "mode_balanced": "pipeline",
    "model_batch": "samples",
    "normalize": "normalize",
    "read_info": "episodes",
    "read_llava": "llava",
    "reasoning_dataset": "corpora",
    "sample_refs": "samples",
    "segment_by_gripper": "annotate",
    "sketch_arrays": "samples",
    "stage1_samples": "corpora",
    "stage_dataset": "corpora",
    "text_dataset": "corpora",
    "unnormalize": "normalize",
    "write_dataset": "episodes",
    "write_rlds": "rlds",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"sketcher_jax.data.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'sketcher_jax.data' has no attribute {name!r}")


def __dir__():
    return __all__
