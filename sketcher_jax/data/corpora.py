"""Stage corpora: stage-1 text corpora (sim grounding / pointing / spatial QA / temporal planning, plus
LLaVA-JSON corpora), stage-2 reasoning-only samples, and the one dataset entry point for all stages.

Stage 1 (`stage1_samples`): from every annotated subtask of an episode dataset, on the base image at
the subtask's keyframe (the frame its sketch is drawn in), with the subtask text as the referring
expression:
  grounding   "Locate the object to move for: {subtask}. ..."     -> "[x1, y1, x2, y2]" (the sketch box)
  grounding   "Locate the object the goal is placed against ..."  -> its box (the sketch's second box,
                                                                where it has one: generate --reference-box)
  pointing    "Point to where to grasp it for: {subtask}. ..."     -> "(x, y)" (the grasp point)
  pointing    "Point to where the object must go for: ..."         -> "(x, y)" (the goal star)
  spatial     "Which way must the object move for: ...?"           -> "right and up" (arrow direction)
  spatial     "In which part of the image is the object for: ...?" -> "top left" (image thirds)
  temporal    "What should be done next?" + history = done subtasks -> the next subtask's text
  temporal    "List the steps needed to complete the task."        -> "1. ...; 2. ..." (first subtask only)
Coordinates are pixels of the stored image; `build_corpus(..., image_size=S)` resizes images to S x S
and scales coordinates with them, so they match what the model sees.

Corpora on disk are TFDS datasets (array_record, written with `tfds.core.SequentialWriter`, no
TensorFlow needed; readable with `tfds.builder_from_directory`): features images (a sequence of
encoded images), prompt, target, history (sequence of text), kind, source. `build_corpus` writes one
atomically; `CorpusReader` gives random access (`TextSample`s with decoded images). LLaVA JSON files
become corpora with `build_corpus(out, llava_samples(json))` (`llava.py`).

Text samples become model samples with `TextSampleBuilder`: the same dict as `samples.SampleBuilder`
(so the train step is unchanged): images in slots 0.. (the rest zero and masked), no sketch
(`sketch_valid` False), tokens = `SequenceBuilder.build(instruction=prompt, history=history,
mode="reasoning", target=target)`, zero state/actions, `action_mask` all False, `is_action` False.

Datasets per stage (`stage_dataset`, what `train.main` calls):
  stage 1: the stage-1 corpus of the episode dataset (built once, cached) + extra corpora (corpus
           directories or LLaVA JSON files), concatenated and reshuffled every epoch;
  stage 2: the episode dataset's reasoning samples only (reasoning-to-sketch);
  stage 3: `pipeline.make_dataset` (the mode-balanced mix of eq. 1); with `replay_share`, that share of
           the reasoning part replays the stage-1 corpus (`replay_stream`).
Batches are functions of (seed, batch index), as in `pipeline`, so grain's iterator state restores
exactly and the stream does not depend on the number of workers.

CLI: `python -m sketcher_jax.data.corpora stage1 --data DIR --out DIR [--image-size S]` and
`python -m sketcher_jax.data.corpora llava --json FILE [--image-root DIR] --out DIR`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import grain
import numpy as np

from sketcher_jax.atomic import atomic_directory
from sketcher_jax.data.annotate import region_name
from sketcher_jax.data.episodes import DatasetError, Episode, EpisodeReader
from sketcher_jax.data.llava import TextSample, llava_samples
from sketcher_jax.data.pipeline import EpochShuffle, MakeSample, PipelineConfig, make_dataset
from sketcher_jax.data.samples import (
    NUM_IMAGES,
    SKETCH_FIELDS,
    SKETCH_PREFIX,
    SampleBuilder,
    resize,
    sample_refs,
)
from sketcher_jax.data.transforms import policy_norm_stats
from sketcher_jax.sketch import parse, to_arrays
from sketcher_jax.text import SequenceBuilder
from sketcher_jax.text.sequence import SequenceTooLongError

CORPUS_VERSION = "1.0.0"
STAGE1_VERSION = 2  # part of the cached stage-1 corpus name: bump when stage1_samples changes
SPLIT = "train"
# What each stage-1 box / point question asks for, by the words its prompt opens with (the diagnostics'
# grounding report scores each apart): a sketch's boxes in order, then its grasp point and goal star.
QUESTION_ROLES = {
    "object box": "Locate the object to move",
    "reference box": "Locate the object the goal is placed against",
    "grasp point": "Point to where to grasp the object",
    "goal point": "Point to where the object must go",
}


def question_role(prompt: str) -> str | None:
    """The `QUESTION_ROLES` key of a stage-1 prompt; None for other questions."""
    return next((role for role, words in QUESTION_ROLES.items() if prompt.startswith(words)), None)


PIXELS = " Answer in pixel coordinates of the image."


def question_prompt(role: str, subtask: str) -> str:
    """Stage 1's box ("... [x1, y1, x2, y2]") or point ("(x, y)") question of `QUESTION_ROLES[role]` for
    a subtask: the text training asks, and what the agent asks again to ground its own sketch."""
    if role not in QUESTION_ROLES:
        raise ValueError(f"unknown question role {role!r}; roles: {sorted(QUESTION_ROLES)}")
    what = subtask.strip().rstrip(".")
    ask = " Give its bounding box [x1, y1, x2, y2]." if role.endswith("box") else ""
    return f"{QUESTION_ROLES[role]} for: {what}.{ask}{PIXELS}"


# -- stage-1 samples from annotated episodes ----------------------------------------------------------


def _num(v: float) -> str:
    v = float(v)
    return str(int(round(v))) if abs(v - round(v)) < 1e-6 else f"{v:.1f}"


def _direction(dx: float, dy: float, tol: float) -> str:
    parts = []
    if abs(dx) > tol:
        parts.append("right" if dx > 0 else "left")
    if abs(dy) > tol:
        parts.append("down" if dy > 0 else "up")
    return " and ".join(parts) or "it stays in place"


def stage1_samples(ep: Episode, *, image_size: int | None = None, source: str = "") -> list[TextSample]:
    """The stage-1 `TextSample`s of one annotated episode (see the module docstring); [] if it has no
    annotation. With `image_size`, images are resized to S x S and coordinates scaled to match."""
    if ep.annotation is None or not ep.annotation.subtasks:
        return []
    H, W = ep.base_rgb.shape[1:3]
    sx, sy = (1.0, 1.0) if image_size is None else (image_size / W, image_size / H)
    w, h = (W, H) if image_size is None else (image_size, image_size)
    subs = ep.annotation.subtasks
    texts = [s.text.strip().rstrip(".") for s in subs]
    instruction = ep.language_instruction.strip().rstrip(".")
    out: list[TextSample] = []
    for k, sub in enumerate(subs):
        sk = parse(sub.sketch)
        img = resize(ep.base_rgb[sub.keyframe_step], image_size)
        start_img = resize(ep.base_rgb[sub.start], image_size)
        what = texts[k]
        mk = lambda prompt, target, kind, image=img, history=(): TextSample(  # noqa: E731
            prompt=prompt, target=target, images=(image,), history=tuple(history), kind=kind, source=source
        )
        # the moved object's box, then the reference object's where it has one (mjx_envs Task.reference,
        # with `generate --reference-box`)
        for role, (x1, y1, x2, y2) in zip(("object box", "reference box"), sk.boxes):
            box = f"[{_num(x1 * sx)}, {_num(y1 * sy)}, {_num(x2 * sx)}, {_num(y2 * sy)}]"
            out.append(mk(question_prompt(role, what), box, "grounding"))
        if sk.points:
            x, y = sk.points[0]
            point = f"({_num(x * sx)}, {_num(y * sy)})"
            out.append(mk(question_prompt("grasp point", what), point, "pointing"))
            out.append(
                mk(
                    f"In which part of the image is the object for: {what}?",
                    region_name(x * sx, y * sy, w, h),
                    "spatial",
                )
            )
        if sk.star_points:
            x, y = sk.star_points[0]
            point = f"({_num(x * sx)}, {_num(y * sy)})"
            out.append(mk(question_prompt("goal point", what), point, "pointing"))
        if sk.points and sk.star_points:
            (x0, y0), (x1_, y1_) = sk.points[0], sk.star_points[0]
            direction = _direction((x1_ - x0) * sx, (y1_ - y0) * sy, tol=0.05 * max(w, h))
            out.append(mk(f"In the image, which way must the object move for: {what}?", direction, "spatial"))
        out.append(
            mk(
                f"The task is to {instruction}. What should be done next?",
                texts[k],
                "temporal",
                image=start_img,
                history=texts[:k],
            )
        )
        if k == 0:
            plan = "; ".join(f"{i + 1}. {t}" for i, t in enumerate(texts))
            out.append(
                mk(
                    f"The task is to {instruction}. List the steps needed to complete it.",
                    plan,
                    "temporal",
                    image=start_img,
                )
            )
    return out


# -- corpus storage (TFDS format) ---------------------------------------------------------------------


def _corpus_features():
    import tensorflow_datasets as tfds

    f = tfds.features
    return f.FeaturesDict(
        {
            "images": f.Sequence(f.Image(shape=(None, None, 3))),
            "prompt": f.Text(),
            "target": f.Text(),
            "history": f.Sequence(f.Text()),
            "kind": f.Text(),
            "source": f.Text(),
        }
    )


def _encode_image(image: Any, where: str) -> bytes:
    """An image (path, encoded bytes or u8[H, W, 3]) as encoded bytes of a 3-channel image; a path's or
    bytes' original encoding is kept when it decodes to 3 channels."""
    import cv2

    data = None
    if isinstance(image, (str, os.PathLike)):
        try:
            data = Path(image).read_bytes()
        except OSError as e:
            raise DatasetError(f"{where}: cannot read image {image}: {e}") from None
    elif isinstance(image, bytes):
        data = image
    if data is not None:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise DatasetError(
                f"{where}: image {'<bytes>' if isinstance(image, bytes) else str(image)[:80]} does not decode"
            )
        if arr.ndim == 3 and arr.shape[-1] == 3 and arr.dtype == np.uint8:
            return data
        if arr.ndim == 2:
            arr = cv2.cvtColor(arr, cv2.COLOR_GRAY2BGR)
        elif arr.shape[-1] == 4:
            arr = cv2.cvtColor(arr, cv2.COLOR_BGRA2BGR)
        bgr = arr.astype(np.uint8)
    else:
        rgb = np.asarray(image)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise DatasetError(f"{where}: images must be uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
        bgr = np.ascontiguousarray(rgb[..., ::-1])
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise DatasetError(f"{where}: cannot PNG-encode an image of shape {bgr.shape}")
    return buf.tobytes()


def build_corpus(
    path: str | os.PathLike,
    samples: Iterable[TextSample],
    *,
    name: str = "sketcher_text_corpus",
    samples_per_shard: int = 10_000,
    overwrite: bool = False,
) -> dict[str, int]:
    """Writes `samples` as a TFDS-format corpus at `path`, atomically. Returns {kind: count} (and
    "total")."""
    import tensorflow_datasets as tfds

    from sketcher_jax.data.episodes import _write_json

    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"corpus already exists at {path} (pass overwrite=True to replace it)")
    counts: dict[str, int] = {}
    with atomic_directory(Path(path)) as tmp_dir:
        tmp = str(tmp_dir)
        identity = tfds.core.dataset_info.DatasetIdentity(
            name=name, version=CORPUS_VERSION, data_dir=tmp, module_name=""
        )
        info = tfds.core.DatasetInfo(
            builder=identity,
            features=_corpus_features(),
            description="Reasoning-only text samples (sketcher_jax.data.corpora)",
        )
        writer = tfds.core.SequentialWriter(
            ds_info=info, max_examples_per_shard=samples_per_shard, file_format="array_record"
        )
        writer.initialize_splits([SPLIT])
        batch: list[dict[str, Any]] = []
        for i, s in enumerate(samples):
            if not isinstance(s, TextSample):
                raise TypeError(f"sample {i}: expected a TextSample, got {type(s).__name__}")
            where = f"sample {i} ({s.source or s.kind})"
            if len(s.images) > NUM_IMAGES:
                raise DatasetError(f"{where}: {len(s.images)} images, the model has {NUM_IMAGES} slots")
            for field in ("prompt", "target"):
                if not getattr(s, field).strip():
                    raise DatasetError(f"{where}: empty {field}")
            batch.append(
                {
                    "images": [_encode_image(im, where) for im in s.images],
                    "prompt": s.prompt,
                    "target": s.target,
                    "history": list(s.history),
                    "kind": s.kind,
                    "source": s.source,
                }
            )
            counts[s.kind] = counts.get(s.kind, 0) + 1
            if len(batch) >= 256:
                writer.add_examples({SPLIT: batch})
                batch = []
        if batch:
            writer.add_examples({SPLIT: batch})
        if not counts:
            raise DatasetError("no samples to write")
        writer.close_all()
        counts = dict(sorted(counts.items()))
        counts["total"] = sum(counts.values())
        _write_json(os.path.join(tmp, "corpus_counts.json"), counts)
    return counts


