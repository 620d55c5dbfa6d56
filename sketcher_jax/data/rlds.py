"""RLDS episodes in TFDS format: a reader for external robot datasets (Open-X / LIBERO layout) and a
TFDS-format writer for our episodes. Neither needs TensorFlow for array_record datasets.

Reading: `RLDSReader(path, mapping=LIBERO)` opens a TFDS dataset directory (the one holding
dataset_info.json and features.json) with `tfds.builder_from_directory`. array_record datasets are read
through `builder.as_data_source(split)` (random access, numpy decoding, no TensorFlow); tfrecord
datasets (how most Open-X releases ship) need TensorFlow (`pip install 'sketcher-jax[tf]'`) and are
read sequentially with `builder.as_dataset`. Each episode becomes an `Episode` via an `RLDSMapping`.

Key mapping (`RLDSMapping`): every field is a feature path in the episode, "/"-separated from the
episode root. Paths under "steps/" are per-step features (stacked over the episode's steps); others are
episode-level features.

    field                 LIBERO (Open-X layout)            SKETCHER (our TFDS layout)
    base_rgb              steps/observation/image           steps/observation/base_rgb
    wrist_rgb             steps/observation/wrist_image     steps/observation/wrist_rgb
    state                 (steps/observation/state,)        (steps/observation/state,)
    action                (steps/action,)                   (steps/action,)
    language_instruction  steps/language_instruction        language_instruction
    is_first / is_last    steps/is_first / steps/is_last    steps/is_first / steps/is_last
    annotation            None                              annotation  (our Annotation JSON)

`state` and `action` are tuples of paths concatenated along the last axis (e.g. DROID's
("steps/observation/joint_position", "steps/observation/gripper_position")); scalar per-step features
count as one dim. `wrist_rgb=None` (a dataset with one camera) fills the wrist view with zeros of the
base view's shape; `is_first` / `is_last` None derive them from the step order; `annotation` None
leaves the episode unannotated (action samples only, or annotate it with `data.annotate`).
`rotate_images` turns both views by 180 degrees (LIBERO's original renders are upside down; the
Open-X conversions usually have them upright already). A mapping can be loaded from JSON
(`RLDSMapping.from_json`; the CLI's `--mapping file.json`). A path that the dataset lacks raises
`RLDSMappingError` naming the field, the path and the features that exist.

Writing: `write_rlds(path, episodes)` stores episodes in the SKETCHER layout above (steps also carry
`is_terminal` and `language_instruction`, Open-X style), images PNG-encoded with OpenCV, through
`tfds.core.SequentialWriter` with array_record shards; atomic like `write_dataset`. The result opens with
`tfds.builder_from_directory(path)` and with `RLDSReader(path, mapping=SKETCHER)`.

Training reads our own array_record episode format (`episodes.py`); `convert` (CLI:
`python -m sketcher_jax.data.rlds convert --src DIR --out DIR [--mapping libero]`) turns an RLDS
dataset into it, computing its norm stats on the way. `show` (CLI: `python -m sketcher_jax.data.rlds show
--src DIR [--mapping libero]`) prints a dataset's features and its first episode as the mapping reads it,
iterating (so tfrecord datasets work too). The CLI reports user errors (bad path, dataset or mapping) in
one line and exits 2.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sketcher_jax import cli
from sketcher_jax.atomic import atomic_directory
from sketcher_jax.data.episodes import Annotation, DatasetError, Episode, write_dataset

STEPS = "steps"
SPLIT = "train"


class RLDSMappingError(DatasetError, KeyError):
    """An `RLDSMapping` path that the dataset does not have (or that has the wrong kind of feature)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


