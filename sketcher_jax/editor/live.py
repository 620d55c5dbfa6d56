"""Live mode: a person corrects the agent's proposed sketch before the agent acts on it.

`LiveEditor` is an `on_sketch` callback for `SketchAgent` (directly, or through the policy server's
`--editor`). Each call posts a `Proposal` (the current ego view, the proposed sketch and subtask) and
blocks the agent until the proposal is approved in the editor page, edited or not, or until
`approve_after` seconds have passed (then the proposal is taken unchanged; None waits for ever).
The approved (sketch, subtask) is what the agent renders and acts on.
"""

from __future__ import annotations

import dataclasses
import itertools
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from sketcher_jax.sketch import Sketch, SketchError, SketchSpec, validate


@dataclasses.dataclass
class Proposal:
    """One sketch waiting for a person."""

    id: int
    env: int
    session: Any
    step: Any
    image: np.ndarray  # u8[H, W, 3] ego view the sketch is drawn on
    sketch: Sketch
    subtask: str | None
    instruction: str
    created: float
    deadline: float | None  # time.time() at which it is approved unchanged (None: never)
    result: tuple[Sketch, str | None] | None = None
    resolved_by: str = ""  # "person" or "timeout"
    event: threading.Event = dataclasses.field(default_factory=threading.Event)

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


class LiveEditor:
    """See the module docstring. `subscribe(fn)` registers fn(event, proposal) for "proposal" and
    "resolved" events (called from the agent's thread or the approving thread)."""

    def __init__(self, approve_after: float | None = 30.0, *, spec: SketchSpec | None = None):
        if approve_after is not None and approve_after < 0:
            raise ValueError(f"approve_after must be >= 0 seconds or None (wait), got {approve_after}")
        self.approve_after, self.spec = approve_after, spec
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._pending: dict[int, Proposal] = {}
        self._listeners: list[Callable[[str, Proposal], None]] = []
        self.resolved: list[Proposal] = []  # in resolution order (for inspection and tests)

    def subscribe(self, fn: Callable[[str, Proposal], None]) -> None:
        self._listeners.append(fn)

    def _emit(self, event: str, p: Proposal) -> None:
        for fn in list(self._listeners):
            fn(event, p)

    def pending(self) -> list[Proposal]:
        with self._lock:
            return sorted(self._pending.values(), key=lambda p: p.id)

    def __call__(self, env_index: int, observation: Mapping[str, Any], proposed: Sketch):
        now = time.time()
        p = Proposal(
            id=next(self._ids),
            env=int(env_index),
            session=observation.get("session"),
            step=observation.get("step"),
            image=np.ascontiguousarray(np.asarray(observation["base_rgb"], np.uint8)),
            sketch=proposed,
            subtask=observation.get("proposed_subtask"),
            instruction=str(observation.get("instruction", "")),
            created=now,
            deadline=None if self.approve_after is None else now + self.approve_after,
        )
        with self._lock:
            self._pending[p.id] = p
        self._emit("proposal", p)
        p.event.wait(self.approve_after)
        with self._lock:
            self._pending.pop(p.id, None)
            if p.result is None:
                p.result, p.resolved_by = (proposed, None), "timeout"
            self.resolved.append(p)
        p.event.set()
        self._emit("resolved", p)
        return p.result

    def approve(
        self, proposal_id: int, sketch: Sketch | Mapping | None = None, subtask: str | None = None
    ) -> Sketch:
        """Approves a pending proposal with `sketch` (a Sketch or its canonical dict; None: as proposed)
        and `subtask` (None or "": as proposed). Raises `SketchError` for a sketch outside the image or
        beyond the spec's counts, `KeyError` for an unknown or already resolved proposal."""
        with self._lock:
            p = self._pending.get(int(proposal_id))
        if p is None:
            raise KeyError(f"proposal {proposal_id} is not pending (already approved or timed out)")
        if sketch is None:
            sketch = p.sketch
        elif not isinstance(sketch, Sketch):
            if not isinstance(sketch, Mapping):
                raise SketchError(f"sketch must be a map of primitives, got {type(sketch).__name__}")
            sketch = Sketch.from_dict(dict(sketch))
        sketch = validate(sketch, p.width, p.height, spec=self.spec)
        if subtask is not None and not isinstance(subtask, str):
            raise SketchError(f"subtask must be text, got {type(subtask).__name__}")
        text = " ".join((subtask or "").split()) or None
        with self._lock:
            if p.id not in self._pending or p.result is not None:
                raise KeyError(f"proposal {proposal_id} is not pending (already approved or timed out)")
            p.result, p.resolved_by = (sketch, text), "person"
        p.event.set()
        return sketch
