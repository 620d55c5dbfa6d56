"""Episode schema, RLDS-style conversion and array_record storage (readable without TensorFlow).

An `Episode` is a dataclass of numpy arrays (one robot trajectory) plus its language instruction and
an optional `Annotation` (subtasks with their text, Visual Sketch JSON and reasoning; scene-change
events and the re-plans made at them). `to_rlds` / `from_rlds` convert to and from the nested RLDS
dict layout:

    {"steps": {"observation": {"base_rgb", "wrist_rgb", "state"}, "action", "is_first", "is_last"},
     "language_instruction": str, "annotation": JSON str}

On-disk dataset (a directory), written atomically (a temporary sibling directory renamed into place):

    dataset_info.json                         format/version, features, counts, per-episode index
                                              (file, record, steps, crc32, reasoning steps), norm stats
    norm_stats.json                           state/action statistics (see `normalize`)
    episodes-00000-of-0000N.array_record      one record per episode: uncompressed .npz bytes
                                              (array_record compresses with zstd)

`EpisodeReader(path)` gives random access; every record is checked against its crc32 (array_record
itself does not detect flipped bits), and a missing, incomplete or corrupt dataset raises a
`DatasetError` naming the file and the problem. The TFDS/RLDS format (readable with
`tfds.builder_from_directory`) is written and read by `rlds.py` (`write_rlds`, `RLDSReader`, `convert`).
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import shutil
import threading
import uuid
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sketcher_jax.atomic import atomic_directory

FORMAT = "sketcher-episodes"
VERSION = 1
INFO_FILE = "dataset_info.json"
NORM_STATS_FILE = "norm_stats.json"
_ARRAYS = ("base_rgb", "wrist_rgb", "state", "action", "is_first", "is_last")


_NPZ_LOCK = threading.Lock()


class DatasetError(RuntimeError):
    """A dataset that is missing, incomplete or corrupt, or an episode that breaks the schema."""


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """No dataset (no dataset_info.json) at the given path."""


# -- annotation ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Subtask:
    """One annotated subtask: steps [start, end) of the episode.

    Attributes:
      start, end: step range, end exclusive.
      text: the subtask in words ("pick up the red cube and place it in the bowl").
      sketch: the Visual Sketch JSON, in ego (base camera) pixels of the keyframe image.
      temporal: temporal reasoning (instruction, scene, last completed subtask, why this one).
      spatial: spatial reasoning (why these primitives).
      keyframe: step whose base image the sketch is drawn on (None = `start`).
    """

    start: int
    end: int
    text: str
    sketch: str
    temporal: str = ""
    spatial: str = ""
    keyframe: int | None = None

    @property
    def keyframe_step(self) -> int:
        return self.start if self.keyframe is None else self.keyframe

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Subtask:
        kf = d.get("keyframe")
        return cls(
            start=int(d["start"]),
            end=int(d["end"]),
            text=str(d["text"]),
            sketch=str(d["sketch"]),
            temporal=str(d.get("temporal", "")),
            spatial=str(d.get("spatial", "")),
            keyframe=None if kf is None else int(kf),
        )


@dataclasses.dataclass(frozen=True)
class Replan:
    """The plan made at a scene change inside a subtask: the running subtask's reasoning and Visual
    Sketch as they are at that step (the disturbance moved things), drawn on that step's base image.

    Attributes:
      step: the scene change (one of `Annotation.scene_changes`, not a subtask start).
      sketch: the Visual Sketch JSON, in ego pixels of the base image at `step`.
      temporal, spatial: the reasoning at `step` (single lines).
    """

    step: int
    sketch: str
    temporal: str = ""
    spatial: str = ""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Replan:
        return cls(
            step=int(d["step"]),
            sketch=str(d["sketch"]),
            temporal=str(d.get("temporal", "")),
            spatial=str(d.get("spatial", "")),
        )


def _check_plan_text(plan, fields: tuple[str, ...], where: str) -> None:
    """A subtask's or re-plan's text fields are single lines and its sketch parses (DatasetError names
    `where`)."""
    from sketcher_jax.sketch import SketchError, parse

    for name in fields:
        if "\n" in getattr(plan, name) or "\r" in getattr(plan, name):
            raise DatasetError(f"{where}: {name} must be a single line")
    try:
        parse(plan.sketch)
    except SketchError as e:
        raise DatasetError(f"{where}: bad sketch JSON: {e}") from None


@dataclasses.dataclass(frozen=True)
class Annotation:
    """Subtasks in step order (non-overlapping), scene-change steps (re-planning points) and the
    re-plans of those scene changes whose new sketch is known (`Replan`, sorted by step). A scene
    change without a `Replan` (datasets from before re-plans were stored, automatic annotation)
    re-plans with its subtask's own sketch and reasoning."""

    subtasks: tuple[Subtask, ...] = ()
    scene_changes: tuple[int, ...] = ()
    replans: tuple[Replan, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "subtasks", tuple(self.subtasks))
        object.__setattr__(self, "scene_changes", tuple(sorted({int(s) for s in self.scene_changes})))
        object.__setattr__(self, "replans", tuple(sorted(self.replans, key=lambda r: r.step)))

    def to_json(self) -> str:
        return json.dumps(
            {
                "subtasks": [s.to_dict() for s in self.subtasks],
                "scene_changes": list(self.scene_changes),
                "replans": [r.to_dict() for r in self.replans],
            }
        )

    @classmethod
    def from_json(cls, text: str | bytes) -> Annotation:
        try:
            d = json.loads(text)
            return cls(
                subtasks=tuple(Subtask.from_dict(s) for s in d.get("subtasks", [])),
                scene_changes=tuple(int(s) for s in d.get("scene_changes", [])),
                replans=tuple(Replan.from_dict(r) for r in d.get("replans", [])),
            )
        except (ValueError, KeyError, TypeError) as e:
            raise DatasetError(f"malformed annotation JSON: {type(e).__name__}: {e}") from None

    def check(self, num_steps: int) -> None:
        """Raises `DatasetError` unless subtasks are ordered, non-empty, within [0, num_steps), with
        parseable sketches and single-line texts, scene changes are valid steps, and every re-plan sits on
        a scene change that is not a subtask start (one per step, parseable sketch, single-line texts)."""
        prev_end = 0
        for i, s in enumerate(self.subtasks):
            if not 0 <= s.start < s.end <= num_steps:
                raise DatasetError(f"subtask {i}: range [{s.start}, {s.end}) not inside [0, {num_steps})")
            if s.start < prev_end:
                raise DatasetError(
                    f"subtask {i}: starts at {s.start} before subtask {i - 1} ends ({prev_end})"
                )
            if s.keyframe is not None and not 0 <= s.keyframe < num_steps:
                raise DatasetError(f"subtask {i}: keyframe {s.keyframe} outside [0, {num_steps})")
            if not s.text.strip():
                raise DatasetError(f"subtask {i}: empty text")
            _check_plan_text(s, ("text", "temporal", "spatial"), f"subtask {i}")
            prev_end = s.end
        for s in self.scene_changes:
            if not 0 <= s < num_steps:
                raise DatasetError(f"scene change at step {s} outside [0, {num_steps})")
        starts = {s.start for s in self.subtasks}
        steps = [r.step for r in self.replans]
        if len(set(steps)) != len(steps):
            raise DatasetError(f"two re-plans at one step: {steps}")
        for r in self.replans:
            if r.step not in self.scene_changes:
                raise DatasetError(
                    f"re-plan at step {r.step} is not a scene change {list(self.scene_changes)}"
                )
            if r.step in starts:
                raise DatasetError(
                    f"re-plan at step {r.step}: a subtask starts there (its plan is the subtask's)"
                )
            _check_plan_text(r, ("temporal", "spatial"), f"re-plan at step {r.step}")

    def reasoning_steps(self) -> list[int]:
        """Steps that get a reasoning sample: every subtask start and every scene change."""
        return sorted({s.start for s in self.subtasks} | set(self.scene_changes))

    def replan_at(self, step: int) -> Replan | None:
        """The stored re-plan of the scene change at `step`, None if there is none."""
        return next((r for r in self.replans if r.step == step), None)

    def subtask_at(self, step: int) -> int:
        """Index of the subtask running at `step` (the last one started at or before it), -1 if none."""
        k = -1
        for i, s in enumerate(self.subtasks):
            if s.start <= step:
                k = i
        return k


