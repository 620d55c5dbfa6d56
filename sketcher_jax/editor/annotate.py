"""Annotate mode: step through a dataset's episodes, mark subtask boundaries, draw sketches, write the
subtask texts, and save them in our schema (`data.episodes.Annotation`).

`AnnotationStore` opens one dataset folder (our array_record format, `data.write_dataset`) and is the
only thing the editor page reaches: the page names episodes and steps by index, never paths, so file
access stays inside that folder. Saving validates every sketch against the keyframe image
(`sketch.validate`, strict) and the annotation against the episode (`Annotation.check`), then rewrites
the dataset atomically with `write_dataset` (a temporary sibling renamed into place), keeping its name,
shard size, episodes and norm stats.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping
from typing import Any

import numpy as np

from sketcher_jax.data.episodes import (
    Annotation,
    DatasetError,
    Episode,
    EpisodeReader,
    Subtask,
    write_dataset,
)
from sketcher_jax.sketch import Sketch, SketchError, validate


class AnnotationError(ValueError):
    """An annotation the page sent that breaks the schema (the message names subtask and problem)."""


class AnnotationStore:
    """See the module docstring. Thread-safe; caches the episode being viewed."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.path.realpath(os.fspath(path))
        self._lock = threading.Lock()
        self._reader = EpisodeReader(self.path)
        self._cache: tuple[int, Episode] | None = None

    def __len__(self) -> int:
        return len(self._reader)

    def _episode(self, i: int) -> Episode:
        if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < len(self._reader):
            raise AnnotationError(f"episode {i!r} out of range: the dataset has {len(self._reader)} episodes")
        if self._cache is None or self._cache[0] != i:
            self._cache = (i, self._reader[i])
        return self._cache[1]

    def summary(self) -> dict[str, Any]:
        with self._lock:
            info = self._reader.info
            return {
                "name": info.get("name", "") or os.path.basename(self.path),
                "num_episodes": len(self._reader),
                "episodes": [
                    {"index": i, "num_steps": e["num_steps"], "annotated": bool(e.get("annotated"))}
                    for i, e in enumerate(info["episodes"])
                ],
            }

    def episode(self, i: int) -> dict[str, Any]:
        with self._lock:
            ep = self._episode(i)
            ann = ep.annotation or Annotation()
            return {
                "index": i,
                "instruction": ep.language_instruction,
                "num_steps": ep.num_steps,
                "width": int(ep.base_rgb.shape[2]),
                "height": int(ep.base_rgb.shape[1]),
                "annotation": {
                    "subtasks": [s.to_dict() for s in ann.subtasks],
                    "scene_changes": list(ann.scene_changes),
                },
            }

    def frame(self, i: int, step: int) -> np.ndarray:
        with self._lock:
            ep = self._episode(i)
            if not isinstance(step, int) or isinstance(step, bool) or not 0 <= step < ep.num_steps:
                raise AnnotationError(f"step {step!r} out of range: episode {i} has {ep.num_steps} steps")
            return ep.base_rgb[step]

    def annotation_from(self, i: int, data: Mapping[str, Any]) -> Annotation:
        """The `Annotation` the page sent for episode i, validated; `AnnotationError` names the problem."""
        with self._lock:
            ep = self._episode(i)
        if not isinstance(data, Mapping) or not isinstance(data.get("subtasks", []), list):
            raise AnnotationError("annotation must be {'subtasks': [...], 'scene_changes': [...]}")
        H, W = ep.base_rgb.shape[1:3]
        subtasks = []
        for k, s in enumerate(data.get("subtasks", [])):
            if not isinstance(s, Mapping):
                raise AnnotationError(f"subtask {k}: expected a map, got {type(s).__name__}")
            try:
                sketch = s.get("sketch", {})
                sketch = Sketch.from_dict(dict(sketch)) if isinstance(sketch, Mapping) else _parse(sketch)
                sketch = validate(sketch, W, H)
                st = Subtask.from_dict({**s, "sketch": sketch.to_json()})
            except SketchError as e:
                raise AnnotationError(f"subtask {k}: sketch: {e}") from None
            except (KeyError, TypeError, ValueError) as e:
                raise AnnotationError(f"subtask {k}: {type(e).__name__}: {e}") from None
            subtasks.append(Subtask(**{**st.to_dict(), "text": " ".join(st.text.split())}))
        try:
            ann = Annotation(subtasks=tuple(subtasks), scene_changes=tuple(data.get("scene_changes", [])))
            ann.check(ep.num_steps)
        except (DatasetError, TypeError, ValueError) as e:
            raise AnnotationError(str(e)) from None
        return ann

    def save(self, i: int, data: Mapping[str, Any]) -> Annotation:
        """Validates and writes episode i's annotation (the other episodes are rewritten unchanged).
        Returns the saved `Annotation`."""
        ann = self.annotation_from(i, data)
        with self._lock:
            info = self._reader.info
            per_shard = max(1, sum(1 for e in info["episodes"] if e["shard"] == 0))
            reader = self._reader
            episodes = (
                reader[j].replace(annotation=ann) if j == i else reader[j] for j in range(len(reader))
            )
            write_dataset(
                self.path,
                episodes,
                episodes_per_shard=per_shard,
                overwrite=True,
                norm_stats="norm_stats" in info,
                name=info.get("name", ""),
            )
            reader.close()
            self._reader = EpisodeReader(self.path)
            self._cache = None
        return ann


def _parse(text: Any) -> Sketch:
    from sketcher_jax.sketch import parse

    return parse(text if isinstance(text, str) else str(text))