def _dec(x: Any) -> str:
    return x.decode() if isinstance(x, bytes) else str(x)


class CorpusReader(Sequence[TextSample]):
    """Random access to a corpus written by `build_corpus` (`TextSample`s with u8[H, W, 3] images).
    Picklable (reopens lazily in each process)."""

    def __init__(self, path: str | os.PathLike):
        import tensorflow_datasets as tfds

        self.path = os.path.abspath(os.fspath(path))
        if not os.path.isfile(os.path.join(self.path, "dataset_info.json")):
            raise DatasetError(f"no text corpus at {self.path}: no dataset_info.json")
        try:
            builder = tfds.builder_from_directory(self.path)
        except Exception as e:
            raise DatasetError(f"cannot open the corpus at {self.path}: {type(e).__name__}: {e}") from None
        keys = set(builder.info.features.keys())
        need = {"images", "prompt", "target", "history"}
        if not need <= keys:
            raise DatasetError(
                f"{self.path} is not a text corpus: features {sorted(keys)} lack {sorted(need - keys)}"
            )
        self._len = int(builder.info.splits[SPLIT].num_examples)
        self._builder = builder
        self._source = None

    def _data_source(self):
        if self._source is None:
            self._source = self._builder.as_data_source(split=SPLIT)
        return self._source

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range for {len(self)} samples")
        r = self._data_source()[int(i) % len(self)]
        return TextSample(
            prompt=_dec(r["prompt"]),
            target=_dec(r["target"]),
            images=tuple(np.asarray(im) for im in r["images"]),
            history=tuple(_dec(h) for h in r["history"]),
            kind=_dec(r.get("kind", b"")),
            source=_dec(r.get("source", b"")),
        )

    def counts(self) -> dict[str, int]:
        p = os.path.join(self.path, "corpus_counts.json")
        if os.path.isfile(p):
            with open(p) as f:
                return json.load(f)
        return {"total": len(self)}

    def __getstate__(self):
        return {"path": self.path}

    def __setstate__(self, state):
        self.__init__(state["path"])

    def __repr__(self) -> str:
        return f"CorpusReader({self.path!r}, samples={len(self)})"