# -- episode ------------------------------------------------------------------------------------------


@dataclasses.dataclass(eq=False)
class Episode:
    """One trajectory of T steps.

    base_rgb u8[T, H, W, 3] (ego camera, the sketch frame), wrist_rgb u8[T, Hw, Ww, 3], state f32[T, S],
    action f32[T, A], is_first / is_last bool[T] (default: first / last step), language_instruction,
    annotation (None when not annotated yet).
    """

    base_rgb: np.ndarray
    wrist_rgb: np.ndarray
    state: np.ndarray
    action: np.ndarray
    language_instruction: str
    annotation: Annotation | None = None
    is_first: np.ndarray | None = None
    is_last: np.ndarray | None = None

    def __post_init__(self):
        self.base_rgb = np.asarray(self.base_rgb)
        self.wrist_rgb = np.asarray(self.wrist_rgb)
        self.state = np.asarray(self.state, np.float32)
        self.action = np.asarray(self.action, np.float32)
        T = self.base_rgb.shape[0] if self.base_rgb.ndim else 0
        if self.is_first is None:
            self.is_first = np.arange(T) == 0
        if self.is_last is None:
            self.is_last = np.arange(T) == T - 1
        self.is_first = np.asarray(self.is_first, bool)
        self.is_last = np.asarray(self.is_last, bool)
        self.check()

    @property
    def num_steps(self) -> int:
        return int(self.base_rgb.shape[0])

    def check(self) -> None:
        """Raises `DatasetError` if shapes, dtypes or the annotation break the schema."""
        for name in ("base_rgb", "wrist_rgb"):
            x = getattr(self, name)
            if x.dtype != np.uint8 or x.ndim != 4 or x.shape[-1] != 3:
                raise DatasetError(f"{name} must be uint8 [T, H, W, 3], got {x.dtype} {x.shape}")
        T = self.base_rgb.shape[0]
        if T < 1:
            raise DatasetError("an episode needs at least one step")
        for name in ("wrist_rgb", "state", "action", "is_first", "is_last"):
            x = getattr(self, name)
            if x.shape[0] != T:
                raise DatasetError(f"{name} has {x.shape[0]} steps, base_rgb has {T}")
        for name in ("state", "action"):
            if getattr(self, name).ndim != 2:
                raise DatasetError(f"{name} must be [T, D], got shape {getattr(self, name).shape}")
        if self.is_first.ndim != 1 or self.is_last.ndim != 1:
            raise DatasetError("is_first / is_last must be bool[T]")
        if not isinstance(self.language_instruction, str):
            raise DatasetError(f"language_instruction must be a str, got {type(self.language_instruction)}")
        if self.annotation is not None:
            self.annotation.check(T)

    def features(self) -> dict[str, dict[str, Any]]:
        """Per-step shape and dtype of every array (the dataset's feature spec)."""
        return {
            k: {"shape": list(getattr(self, k).shape[1:]), "dtype": str(getattr(self, k).dtype)}
            for k in _ARRAYS
        }

    def replace(self, **changes) -> Episode:
        return dataclasses.replace(self, **changes)

    # -- RLDS --------------------------------------------------------------------------------------

    def to_rlds(self) -> dict[str, Any]:
        """The nested RLDS-style dict (steps batched along axis 0; annotation as a JSON string)."""
        return {
            "steps": {
                "observation": {"base_rgb": self.base_rgb, "wrist_rgb": self.wrist_rgb, "state": self.state},
                "action": self.action,
                "is_first": self.is_first,
                "is_last": self.is_last,
            },
            "language_instruction": self.language_instruction,
            "annotation": "" if self.annotation is None else self.annotation.to_json(),
        }

    @classmethod
    def from_rlds(cls, d: Mapping[str, Any]) -> Episode:
        """Inverse of `to_rlds`. `steps` may also be a list of per-step dicts; bytes strings (as TFDS
        returns them) are decoded; extra keys are ignored."""
        steps = d["steps"]
        if not isinstance(steps, Mapping):
            steps = list(steps)
            if not steps:
                raise DatasetError("RLDS episode without steps")
            steps = {
                "observation": {
                    k: np.stack([s["observation"][k] for s in steps])
                    for k in ("base_rgb", "wrist_rgb", "state")
                },
                **{k: np.stack([s[k] for s in steps]) for k in ("action", "is_first", "is_last")},
            }
        obs = steps["observation"]
        ann = _as_str(d.get("annotation", ""))
        return cls(
            base_rgb=np.asarray(obs["base_rgb"]),
            wrist_rgb=np.asarray(obs["wrist_rgb"]),
            state=np.asarray(obs["state"]),
            action=np.asarray(steps["action"]),
            is_first=np.asarray(steps["is_first"]),
            is_last=np.asarray(steps["is_last"]),
            language_instruction=_as_str(d["language_instruction"]),
            annotation=Annotation.from_json(ann) if ann else None,
        )

    # -- bytes -------------------------------------------------------------------------------------

    def to_bytes(self) -> bytes:
        """One storage record: an uncompressed .npz of the arrays plus a `meta` JSON (no pickle)."""
        meta = {
            "language_instruction": self.language_instruction,
            "annotation": None if self.annotation is None else self.annotation.to_json(),
        }
        buf = io.BytesIO()
        arrays = {k: getattr(self, k) for k in _ARRAYS}
        np.savez(buf, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> Episode:
        try:
            # np.load parses .npy headers with ast.literal_eval, which is not thread-safe in CPython 3.11
            # ("AST constructor recursion depth mismatch" under grain's reader threads): serialise it.
            with _NPZ_LOCK, np.load(io.BytesIO(data), allow_pickle=False) as z:
                arrays = {k: z[k] for k in _ARRAYS}
                meta = json.loads(z["meta"].tobytes().decode())
        except Exception as e:  # zipfile/numpy raise many types on garbage
            raise DatasetError(f"cannot decode episode record: {type(e).__name__}: {e}") from None
        ann = meta.get("annotation")
        return cls(
            **arrays,
            language_instruction=meta["language_instruction"],
            annotation=None if ann is None else Annotation.from_json(ann),
        )


def _as_str(x: Any) -> str:
    if isinstance(x, np.ndarray):
        x = x.item()
    return x.decode() if isinstance(x, bytes) else str(x)


# -- writing ------------------------------------------------------------------------------------------


def _shard_name(i: int, n: int) -> str:
    return f"episodes-{i:05d}-of-{n:05d}.array_record"


def write_dataset(
    path: str | os.PathLike,
    episodes: Iterable[Episode],
    *,
    episodes_per_shard: int = 1000,
    overwrite: bool = False,
    norm_stats: bool = True,
    name: str = "",
) -> dict[str, Any]:
    """Writes `episodes` as an array_record dataset at `path`, atomically; returns the dataset info.

    Everything is written into a temporary sibling directory that is renamed to `path` at the end, so
    a crash never leaves a half-written dataset at `path`. With `overwrite`, an existing dataset is
    replaced (else it is an error). All episodes must share the feature shapes. With `norm_stats`,
    state/action statistics are computed on the way and written to norm_stats.json and the info.
    """
    from array_record.python.array_record_module import ArrayRecordWriter

    from sketcher_jax.data.normalize import StatsAccumulator

    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"dataset already exists at {path} (pass overwrite=True to replace it)")
    if episodes_per_shard < 1:
        raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard}")
    with atomic_directory(Path(path)) as tmp_dir:
        tmp = str(tmp_dir)
        features = None
        index: list[dict[str, Any]] = []
        acc = StatsAccumulator() if norm_stats else None
        shards: list[str] = []
        writer = None
        for i, ep in enumerate(episodes):
            if not isinstance(ep, Episode):
                raise TypeError(f"episode {i}: expected an Episode, got {type(ep).__name__}")
            ep.check()
            f = ep.features()
            if features is None:
                features = f
            elif f != features:
                raise DatasetError(f"episode {i}: features {f} differ from episode 0's {features}")
            if i % episodes_per_shard == 0:
                if writer is not None:
                    writer.close()
                shards.append(f"shard-{len(shards)}.tmp")
                writer = ArrayRecordWriter(os.path.join(tmp, shards[-1]), "group_size:1")
            data = ep.to_bytes()
            writer.write(data)
            ann = ep.annotation
            index.append(
                {
                    "shard": len(shards) - 1,
                    "record": i % episodes_per_shard,
                    "num_steps": ep.num_steps,
                    "nbytes": len(data),
                    "crc32": zlib.crc32(data),
                    "annotated": ann is not None,
                    "reasoning_steps": [] if ann is None else ann.reasoning_steps(),
                }
            )
            if acc is not None:
                acc.add(ep.state, ep.action)
        if writer is not None:
            writer.close()
        if not index:
            raise DatasetError("no episodes to write")
        files = [_shard_name(i, len(shards)) for i in range(len(shards))]
        for old, new in zip(shards, files, strict=True):
            os.rename(os.path.join(tmp, old), os.path.join(tmp, new))
        return _write_info(tmp, name, features, files, index, acc)


