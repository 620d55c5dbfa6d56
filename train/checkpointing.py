"""Orbax checkpoints of a training run: train state + grain iterator state, with safe resume.

Layout of a workdir:
  checkpoints/<step>/{state, data}   Orbax CheckpointManager (async saves, keep policy)
  assets/                            config.json, model_config.json, norm_stats.json, tokenizer.model
  metrics.jsonl                      one JSON object per logged step

`restore_latest` walks the saved steps from the newest down: a corrupt or partial checkpoint is
reported with a warning and the previous one is used.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

import grain
import orbax.checkpoint as ocp

log = logging.getLogger(__name__)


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
        there is none. Unreadable checkpoints are skipped with a warning."""
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                restored = self.manager.restore(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(abstract_state),
                        data=grain.checkpoint.CheckpointRestore(item=data_iter),
                    ),
                )
            except Exception as e:  # orbax raises many types for truncated / corrupt files
                reason = f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
                moved = self._quarantine(step)
                log.warning(
                    "checkpoint at step %d is unreadable (%s); moved to %s, trying the previous one",
                    step,
                    reason,
                    moved,
                )
                continue
            return restored.state, step
        return None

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