@dataclasses.dataclass(frozen=True)
class RLDSMapping:
    """Where each `Episode` field lives in an RLDS episode (see the module docstring)."""

    base_rgb: str = "steps/observation/image"
    wrist_rgb: str | None = "steps/observation/wrist_image"
    state: tuple[str, ...] = ("steps/observation/state",)
    action: tuple[str, ...] = ("steps/action",)
    language_instruction: str = "steps/language_instruction"
    is_first: str | None = "steps/is_first"
    is_last: str | None = "steps/is_last"
    annotation: str | None = None
    rotate_images: bool = False

    def __post_init__(self):
        for name in ("state", "action"):
            v = getattr(self, name)
            object.__setattr__(self, name, (v,) if isinstance(v, str) else tuple(v))
            if not getattr(self, name):
                raise ValueError(f"RLDSMapping.{name} needs at least one feature path")

    def paths(self) -> dict[str, str]:
        """{field (e.g. 'state[1]'): path} of every mapped feature."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "rotate_images" or v is None:
                continue
            if isinstance(v, tuple):
                out.update({f"{f.name}[{i}]": p for i, p in enumerate(v)})
            else:
                out[f.name] = v
        return out

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RLDSMapping:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown RLDSMapping keys {sorted(unknown)}; known: {sorted(names)}")
        for k, v in d.items():
            if k == "rotate_images":
                ok = isinstance(v, bool)
            elif k in ("state", "action"):
                seq = isinstance(v, (list, tuple)) and all(isinstance(x, str) for x in v)
                ok = isinstance(v, str) or seq
            else:
                ok = isinstance(v, str) or (v is None and k not in ("base_rgb", "language_instruction"))
            if not ok:
                raise ValueError(f"RLDSMapping.{k}: bad value {v!r} (see the RLDSMapping docs for its type)")
        return cls(**d)

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> RLDSMapping:
        try:
            with open(path) as f:
                d = json.load(f)
        except ValueError as e:
            raise ValueError(f"RLDS mapping file {path} is not valid JSON: {e}") from None
        if not isinstance(d, dict):
            raise ValueError(f"RLDS mapping file {path} must hold a JSON object")
        return cls.from_dict(d)


LIBERO = RLDSMapping()
SKETCHER = RLDSMapping(
    base_rgb="steps/observation/base_rgb",
    wrist_rgb="steps/observation/wrist_rgb",
    language_instruction="language_instruction",
    annotation="annotation",
)
MAPPINGS = {"libero": LIBERO, "sketcher": SKETCHER}


def get_mapping(name_or_path: str | RLDSMapping) -> RLDSMapping:
    """A preset ('libero', 'sketcher'), a JSON file path, or an `RLDSMapping` as is."""
    if isinstance(name_or_path, RLDSMapping):
        return name_or_path
    if name_or_path in MAPPINGS:
        return MAPPINGS[name_or_path]
    if os.path.isfile(name_or_path):
        return RLDSMapping.from_json(name_or_path)
    raise ValueError(f"unknown RLDS mapping {name_or_path!r}: not one of {sorted(MAPPINGS)} nor a JSON file")


# -- feature specs ------------------------------------------------------------------------------------


def feature_paths(features) -> dict[str, Any]:
    """{"steps/observation/image": feature, ...}: every leaf feature of a TFDS FeaturesDict, with the
    per-step features of a `tfds.features.Dataset` under its name."""
    import tensorflow_datasets as tfds

    out: dict[str, Any] = {}

    def walk(feat, prefix):
        if isinstance(feat, tfds.features.Dataset):
            walk(feat.feature, prefix)
        elif isinstance(feat, tfds.features.FeaturesDict):
            for k, v in feat.items():
                walk(v, f"{prefix}/{k}" if prefix else k)
        else:
            out[prefix] = feat

    walk(features, "")
    return out


def _check_mapping(mapping: RLDSMapping, features, where: str) -> None:
    import tensorflow_datasets as tfds

    avail = feature_paths(features)
    steps_is_dataset = STEPS in features.keys() and isinstance(features[STEPS], tfds.features.Dataset)
    for field, path in mapping.paths().items():
        if path not in avail:
            raise RLDSMappingError(
                f"RLDS mapping field {field!r}: feature {path!r} is not in the dataset at {where}; "
                f"its features are: {', '.join(sorted(avail))}"
            )
        per_step = path.startswith(STEPS + "/")
        if per_step and not steps_is_dataset:
            raise RLDSMappingError(f"RLDS mapping field {field!r}: {where} has no 'steps' dataset feature")
        if field in ("base_rgb", "wrist_rgb"):
            if not per_step:
                raise RLDSMappingError(f"RLDS mapping field {field!r}: {path!r} must be a per-step feature")
            shape = tuple(avail[path].shape)
            if len(shape) != 3 or shape[-1] != 3:
                raise RLDSMappingError(
                    f"RLDS mapping field {field!r}: {path!r} has shape {shape}, "
                    "expected an RGB image [H, W, 3]"
                )


# -- reading ------------------------------------------------------------------------------------------


def open_builder(path: str | os.PathLike):
    """`tfds.builder_from_directory(path)`, with a `DatasetError` naming the problem when `path` is not a
    TFDS dataset directory."""
    import tensorflow_datasets as tfds

    path = os.path.abspath(os.fspath(path))
    if not os.path.isdir(path):
        raise DatasetError(f"no TFDS dataset at {path}: directory does not exist")
    if not os.path.isfile(os.path.join(path, "dataset_info.json")):
        raise DatasetError(
            f"no TFDS dataset at {path}: no dataset_info.json (give the version directory, "
            "e.g. .../libero_10_no_noops/1.0.0)"
        )
    try:
        return tfds.builder_from_directory(path)
    except Exception as e:  # tfds raises many types on broken metadata
        raise DatasetError(f"cannot open the TFDS dataset at {path}: {type(e).__name__}: {e}") from None


def _get(tree: Mapping[str, Any], path: str) -> Any:
    x = tree
    for key in path.split("/"):
        x = x[key]
    return x


def _text(x: Any) -> str:
    if isinstance(x, np.ndarray):
        x = x.reshape(-1)[0] if x.size else b""
    return x.decode() if isinstance(x, bytes) else str(x)


def _stack_steps(steps: Any) -> Any:
    """Per-step dicts (a PythonDataSource, a list, an iterable of tf.data elements) -> a dict of
    arrays batched along axis 0; an already batched dict is returned as is."""
    if isinstance(steps, Mapping):
        return steps
    items = list(steps)
    if not items:
        raise DatasetError("RLDS episode without steps")

    def stack(xs):
        if isinstance(xs[0], Mapping):
            return {k: stack([x[k] for x in xs]) for k in xs[0]}
        if isinstance(xs[0], (bytes, str)):
            return list(xs)
        return np.stack([np.asarray(x) for x in xs])

    return stack(items)


def episode_from_rlds(raw: Mapping[str, Any], mapping: RLDSMapping) -> Episode:
    """One decoded RLDS episode (numpy; `steps` batched or per step) -> `Episode` via `mapping`."""
    top = dict(raw)
    steps = _stack_steps(raw[STEPS])

    def get(path: str) -> Any:
        if path.startswith(STEPS + "/"):
            return _get(steps, path[len(STEPS) + 1 :])
        return _get(top, path)

    def vector(paths: Sequence[str], name: str) -> np.ndarray:
        parts = []
        for p in paths:
            v = np.asarray(get(p), np.float32)
            if v.ndim == 1:
                v = v[:, None]
            if v.ndim != 2:
                raise DatasetError(f"{name}: feature {p!r} has per-step shape {v.shape[1:]}, expected [D]")
            parts.append(v)
        return np.concatenate(parts, -1)

    base = np.asarray(get(mapping.base_rgb))
    wrist = np.zeros_like(base) if mapping.wrist_rgb is None else np.asarray(get(mapping.wrist_rgb))
    if mapping.rotate_images:
        base, wrist = base[:, ::-1, ::-1].copy(), wrist[:, ::-1, ::-1].copy()
    instr = get(mapping.language_instruction)
    if isinstance(instr, list):
        instr = instr[0] if instr else ""
    ann = "" if mapping.annotation is None else _text(get(mapping.annotation))
    return Episode(
        base_rgb=base.astype(np.uint8, copy=False),
        wrist_rgb=wrist.astype(np.uint8, copy=False),
        state=vector(mapping.state, "state"),
        action=vector(mapping.action, "action"),
        language_instruction=_text(instr),
        is_first=None if mapping.is_first is None else np.asarray(get(mapping.is_first), bool),
        is_last=None if mapping.is_last is None else np.asarray(get(mapping.is_last), bool),
        annotation=Annotation.from_json(ann) if ann else None,
    )


class RLDSReader(Sequence[Episode]):
    """The episodes of a TFDS-format RLDS dataset as `Episode`s (see the module docstring).

    `reader[i]` needs an array_record dataset (random access without TensorFlow); iteration also works
    for tfrecord datasets when TensorFlow is installed. Picklable (reopens lazily in each process).
    """

    def __init__(self, path: str | os.PathLike, *, mapping: RLDSMapping | str = LIBERO, split: str = SPLIT):
        self.path = os.path.abspath(os.fspath(path))
        self.mapping = get_mapping(mapping)
        self.split = split
        self.builder = open_builder(self.path)
        if split not in self.builder.info.splits:
            raise DatasetError(
                f"{self.path} has no split {split!r}; splits: {list(self.builder.info.splits)}"
            )
        _check_mapping(self.mapping, self.builder.info.features, self.path)
        self.file_format = str(self.builder.info.file_format.value if self.builder.info.file_format else "")
        self._source = None

    @property
    def random_access(self) -> bool:
        return self.file_format == "array_record"

    def _data_source(self):
        if self._source is None:
            if not self.random_access:
                raise DatasetError(
                    f"{self.path} is stored as {self.file_format or 'tfrecord'}: no random access; "
                    "iterate the "
                    "reader instead (needs TensorFlow), or convert the dataset to array_record "
                    "(`tfds convert_format`)"
                )
            self._source = self.builder.as_data_source(split=self.split)
        return self._source

    def __len__(self) -> int:
        return int(self.builder.info.splits[self.split].num_examples)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError(f"episode {i} out of range for {len(self)} episodes")
        raw = self._data_source()[int(i) % len(self)]
        try:
            return episode_from_rlds(raw, self.mapping)
        except DatasetError as e:
            raise DatasetError(f"{self.path} episode {i}: {e}") from None

    def __iter__(self) -> Iterator[Episode]:
        if self.random_access:
            for i in range(len(self)):
                yield self[i]
            return
        try:
            import tensorflow  # noqa: F401
        except ImportError:
            raise DatasetError(
                f"{self.path} is stored as {self.file_format or 'tfrecord'}: reading it needs TensorFlow "
                "(pip install 'sketcher-jax[tf]'), or convert it to array_record (`tfds convert_format`)"
            ) from None
        import tensorflow_datasets as tfds

        ds = self.builder.as_dataset(split=self.split, shuffle_files=False)
        for i, raw in enumerate(tfds.as_numpy(ds)):
            try:
                yield episode_from_rlds(raw, self.mapping)
            except DatasetError as e:
                raise DatasetError(f"{self.path} episode {i}: {e}") from None

    def __getstate__(self):
        return {"path": self.path, "mapping": self.mapping, "split": self.split}

    def __setstate__(self, state):
        self.__init__(state["path"], mapping=state["mapping"], split=state["split"])

    def __repr__(self) -> str:
        return f"RLDSReader({self.path!r}, episodes={len(self)}, format={self.file_format})"


# -- writing ------------------------------------------------------------------------------------------


def _png(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))  # OpenCV wants BGR
    if not ok:
        raise DatasetError(f"cannot PNG-encode an image of shape {image.shape}")
    return buf.tobytes()


def rlds_features(episode: Episode):
    """The TFDS FeaturesDict of the SKETCHER layout for episodes shaped like `episode`."""
    import tensorflow_datasets as tfds

    f = tfds.features
    return f.FeaturesDict(
        {
            STEPS: f.Dataset(
                {
                    "observation": f.FeaturesDict(
                        {
                            "base_rgb": f.Image(shape=episode.base_rgb.shape[1:], encoding_format="png"),
                            "wrist_rgb": f.Image(shape=episode.wrist_rgb.shape[1:], encoding_format="png"),
                            "state": f.Tensor(shape=episode.state.shape[1:], dtype=np.float32),
                        }
                    ),
                    "action": f.Tensor(shape=episode.action.shape[1:], dtype=np.float32),
                    "is_first": f.Scalar(dtype=np.bool_),
                    "is_last": f.Scalar(dtype=np.bool_),
                    "is_terminal": f.Scalar(dtype=np.bool_),
                    "language_instruction": f.Text(),
                }
            ),
            "language_instruction": f.Text(),
            "annotation": f.Text(),
        }
    )


def _rlds_example(ep: Episode) -> dict[str, Any]:
    steps = [
        {
            "observation": {
                "base_rgb": _png(ep.base_rgb[t]),
                "wrist_rgb": _png(ep.wrist_rgb[t]),
                "state": ep.state[t],
            },
            "action": ep.action[t],
            "is_first": bool(ep.is_first[t]),
            "is_last": bool(ep.is_last[t]),
            "is_terminal": bool(ep.is_last[t]),
            "language_instruction": ep.language_instruction,
        }
        for t in range(ep.num_steps)
    ]
    return {
        STEPS: steps,
        "language_instruction": ep.language_instruction,
        "annotation": "" if ep.annotation is None else ep.annotation.to_json(),
    }


def write_rlds(
    path: str | os.PathLike,
    episodes: Iterable[Episode],
    *,
    name: str = "sketcher_episodes",
    version: str = "1.0.0",
    split: str = SPLIT,
    episodes_per_shard: int = 100,
    overwrite: bool = False,
) -> int:
    """Writes `episodes` as a TFDS-format RLDS dataset (SKETCHER layout, array_record, PNG images) at
    `path`, atomically (temporary sibling directory renamed at the end). Returns the episode count.

    No TensorFlow needed: images are encoded with OpenCV and `tfds.core.SequentialWriter` serialises
    the examples. All episodes must share the first one's shapes."""
    import tensorflow_datasets as tfds

    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"dataset already exists at {path} (pass overwrite=True to replace it)")
    with atomic_directory(Path(path)) as tmp_dir:
        tmp = str(tmp_dir)
        writer, features, n = None, None, 0
        for i, ep in enumerate(episodes):
            if not isinstance(ep, Episode):
                raise TypeError(f"episode {i}: expected an Episode, got {type(ep).__name__}")
            ep.check()
            if writer is None:
                features = ep.features()
                identity = tfds.core.dataset_info.DatasetIdentity(
                    name=name, version=version, data_dir=tmp, module_name=""
                )
                info = tfds.core.DatasetInfo(
                    builder=identity,
                    features=rlds_features(ep),
                    description="Action-Sketcher episodes (sketcher_jax.data.rlds, SKETCHER layout)",
                )
                writer = tfds.core.SequentialWriter(
                    ds_info=info, max_examples_per_shard=episodes_per_shard, file_format="array_record"
                )
                writer.initialize_splits([split])
            elif ep.features() != features:
                raise DatasetError(
                    f"episode {i}: features {ep.features()} differ from episode 0's {features}"
                )
            writer.add_examples({split: [_rlds_example(ep)]})
            n += 1
        if writer is None:
            raise DatasetError("no episodes to write")
        writer.close_all()
    return n