def merge_datasets(
    path: str | os.PathLike,
    sources: Sequence[str | os.PathLike],
    *,
    overwrite: bool = False,
    norm_stats: bool = True,
    name: str = "",
) -> dict[str, Any]:
    """One dataset at `path` holding the episodes of `sources` in order, written atomically; returns its
    info. The same as `write_dataset(path, every source's episodes)`, but the shards are hard-linked
    (copied where the file system cannot link), not decoded and re-written: merging three tasks'
    generated episodes (12 GB) took 90 s that way on the GPU host. Norm stats read only the state and
    action arrays of each record."""
    from sketcher_jax.data.normalize import StatsAccumulator

    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"dataset already exists at {path} (pass overwrite=True to replace it)")
    if not sources:
        raise DatasetError("no datasets to merge")
    readers = [EpisodeReader(src, verify=False) for src in sources]
    features = readers[0].features
    for r in readers[1:]:
        if r.features != features:
            raise DatasetError(
                f"dataset {r.path}: features {r.features} differ from {readers[0].path}'s {features}"
            )
    n_files = sum(len(r.info["files"]) for r in readers)
    files = [_shard_name(i, n_files) for i in range(n_files)]
    acc = StatsAccumulator() if norm_stats else None
    index: list[dict[str, Any]] = []
    with atomic_directory(Path(path)) as tmp_dir:
        offset = 0
        for r in readers:
            for k, shard in enumerate(r.info["files"]):
                src, dst = os.path.join(r.path, shard), os.path.join(tmp_dir, files[offset + k])
                try:
                    os.link(src, dst)
                except OSError:  # another file system, or links not allowed
                    shutil.copyfile(src, dst)
            index += [{**e, "shard": e["shard"] + offset} for e in r.info["episodes"]]
            offset += len(r.info["files"])
            if acc is not None:
                for i in range(len(r)):
                    with _NPZ_LOCK, np.load(io.BytesIO(r.read_bytes(i)), allow_pickle=False) as z:
                        acc.add(z["state"], z["action"])
            r.close()
        return _write_info(str(tmp_dir), name, features, files, index, acc)