# -- text samples -> model samples --------------------------------------------------------------------


def _decode(image: Any) -> np.ndarray:
    import cv2

    if isinstance(image, np.ndarray):
        return image
    if isinstance(image, (str, os.PathLike)):
        arr = cv2.imread(os.fspath(image), cv2.IMREAD_COLOR)
        if arr is None:
            raise DatasetError(f"cannot read image {image}")
    else:
        arr = cv2.imdecode(np.frombuffer(image, np.uint8), cv2.IMREAD_COLOR)
        if arr is None:
            raise DatasetError("image bytes do not decode")
    return arr[..., ::-1]


class TextSampleBuilder:
    """`TextSample` -> the model sample dict of `samples.SampleBuilder` (see the module docstring).

    `config.image_size` and `config.action_dim` must be set (corpora have no state/action dims and
    images of any size)."""

    def __init__(self, sequences: SequenceBuilder, config):
        if config.image_size is None or config.action_dim is None:
            raise ValueError("text samples need SampleConfig.image_size and SampleConfig.action_dim set")
        self.sequences, self.config = sequences, config
        S = config.image_size
        arrays = to_arrays(parse("{}"), config.sketch_spec, width=S, height=S)
        self._sketch = {SKETCH_PREFIX + f: np.asarray(getattr(arrays, f)) for f in SKETCH_FIELDS}

    def __call__(self, s: TextSample, *, index: int = 0) -> dict[str, np.ndarray]:
        cfg = self.config
        S, A, H = cfg.image_size, cfg.action_dim, cfg.action_horizon
        if len(s.images) > NUM_IMAGES:
            raise DatasetError(f"{s.source or 'text sample'}: {len(s.images)} images > {NUM_IMAGES} slots")
        images = np.zeros((NUM_IMAGES, S, S, 3), np.uint8)
        mask = np.zeros((NUM_IMAGES,), bool)
        for k, im in enumerate(s.images):
            arr = _decode(im)
            if arr.ndim != 3 or arr.shape[-1] != 3:
                raise DatasetError(
                    f"{s.source or 'text sample'}: image {k} has shape {arr.shape}, expected [H, W, 3]"
                )
            images[k] = resize(arr, S)
            mask[k] = True
        try:
            seq = self.sequences.build(
                num_images=NUM_IMAGES,
                instruction=s.prompt,
                history=list(s.history),
                subtask=None,
                mode="reasoning",
                target=s.target,
            )
        except SequenceTooLongError as e:
            raise SequenceTooLongError(
                f"text sample {s.source or index} ({s.kind}): {e}",
                prefix_len=e.prefix_len,
                suffix_len=e.suffix_len,
                text_len=e.text_len,
            ) from None
        except ValueError as e:  # e.g. a special-token string in the text
            raise ValueError(f"text sample {s.source or index} ({s.kind}): {e}") from None
        return {
            "images": images,
            "image_mask": mask,
            **{k: v.copy() for k, v in self._sketch.items()},
            "sketch_valid": np.asarray(False),
            "tokens": seq.tokens,
            "input_mask": seq.input_mask,
            "ar_mask": seq.ar_mask,
            "loss_mask": seq.loss_mask,
            "state": np.zeros((A,), np.float32),
            "actions": np.zeros((H, A), np.float32),
            "action_mask": np.zeros((H, A), bool),
            "is_action": np.asarray(False),
            "episode": np.asarray(index, np.int32),
            "step": np.asarray(0, np.int32),
        }


