"""Where training metrics go: `metrics.jsonl` (one JSON object per logged step, appended across
resumes) and TensorBoard event files under `<workdir>/tensorboard` (tensorboardX, no TensorFlow)."""

from __future__ import annotations

import json
import math
from pathlib import Path


class MetricsLog:
    """`write(step, metrics)` appends a row to metrics.jsonl and one scalar per key to TensorBoard.
    With `enabled=False` (every process but the first of a multi-host run) it writes nothing."""

    def __init__(self, workdir: Path, *, tensorboard: bool = True, enabled: bool = True):
        self.path = Path(workdir) / "metrics.jsonl"
        self._file = self.path.open("a") if enabled else None
        self._tb = None
        if tensorboard and enabled:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(Path(workdir) / "tensorboard"))

    def write(self, step: int, metrics: dict[str, float]) -> None:
        if self._file is None:
            return
        self._file.write(json.dumps({"step": step, **metrics}) + "\n")
        self._file.flush()
        if self._tb is not None:
            for key, value in metrics.items():
                if key != "step" and isinstance(value, (int, float)) and math.isfinite(value):
                    self._tb.add_scalar(key, value, step)
            self._tb.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        if self._tb is not None:
            self._tb.close()