def _write_info(tmp: str, name: str, features, files: list[str], index: list[dict], acc) -> dict[str, Any]:
    """Writes dataset_info.json (and norm_stats.json from `acc`, a StatsAccumulator or None) into `tmp`."""
    info: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "name": name,
        "features": features,
        "num_episodes": len(index),
        "num_steps": int(sum(e["num_steps"] for e in index)),
        "files": files,
        "episodes": index,
    }
    if acc is not None:
        stats = acc.result()
        info["norm_stats"] = stats.to_dict()
        _write_json(os.path.join(tmp, NORM_STATS_FILE), stats.to_dict())
    _write_json(os.path.join(tmp, INFO_FILE), info)
    return info


def _write_json(path: str, obj: Any) -> None:
    """Writes JSON via a temporary file and an atomic rename."""
    tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# -- reading ------------------------------------------------------------------------------------------


def read_info(path: str | os.PathLike) -> dict[str, Any]:
    """The dataset_info.json of the dataset at `path`, checked for format and consistency."""
    path = os.fspath(path)
    info_path = os.path.join(path, INFO_FILE)
    if not os.path.isdir(path):
        raise DatasetNotFoundError(f"no dataset at {path}: directory does not exist")
    if not os.path.isfile(info_path):
        raise DatasetNotFoundError(
            f"no {INFO_FILE} in {path}: not a sketcher episode dataset, or its write did not finish"
        )
    try:
        with open(info_path) as f:
            info = json.load(f)
    except (ValueError, UnicodeDecodeError) as e:
        raise DatasetError(f"{info_path} is not valid JSON ({e}): the dataset info is corrupt") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise DatasetError(f"{info_path}: not a {FORMAT!r} dataset info")
    if info.get("version") != VERSION:
        raise DatasetError(f"{info_path}: format version {info.get('version')} is not supported ({VERSION})")
    for key in ("files", "episodes", "features", "num_episodes"):
        if key not in info:
            raise DatasetError(f"{info_path}: missing key {key!r}")
    if len(info["episodes"]) != info["num_episodes"]:
        raise DatasetError(f"{info_path}: {len(info['episodes'])} indexed episodes != {info['num_episodes']}")
    return info