class MakeTextSample(grain.transforms.Map):
    """grain transform: (global index, TextSample) -> sample dict."""

    def __init__(self, builder: TextSampleBuilder):
        self.builder = builder

    def map(self, item):
        i, s = item
        return self.builder(s, index=int(i))


# -- datasets -----------------------------------------------------------------------------------------


def _finish(ds: grain.MapDataset, config: PipelineConfig) -> grain.IterDataset:
    """Shard over processes, batch (as a MapDataset: batch i depends on i only), threads, workers."""
    index, count = config.process_shard()
    if count > 1:
        ds = ds[index::count]
    ds = ds.batch(config.batch_size, drop_remainder=True)
    it = ds.to_iter_dataset(
        grain.ReadOptions(num_threads=config.num_threads, prefetch_buffer_size=config.prefetch_buffer)
    )
    if config.num_workers > 0:
        it = it.mp_prefetch(
            grain.MultiprocessingOptions(
                num_workers=config.num_workers, per_worker_buffer_size=config.worker_buffer
            )
        )
    return it


class _Indexed(grain.MapDataset):
    """(index, element) pairs of a parent dataset (the index is the sample id in the batch dicts)."""

    def __init__(self, parent: grain.MapDataset):
        super().__init__(parent)

    def __len__(self) -> int:
        return len(self._parent)

    def __str__(self) -> str:
        return "Indexed"

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.slice(index)
        return int(index), self._parent[int(index)]


