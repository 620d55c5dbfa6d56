"""Orbax checkpoints of a training run: train state + grain iterator state, with safe resume.

Layout of a workdir:
  checkpoints/<step>/{state, data}   Orbax CheckpointManager (async saves, keep policy)
  checkpoints_unreadable/<step>-<t>  corrupt checkpoints moved aside by `restore_latest`
  assets/                            config.json, model_config.json, norm_stats.json, tokenizer.model
  metrics.jsonl                      one JSON object per logged step

`restore_latest` walks the saved steps from the newest down. A checkpoint shown to be unreadable
(missing or truncated files, metadata that does not parse, array data the storage layer cannot
decode) is moved aside with a warning and the previous one is tried. A readable checkpoint whose
tree does not fit this run's train state (EMA turned on or off, other frozen groups, another model
variant) raises `CheckpointMismatchError`, naming the leaves that differ, and moves nothing; so does
every other error (I/O, out of memory), which propagates unchanged.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import grain
import jax
import numpy as np
import orbax.checkpoint as ocp

log = logging.getLogger(__name__)

# tensorstore reports a missing, truncated or undecodable file with these status codes (as the
# prefix of a ValueError's message); any other code (UNKNOWN, RESOURCE_EXHAUSTED, PERMISSION_DENIED,
# ...) is not evidence that the checkpoint itself is bad.
_CORRUPT_STATUS = ("DATA_LOSS:", "NOT_FOUND:", "OUT_OF_RANGE:")
_MAX_LISTED = 10


class CheckpointMismatchError(ValueError):
    """A readable checkpoint whose saved tree differs from the train state this run builds."""

    def __init__(self, directory: Path, differences: list[str]):
        self.directory = directory
        self.differences = differences
        listed = "\n".join(f"  {d}" for d in differences[:_MAX_LISTED])
        more = len(differences) - _MAX_LISTED
        if more > 0:
            listed += f"\n  ... and {more} more"
        super().__init__(
            f"checkpoint {directory} does not fit this run's train state ({len(differences)} "
            f"difference{'s' if len(differences) != 1 else ''}):\n{listed}\n"
            "It was saved by a run set up differently (optimizer.ema_decay on/off, optimizer.frozen, "
            "another model variant, another process count?). Resume with that setup, or train in a "
            "new --workdir; no checkpoint was moved."
        )


class _Unreadable(Exception):
    """A step directory that lacks what a finalised checkpoint has."""


def _is_unreadable(e: BaseException) -> bool:
    """Whether `e` (or an exception it was raised from) says a checkpoint file is missing or corrupt."""
    seen = 0
    while e is not None and seen < 8:
        if isinstance(e, (_Unreadable, FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError)):
            return True
        if isinstance(e, ValueError) and str(e).startswith(_CORRUPT_STATUS):
            return True
        e, seen = e.__cause__, seen + 1
    return False


def _reason(e: BaseException) -> str:
    return f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"


def _leaves(tree: Any) -> dict[str, Any]:
    """Leaves by dotted path (`opt_state.0.mu.llm.w`), the way Orbax names the saved arrays."""

    def name(entry: Any) -> str:
        for attr in ("key", "name", "idx"):
            if hasattr(entry, attr):
                return str(getattr(entry, attr))
        return str(entry)

    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {".".join(name(k) for k in path): leaf for path, leaf in flat}


def _describe(leaf: Any) -> str:
    dtype, shape = getattr(leaf, "dtype", None), getattr(leaf, "shape", None)
    if dtype is None or shape is None:
        return type(leaf).__name__
    return f"{np.dtype(dtype).name}{list(shape)}"


def tree_differences(saved: Any, target: Any) -> list[str]:
    """What differs between a saved metadata tree and a target (abstract) tree: leaves present on
    one side only, and leaves whose shape or dtype differ. Empty when the target fits."""
    have, want = _leaves(saved), _leaves(target)
    out = []
    for key in sorted(have.keys() | want.keys()):
        if key not in want:
            out.append(f"{key}: in the checkpoint ({_describe(have[key])}), not in this run's state")
        elif key not in have:
            out.append(f"{key}: in this run's state ({_describe(want[key])}), not in the checkpoint")
        else:
            a, b = have[key], want[key]
            shapes = getattr(a, "shape", None), getattr(b, "shape", None)
            dtypes = getattr(a, "dtype", None), getattr(b, "dtype", None)
            if (
                None not in shapes
                and tuple(shapes[0]) != tuple(shapes[1])
                or (None not in dtypes and np.dtype(dtypes[0]) != np.dtype(dtypes[1]))
            ):
                out.append(f"{key}: checkpoint {_describe(a)}, this run {_describe(b)}")
    return out


class Checkpointer:
    """Saves and restores (train state, data iterator) under `workdir/checkpoints`."""

    def __init__(self, workdir: str | Path, *, every: int, keep: int, async_save: bool = True):
        self.directory = Path(workdir).expanduser().absolute() / "checkpoints"
        self.every = every
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            save_interval_steps=max(every, 1),
            enable_async_checkpointing=async_save,
            create=True,
        )
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, step: int, state: Any, data_iter: Any, *, force: bool = False) -> bool:
        """Saves at `step` if the interval says so (or `force`); returns whether it saved."""
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state), data=grain.checkpoint.CheckpointSave(item=data_iter)
        )
        return self.manager.save(step, args=args, force=force)

    def restore_latest(self, abstract_state: Any, data_iter: Any) -> tuple[Any, int] | None:
        """(state, step) of the newest readable checkpoint, restoring `data_iter` in place; None if
        there is none. Corrupt checkpoints are moved aside with a warning and the previous one is
        tried; one that does not fit `abstract_state` raises `CheckpointMismatchError`, and any other
        error propagates, both leaving every checkpoint in place."""
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                self._check(step, abstract_state)
                restored = self.manager.restore(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(abstract_state),
                        data=grain.checkpoint.CheckpointRestore(item=data_iter),
                    ),
                )
            except Exception as e:
                if not _is_unreadable(e):
                    raise
                moved = self._quarantine(step)
                log.warning(
                    "checkpoint at step %d is unreadable (%s); moved to %s, trying the previous one",
                    step,
                    _reason(e),
                    moved,
                )
                continue
            return restored.state, step
        return None

    def _check(self, step: int, abstract_state: Any) -> None:
        """Raises `_Unreadable` (or the storage layer's decoding error) for a step directory that is
        incomplete or corrupt, `CheckpointMismatchError` for one whose saved tree (read from its
        metadata, before any array is restored) differs from `abstract_state`."""
        path = self.directory / str(step)
        for item in ("state", "data"):
            if not (path / item).is_dir():
                raise _Unreadable(f"{path} has no {item!r} item")
        data = path / "data"
        saved = sorted(data.glob("process_*-of-*.json"))
        if not saved:
            raise _Unreadable(f"{data} holds no data iterator state")
        mine = data / f"process_{jax.process_index()}-of-{jax.process_count()}.json"
        if not mine.exists():
            if any(p.name.endswith(f"-of-{jax.process_count()}.json") for p in saved):
                raise _Unreadable(f"{mine} is missing")
            raise CheckpointMismatchError(
                path, [f"data: iterator states {[p.name for p in saved]}, this run needs {mine.name}"]
            )
        handler = ocp.StandardCheckpointHandler()
        try:
            metadata = handler.metadata(path / "state")  # reads _METADATA and each array's header
        finally:
            handler.close()
        differences = tree_differences(getattr(metadata, "tree", metadata), abstract_state)
        if differences:
            raise CheckpointMismatchError(path, differences)

    def _quarantine(self, step: int) -> Path:
        """Moves an unreadable step aside (kept for inspection) so that training can save it again."""
        dest = self.directory.parent / "checkpoints_unreadable" / f"{step}-{int(time.time())}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(self.directory / str(step), dest)
        self.manager.reload()
        return dest

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.close()