class EpisodeReader(Sequence[Episode]):
    """Random access to the episodes of a dataset written by `write_dataset`.

    Opening checks the info and that every shard exists and holds the indexed number of records;
    `reader[i]` checks the record's size and crc32 and raises `DatasetError` on a mismatch. Readers are
    picklable (shards are reopened lazily in each process) and safe to use from several threads.
    """

    def __init__(self, path: str | os.PathLike, *, verify: bool = True):
        self.path = os.path.abspath(os.fspath(path))
        self.info = read_info(self.path)
        self.verify = verify
        self._readers: dict[int, Any] = {}
        self._lock = threading.Lock()
        counts = [0] * len(self.info["files"])
        for e in self.info["episodes"]:
            counts[e["shard"]] += 1
        for i, name in enumerate(self.info["files"]):
            full = os.path.join(self.path, name)
            if not os.path.isfile(full):
                raise DatasetError(f"dataset {self.path}: shard {name} is missing")
            n = self._reader(i).num_records()
            if n != counts[i]:
                raise DatasetError(
                    f"dataset {self.path}: shard {name} holds {n} records, the info indexes {counts[i]} "
                    "(truncated or replaced file)"
                )

    def _reader(self, shard: int):
        from array_record.python.array_record_module import ArrayRecordReader

        r = self._readers.get(shard)
        if r is None:
            full = os.path.join(self.path, self.info["files"][shard])
            try:
                r = ArrayRecordReader(full)
            except RuntimeError as e:
                raise DatasetError(f"cannot open shard {full}: {e}") from None
            if not r.ok():
                raise DatasetError(f"cannot open shard {full}: the array_record file is corrupt")
            self._readers[shard] = r
        return r

    def __len__(self) -> int:
        return int(self.info["num_episodes"])

    @property
    def episode_lengths(self) -> list[int]:
        return [int(e["num_steps"]) for e in self.info["episodes"]]

    @property
    def features(self) -> dict[str, Any]:
        return self.info["features"]

    def read_bytes(self, i: int) -> bytes:
        """The raw record of episode `i`, checked against the index."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"episode {i} out of range for {len(self)} episodes")
        i = i % len(self)
        e = self.info["episodes"][i]
        with self._lock:
            reader = self._reader(e["shard"])
            try:
                (data,) = reader.read([e["record"]])
            except RuntimeError as err:
                raise DatasetError(
                    f"episode {i} ({self.info['files'][e['shard']]} record {e['record']}) is corrupt: {err}"
                ) from None
        if self.verify and (len(data) != e["nbytes"] or zlib.crc32(data) != e["crc32"]):
            raise DatasetError(
                f"episode {i} ({self.info['files'][e['shard']]} record {e['record']}) is corrupt: "
                f"{len(data)} bytes / crc32 mismatch with the index"
            )
        return data

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        return Episode.from_bytes(self.read_bytes(int(i)))

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self)):
            yield self[i]

    def norm_stats(self):
        """The `NormStats` of norm_stats.json (if present) else of the info; None if neither has them."""
        from sketcher_jax.data.normalize import NormStats, load_norm_stats

        p = os.path.join(self.path, NORM_STATS_FILE)
        if os.path.isfile(p):
            return load_norm_stats(p)
        d = self.info.get("norm_stats")
        return None if d is None else NormStats.from_dict(d)

    def close(self) -> None:
        with self._lock:
            for r in self._readers.values():
                r.close()
            self._readers.clear()

    def __getstate__(self):
        return {"path": self.path, "info": self.info, "verify": self.verify}

    def __setstate__(self, state):
        self.path, self.info, self.verify = state["path"], state["info"], state["verify"]
        self._readers = {}
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return f"EpisodeReader({self.path!r}, episodes={len(self)}, steps={self.info.get('num_steps')})"