def text_dataset(
    corpora: Sequence[str | os.PathLike | CorpusReader],
    sequences: SequenceBuilder,
    config: PipelineConfig,
) -> grain.IterDataset:
    """Batched, infinitely repeated (reshuffled every epoch) text samples of the given corpora,
    concatenated (each sample drawn once per epoch)."""
    readers = [c if isinstance(c, CorpusReader) else CorpusReader(c) for c in corpora]
    if not readers:
        raise ValueError("no corpora given")
    builder = TextSampleBuilder(sequences, config.samples)
    ds = grain.MapDataset.concatenate([grain.MapDataset.source(r) for r in readers])
    ds = EpochShuffle(_Indexed(ds), int(np.random.SeedSequence(config.seed).generate_state(1)[0]))
    return _finish(ds.map(MakeTextSample(builder)), config)


def replay_stream(
    corpus: CorpusReader, sequences: SequenceBuilder, config: PipelineConfig
) -> grain.MapDataset:
    """An endless, seeded, reshuffled-every-epoch stream of `corpus`'s sample dicts, this process's shard
    (stage 3's replay of the stage-1 corpus, `PipelineConfig.replay_share`)."""
    index, count = config.process_shard()
    seed = int(np.random.SeedSequence([config.seed, 1]).generate_state(1)[0])  # not the modes' seeds
    ds = EpochShuffle(_Indexed(grain.MapDataset.source(corpus)), seed)
    if count > 1:
        ds = ds[index::count]
    return ds.map(MakeTextSample(TextSampleBuilder(sequences, config.samples)))