# -- conversion ---------------------------------------------------------------------------------------


def convert(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    mapping: RLDSMapping | str = LIBERO,
    split: str = SPLIT,
    image_size: int | None = None,
    max_episodes: int | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """RLDS dataset at `src` -> our episode dataset at `out` (`write_dataset`, with norm stats); images
    optionally resized to `image_size` squares; `progress` shows a bar over episodes. Returns the
    dataset info."""
    from sketcher_jax.data.samples import resize

    reader = RLDSReader(src, mapping=mapping, split=split)

    def stream():
        bar = cli.progress_bar(max_episodes, "convert", "ep", progress)
        for i, ep in enumerate(reader):
            if max_episodes is not None and i >= max_episodes:
                break
            if bar is not None:
                bar.update(1)
            if image_size is not None:
                ep = ep.replace(
                    base_rgb=np.stack([resize(x, image_size) for x in ep.base_rgb]),
                    wrist_rgb=np.stack([resize(x, image_size) for x in ep.wrist_rgb]),
                )
            yield ep
        if bar is not None:
            bar.close()

    name = os.path.basename(os.path.dirname(reader.path)) or os.path.basename(reader.path)
    return write_dataset(out, stream(), overwrite=overwrite, name=f"rlds_{name}")


def show(src: str | os.PathLike, *, mapping: RLDSMapping | str = LIBERO, split: str = SPLIT) -> None:
    """Prints the features of the TFDS dataset at `src` and episode 0 as `mapping` reads it. Episode 0 is
    read by iterating, so tfrecord datasets (no random access; need TensorFlow) work too."""
    mapping = get_mapping(mapping)
    builder = open_builder(src)
    for path, feat in sorted(feature_paths(builder.info.features).items()):
        print(f"{path:50s} {type(feat).__name__} {tuple(feat.shape)} {feat.np_dtype}")
    reader = RLDSReader(src, mapping=mapping, split=split)
    print(f"split {split!r}: {len(reader)} episodes, stored as {reader.file_format or 'tfrecord'}")
    ep = next(iter(reader), None)
    if ep is None:
        print("no episodes")
        return
    print(f"episode 0: {ep.num_steps} steps, features {ep.features()}, {ep.language_instruction!r}")


def main(argv=None) -> int:
    p = cli.ArgumentParser(
        prog="sketcher_jax.data.rlds", description="RLDS (TFDS format) datasets -> sketcher episode datasets"
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("convert", help="convert an RLDS dataset into a sketcher episode dataset")
    c.add_argument("--src", required=True, help="TFDS dataset directory (holds dataset_info.json)")
    c.add_argument("--out", required=True, help="output episode dataset directory")
    c.add_argument("--mapping", default="libero", help=f"{sorted(MAPPINGS)} or a JSON file of RLDSMapping")
    c.add_argument("--split", default=SPLIT)
    c.add_argument("--image-size", type=int, default=None, help="resize both views to N x N")
    c.add_argument("--max-episodes", type=int, default=None)
    c.add_argument("--overwrite", action="store_true")
    c.add_argument("--no-progress", action="store_true")
    s = sub.add_parser("show", help="print the features of a TFDS dataset and the mapping's view of it")
    s.add_argument("--src", required=True, help="TFDS dataset directory (holds dataset_info.json)")
    s.add_argument("--mapping", default="libero", help=f"{sorted(MAPPINGS)} or a JSON file of RLDSMapping")
    s.add_argument("--split", default=SPLIT)
    a = p.parse_args(argv)
    cli.setup(a.verbosity, compile_cache=False)
    try:
        if a.cmd == "convert":
            info = convert(
                a.src,
                a.out,
                mapping=a.mapping,
                split=a.split,
                image_size=a.image_size,
                max_episodes=a.max_episodes,
                overwrite=a.overwrite,
                progress=not a.no_progress,
            )
            print(f"wrote {info['num_episodes']} episodes ({info['num_steps']} steps) to {a.out}")
        else:
            show(a.src, mapping=a.mapping, split=a.split)
    except (DatasetError, ValueError, FileExistsError) as e:  # user errors: bad path, dataset or mapping
        return cli.fail(p.prog, e)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
