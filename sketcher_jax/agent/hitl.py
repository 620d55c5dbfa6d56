"""Human-in-the-loop sketch correction: callbacks for `SketchAgent(on_sketch=...)`."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from sketcher_jax.sketch import Sketch, box_iou


class OracleCorrector:
    """The simulated human of the paper's "+ Human-in-Loop" rows: replaces a proposed sketch whose
    target box (the first box) has IoU < `tau` with the ground-truth box by the ground-truth sketch,
    read from `observation['gt_sketch']` (None there: no usable ground truth, keep the proposal). With
    `on_target(proposed, gt) -> bool`, that judge replaces the box rule: the human then also corrects a
    sketch whose box is right but whose points or arrow are not (`mjx_envs.evaluate --hitl
    oracle_target` passes the failure attribution's own test). A proposal that did not parse (None) gets
    the ground truth and, where the observation has it, `observation['gt_subtask']`: the human writes
    what the model could not."""

    def __init__(self, tau: float = 0.5, on_target: Callable[[Sketch, Sketch], bool] | None = None):
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {tau}")
        self.tau, self.on_target = tau, on_target

    def __call__(
        self, env_index: int, observation: Mapping[str, Any], proposed: Sketch | None
    ) -> Sketch | tuple[Sketch, str | None] | None:
        if "gt_sketch" not in observation:
            raise KeyError(f"env {env_index}: the oracle corrector needs observation['gt_sketch']")
        gt = observation["gt_sketch"]
        if gt is None or not gt.boxes:  # no usable ground truth (e.g. the target is out of view)
            return proposed
        if proposed is None:
            return gt, observation.get("gt_subtask")
        if self.on_target is not None:
            return proposed if self.on_target(proposed, gt) else gt
        iou = box_iou(proposed.boxes[0], gt.boxes[0]) if proposed.boxes else 0.0
        return gt if iou < self.tau else proposed