def reasoning_dataset(
    data: str | os.PathLike | EpisodeReader,
    sequences: SequenceBuilder,
    config: PipelineConfig,
) -> grain.IterDataset:
    """Stage 2: the reasoning samples of an episode dataset only, repeated and reshuffled every epoch."""
    reader = data if isinstance(data, EpisodeReader) else EpisodeReader(data)
    norm = None
    if config.normalize:
        norm = policy_norm_stats(reader, config.samples.io, config.samples.action_horizon)
    if not config.samples.ablation.reasoning:
        raise ValueError("a reasoning-only dataset needs reasoning samples; the config has reasoning off")
    builder = SampleBuilder(sequences, config.samples, norm)
    r_refs, _ = sample_refs(reader.info["episodes"])
    if len(r_refs) == 0:
        raise DatasetError(f"{reader.path} has no reasoning samples (no annotated subtasks)")
    seed = int(np.random.SeedSequence(config.seed).generate_state(1)[0])
    ds = EpochShuffle(grain.MapDataset.source(list(r_refs)), seed)
    return _finish(ds.map(MakeSample(reader, builder, config.episode_cache)), config)


def build_stage1_corpus(
    data: str | os.PathLike | EpisodeReader,
    out: str | os.PathLike,
    *,
    image_size: int | None = None,
    overwrite: bool = False,
) -> dict[str, int]:
    """The stage-1 corpus of an (annotated) episode dataset, written to `out` (see `stage1_samples`)."""
    reader = data if isinstance(data, EpisodeReader) else EpisodeReader(data)
    name = reader.info.get("name") or os.path.basename(reader.path)

    def stream():
        for i in range(len(reader)):
            yield from stage1_samples(reader[i], image_size=image_size, source=f"{name}#{i}")

    return build_corpus(out, stream(), name="sketcher_stage1", overwrite=overwrite)


def _cache_key(path: str, extra: dict) -> str:
    st = os.stat(path)
    spec = {"path": os.path.abspath(path), "mtime": st.st_mtime_ns, "size": st.st_size, **extra}
    return hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:10]


def ensure_corpus(
    source: str | os.PathLike, cache_dir: str | os.PathLike, *, image_size: int | None = None
) -> Path:
    """A corpus directory for `source`: a corpus directory as is; a LLaVA JSON/JSONL file (images
    relative to its directory) or an episode dataset (-> its stage-1 corpus) converted once into
    `cache_dir` (keyed by path, modification time and image size) and reused after."""
    source = os.path.abspath(os.fspath(source))
    cache = Path(cache_dir).expanduser()
    if os.path.isfile(source):
        if not source.endswith((".json", ".jsonl")):
            raise ValueError(f"corpus file {source} is not a LLaVA .json/.jsonl file")
        out = cache / f"llava_{Path(source).stem}_{_cache_key(source, {'v': CORPUS_VERSION})}"
        samples = lambda: llava_samples(source)  # noqa: E731
        name = "sketcher_llava"
    elif os.path.isfile(os.path.join(source, "dataset_info.json")) and os.path.isfile(
        os.path.join(source, "features.json")
    ):
        return Path(source)  # a TFDS corpus
    else:
        info_file = os.path.join(source, "dataset_info.json")
        if not os.path.isfile(info_file):
            raise DatasetError(f"{source} is neither a text corpus, an episode dataset nor a LLaVA JSON file")
        key = _cache_key(info_file, {"v": STAGE1_VERSION, "image_size": image_size})
        out = cache / f"stage1_{Path(source).name}_{key}"
        reader = EpisodeReader(source)
        samples = lambda: (  # noqa: E731
            s
            for i in range(len(reader))
            for s in stage1_samples(reader[i], image_size=image_size, source=f"{Path(source).name}#{i}")
        )
        name = "sketcher_stage1"
    if (out / "dataset_info.json").is_file():
        return out
    try:
        build_corpus(out, samples(), name=name)
    except FileExistsError:
        pass  # written concurrently by another process
    return out


def stage_dataset(
    stage: int,
    data: str | os.PathLike,
    sequences: SequenceBuilder,
    config: PipelineConfig,
    *,
    corpora: Sequence[str | os.PathLike] = (),
    cache_dir: str | os.PathLike | None = None,
) -> tuple[grain.IterDataset, int]:
    """(batched dataset, samples per epoch) of a training stage (see the module docstring).

    `data` is the episode dataset; stage 1 uses its stage-1 corpus (built at the samples' image size,
    cached in `cache_dir`, default `<data>/../corpora`) plus `corpora`."""
    cache = Path(cache_dir).expanduser() if cache_dir else Path(os.fspath(data)).parent / "corpora"
    size = config.samples.image_size
    if stage == 3:
        reader = EpisodeReader(data)
        r, a = sample_refs(reader.info["episodes"], reasoning=config.samples.ablation.reasoning)
        if (config.reasoning_weight or 0.0) >= 1.0:  # share 1: reasoning samples only (None: natural)
            return reasoning_dataset(reader, sequences, config), len(r)
        replay = None
        if config.replay_share:
            corpus = CorpusReader(ensure_corpus(data, cache, image_size=size))
            replay = replay_stream(corpus, sequences, config)
        return make_dataset(reader, sequences, config, replay=replay), len(r) + len(a)
    if stage == 2:
        reader = EpisodeReader(data)
        return reasoning_dataset(reader, sequences, config), len(sample_refs(reader.info["episodes"])[0])
    if stage == 1:
        paths = [ensure_corpus(data, cache, image_size=size)]
        paths += [ensure_corpus(c, cache, image_size=size) for c in corpora]
        readers = [CorpusReader(p) for p in paths]
        return text_dataset(readers, sequences, config), sum(len(r) for r in readers)
    raise ValueError(f"stage must be 1, 2 or 3, got {stage}")


__all__ = [
    "CorpusReader",
    "TextSample",
    "TextSampleBuilder",
    "build_corpus",
    "build_stage1_corpus",
    "ensure_corpus",
    "reasoning_dataset",
    "replay_stream",
    "stage1_samples",
    "stage_dataset",
    "text_dataset",
]


# -- CLI ----------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Build stage-1 text corpora (TFDS format)")
    sub = p.add_subparsers(dest="cmd", required=True)
    s1 = sub.add_parser("stage1", help="stage-1 corpus of an annotated episode dataset")
    s1.add_argument("--data", required=True)
    s1.add_argument("--out", required=True)
    s1.add_argument("--image-size", type=int, default=None)
    s1.add_argument("--overwrite", action="store_true")
    lv = sub.add_parser("llava", help="corpus of a LLaVA JSON / JSONL file")
    lv.add_argument("--json", required=True)
    lv.add_argument(
        "--image-root", default=None, help="image paths are relative to this (default: the file's dir)"
    )
    lv.add_argument("--out", required=True)
    lv.add_argument("--kind", default="vqa")
    lv.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    if a.cmd == "stage1":
        counts = build_stage1_corpus(a.data, a.out, image_size=a.image_size, overwrite=a.overwrite)
    else:
        counts = build_corpus(
            a.out,
            llava_samples(a.json, image_root=a.image_root, kind=a.kind),
            name="sketcher_llava",
            overwrite=a.overwrite,
        )
    print(json.dumps(counts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
