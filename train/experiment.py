"""The ablation experiment as one resumable command: MJX data -> training per row -> export -> closed-loop
evaluation per row and task -> `table.json`, `table.md`, `chart.png`.

    python -m train.experiment --workdir DIR [--variant small] [--episodes N] [--num-envs 128] \
        [--rows full,no_sketch_trained,...] [--tasks T ...] [--steps N] [--curriculum] [--time-budget S] \
        [--replan-every N]

Why one command: the table compares rows that differ in exactly one thing (a config override or an
evaluation option), so they must share the data, the recipe, the step count and the evaluation
episodes; this command holds all of that fixed and records it in DIR/experiment.json (a later command
on the same DIR with other settings is refused).

Phases, in order: `data` (the expert demonstrations of every task, rendered at the model's image size),
then for each row its training run(s) (`train.main.train`; with `--curriculum` the stage-1 / stage-2
runs it starts from, trained once and shared), the run's export (`train.export`), and one closed-loop
evaluation per task (`mjx_envs.evaluate.evaluate_agent`). Each phase writes its result atomically and
is skipped when that result exists; an interrupted training resumes from its checkpoint. With
`--time-budget S` a phase starts only when it can finish before S seconds (an evaluation is expected to
take as long as the longest earlier one of its task), a training run stops at a checkpoint
`TRAIN_RESERVE_S` before the budget, and the command prints the phases left and exits with 3: run the
same command again to go on. The table is rewritten after every command with every finished cell.

Rows (`ROWS`; `--help` lists them) differ from `full` in one thing each: a stage-3 config override, an
evaluation option on full's export (no_sketch_eval, full_grounded, hitl_oracle, hitl_oracle_target,
gt_upper: nothing trained), or, with `--curriculum`, the stages before stage 3. With `--curriculum` every
trained row starts from the shared stage 1 -> 2 export (stage 1 and 2 steps are `--stage1-fraction` /
`--stage2-fraction` of `--steps`); no_stage1 starts from stage 2 alone, no_stage2 from stage 1 alone.
`--set KEY=VALUE` changes the stage-3 recipe of every row.

Evaluation protocol: every row runs the same `--num-envs` episodes per task, from held-out layouts
(`mjx_envs.evaluate.eval_keys(--eval-seed)`, a key stream disjoint from the training episodes'), to
each task's episode limit (or `--max-steps`), executing `--replan-every` actions of each chunk (default
the whole chunk). A failed episode's first cause is attributed as in `mjx_envs.evaluate.attribute_failure`.

DIR holds experiment.json, data/, runs/<run>/{train/ (checkpoints, metrics.jsonl), export/, train.json,
export.json}, eval/<row>/<task>.json (the full metrics), video/<row>/ (MP4s of the first
`--video-envs` envs), cache/ (stage-1 corpora; compiled programs go to JAX's persistent cache, see
`sketcher_jax.cli`), and the table files.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import json
import math
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from sketcher_jax import cli


@dataclasses.dataclass(frozen=True)
class Row:
    """One row of the table: its stage-3 config overrides and evaluation options.

    Attributes:
      doc: what the row is (the paper's name where it has one).
      overrides: (dotted config key, value) pairs applied to the row's stage-3 config.
      export_of: evaluate this row's export instead of training one (evaluation-only rows).
      ablate: `AgentConfig.ablate` at evaluation.
      hitl: "oracle" (`OracleCorrector`: the box rule), "oracle_target" (it corrects every sketch the
        failure attribution calls off target) or "gt" (`GroundTruthSketcher`) at evaluation.
      ground: `AgentConfig.ground_sketch` at evaluation (the model re-answers stage 1's box and point
        questions for the sketch it wrote and acts on its answers).
      stages: with --curriculum, the stages trained before stage 3 (in order).
      curriculum_only: the row exists only with --curriculum (it differs from `full` in its stages).
    """

    doc: str
    overrides: tuple[tuple[str, Any], ...] = ()
    export_of: str | None = None
    ablate: str | None = None
    hitl: str | None = None
    ground: bool = False
    stages: tuple[int, ...] = (1, 2)
    curriculum_only: bool = False


ROWS = {
    "full": Row("the full model (with --curriculum: stage 1 -> 2 -> 3)"),
    "full_grounded": Row(
        "full's export, its sketches self-grounded (stage 1's box / point answers)",
        export_of="full",
        ground=True,
    ),
    "no_sketch_trained": Row(
        "w/o Visual Sketch: trained without the sketch image", (("data.sketch_image", False),)
    ),
    "no_sketch_eval": Row(
        "full's export evaluated with a blank sketch image", export_of="full", ablate="no_sketch"
    ),
    "task_level": Row(
        "one task-level sketch (trained and evaluated so)",
        (("data.task_level_sketch", True),),
        ablate="task_level",
    ),
    "no_spatial": Row("w/o spatial reasoning", (("data.spatial_reasoning", False),)),
    "no_box": Row("w/o box", (("data.sketch_primitives", ("keypoint", "arrow")),)),
    "no_keypoint": Row("w/o keypoint", (("data.sketch_primitives", ("box", "arrow")),)),
    "no_arrow": Row("w/o arrow", (("data.sketch_primitives", ("box", "keypoint")),)),
    "hitl_oracle": Row("full's export + oracle human in the loop", export_of="full", hitl="oracle"),
    "hitl_oracle_target": Row(
        "full's export + oracle human correcting every off-target sketch (box, points, arrow)",
        export_of="full",
        hitl="oracle_target",
    ),
    "gt_upper": Row("full's export, sketch and subtask from the ground truth", export_of="full", hitl="gt"),
    "pi0_baseline": Row(
        "pi0-style: no reasoning, no sketch (same data and steps)", (("data.reasoning", False),)
    ),
    "no_stage1": Row("w/o stage 1 (stage 2 -> 3)", stages=(2,), curriculum_only=True),
    "no_stage2": Row("w/o stage 2 (stage 1 -> 3)", stages=(1,), curriculum_only=True),
}

TRAIN_RESERVE_S = 30.0  # a budgeted training run stops this long before the budget (checkpoint, table)
MIN_PHASE_S = {"data": 120.0, "train": 90.0, "export": 30.0, "eval": 30.0}  # least time left to start one
EXIT_USAGE, EXIT_LEFT = 2, 3


class UsageError(ValueError):
    """A mistake in the command line or a workdir made with other settings: exit code 2, no traceback."""


# -- training runs --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Run:
    """A training run: its stage, steps, config overrides and the run whose export it starts from."""

    name: str
    stage: int
    steps: int
    overrides: tuple[tuple[str, Any], ...] = ()
    parent: Run | None = None

    def chain(self) -> list[Run]:
        """The runs this one needs, itself last."""
        return [*(self.parent.chain() if self.parent else []), self]


def assign(cfg, key: str, value) -> None:
    """Sets the dotted `key` of a ConfigDict; unknown keys and wrongly typed values are `UsageError`s."""
    parts, node = key.split("."), cfg
    for p in parts[:-1]:
        if p not in node or not hasattr(node[p], "keys"):
            raise UsageError(f"unknown config key {key!r}")
        node = node[p]
    if parts[-1] not in node:
        raise UsageError(f"unknown config key {key!r}")
    if isinstance(value, list):  # a literal list, or a tuple come back from experiment.json
        value = tuple(value)
    try:
        node[parts[-1]] = value
    except (TypeError, ValueError) as e:
        raise UsageError(f"config key {key!r}: {e}") from None


def parse_set(items: list[str]) -> list[tuple[str, Any]]:
    """`KEY=VALUE` strings -> (key, value); a value is a Python literal where it parses as one."""
    out = []
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--set takes KEY=VALUE, got {item!r}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        out.append((key.strip(), value))
    return out


# -- small helpers --------------------------------------------------------------------------------------


def write_json(path: Path, obj) -> None:
    """Writes JSON atomically (a temporary sibling renamed over `path`): the file is whole or absent."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        tmp.write_text(json.dumps(obj, indent=1, default=str))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_json(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def say(msg: str) -> None:
    print(f"[experiment] {msg}", flush=True)


class Budget:
    """Wall-clock budget of one command (None: unlimited), counted from its creation."""

    def __init__(self, seconds: float | None):
        self.seconds, self.start = seconds, time.monotonic()

    def left(self) -> float:
        return math.inf if self.seconds is None else self.seconds - (time.monotonic() - self.start)

    def deadline(self, reserve: float) -> float | None:
        return None if self.seconds is None else self.start + self.seconds - reserve


@contextlib.contextmanager
def stop_training_at(deadline: float | None) -> Iterator[threading.Event]:
    """A stop event for `train.main.train` that is set once `deadline` (time.monotonic) passes; after
    the block, `event.is_set()` says the run ended early (by the deadline or a signal)."""
    stop = threading.Event()
    timer = None
    if deadline is not None:
        timer = threading.Timer(max(0.0, deadline - time.monotonic()), stop.set)
        timer.daemon = True
        timer.start()
    try:
        yield stop
    finally:
        if timer is not None:
            timer.cancel()


# -- the experiment -------------------------------------------------------------------------------------


@dataclasses.dataclass
class Phase:
    """One resumable unit of work: `done()` says its result exists; `run()` makes it and returns False
    when it stopped early (budget or signal)."""

    name: str
    kind: str  # a key of MIN_PHASE_S
    done: Callable[[], bool]
    run: Callable[[], bool]
    task: str | None = None  # evaluations: the task


class Experiment:
    """The plan of one command (phases over the selected rows) and what the phases share: the spec
    (DIR/experiment.json), the data, one loaded policy and the envs."""

    def __init__(
        self, workdir: Path, spec: dict, rows: list[str], budget: Budget, *, chunk: int, video_envs: int
    ):
        self.dir, self.spec, self.rows, self.budget = workdir, spec, rows, budget
        self.chunk, self.video_envs = chunk, video_envs
        self.data = workdir / "data"
        self._policy: tuple[str, Any] | None = None
        self._envs: dict = {}
        self.runs = {name: self.row_run(name) for name in ROWS if name in rows or self._source_of(name, rows)}
        for run in {r.name: r for rr in self.runs.values() for r in rr.chain()}.values():
            self.config(run)  # bad --set keys / values fail here, before any work

    @staticmethod
    def _source_of(name: str, rows: list[str]) -> bool:
        """Whether a selected evaluation-only row evaluates row `name`'s export."""
        return any(ROWS[r].export_of == name for r in rows)

    # -- runs and configs --

    def row_run(self, name: str) -> Run:
        row = ROWS[name]
        if row.export_of:
            return self.row_run(row.export_of)
        spec, parent = self.spec, None
        if spec["curriculum"]:
            done: list[int] = []
            for stage in row.stages:
                done.append(stage)
                steps = max(1, round(spec["stage_fractions"][str(stage)] * spec["steps"]))
                parent = Run("stage" + "+".join(map(str, done)), stage, steps, parent=parent)
        return Run(name, 3, spec["steps"], row.overrides, parent)

    def run_dir(self, run: Run) -> Path:
        return self.dir / "runs" / run.name

    def config(self, run: Run):
        from configs import stage1, stage2, stage3

        spec = self.spec
        cfg = {1: stage1, 2: stage2, 3: stage3}[run.stage].get_config(spec["variant"])
        cfg.seed = spec["seed"]
        cfg.num_epochs, cfg.num_train_steps = 0, run.steps
        cfg.data.path = str(self.data)
        cfg.data.tasks = tuple(spec["tasks"])
        cfg.data.cache_dir = str(self.dir / "cache")
        cfg.eval_every = 0
        cfg.init_from = str(self.run_dir(run.parent) / "export") if run.parent else ""
        if run.stage == 3:
            for key, value in spec["set"]:
                assign(cfg, key, value)
        for key, value in run.overrides:
            assign(cfg, key, value)
        return cfg

    # -- phases --

    def plan(self) -> list[Phase]:
        phases = [Phase("data", "data", self._data_done, self._data)]
        seen: set[str] = set()
        for name in self._ordered_rows():
            for run in self.runs[name].chain():
                if run.name in seen:
                    continue
                seen.add(run.name)
                d = self.run_dir(run)
                phases.append(
                    Phase(f"train {run.name}", "train", (d / "train.json").is_file, self._trainer(run))
                )
                phases.append(
                    Phase(f"export {run.name}", "export", (d / "export.json").is_file, self._exporter(run))
                )
            if name in self.rows:
                for task in self.spec["tasks"]:
                    done = self.eval_path(name, task).is_file
                    phases.append(
                        Phase(f"eval {name}/{task}", "eval", done, self._evaluator(name, task), task)
                    )
        return phases

    def min_s(self, phase: Phase) -> float:
        """Least time left to start `phase`: the floor of its kind; for an evaluation also the longest
        earlier evaluation of its task (they include compilation, so this errs on the safe side)."""
        if phase.kind != "eval":
            return MIN_PHASE_S[phase.kind]
        earlier = (read_json(p) for p in self.dir.glob(f"eval/*/{phase.task}.json"))
        return max([MIN_PHASE_S["eval"], *(1.2 * m.get("phase_s", 0.0) for m in earlier if m)])

    def _ordered_rows(self) -> list[str]:
        """Selected rows in `ROWS` order, each evaluation-only row right after the row it evaluates (one
        policy is kept loaded at a time); a source row that is not selected is trained, not evaluated."""
        out = []
        for name in ROWS:
            if name in self.runs and not ROWS[name].export_of:
                out.append(name)
                out += [r for r in ROWS if r in self.rows and ROWS[r].export_of == name]
        return out

    def eval_path(self, row: str, task: str) -> Path:
        return self.dir / "eval" / row / f"{task}.json"

    def _data_done(self) -> bool:
        from sketcher_jax.data.episodes import DatasetError, read_info

        try:
            read_info(self.data)
        except DatasetError:
            return False
        return True

    def _data(self) -> bool:
        from mjx_envs.generate import write_generated
        from sketcher_jax.models import get_model_config

        spec = self.spec
        size = get_model_config(spec["variant"]).vision.image_size
        info, stats = write_generated(
            self.data,
            tuple(spec["tasks"]),
            spec["episodes"],
            seed=spec["seed"],
            image_size=size,
            chunk=min(self.chunk, spec["episodes"]),
            disturb=spec["disturb"],
            overwrite=self.data.exists(),
            progress=False,
        )
        for st in stats:
            say(f"  {st.summary()}")
        say(f"  {info['num_episodes']} episodes, {info['num_steps']} steps at {size} px -> {self.data}")
        return True

    def _trainer(self, run: Run) -> Callable[[], bool]:
        def go() -> bool:
            from train.main import train

            d = self.run_dir(run)
            with stop_training_at(self.budget.deadline(TRAIN_RESERVE_S)) as stop:
                last = train(self.config(run), d / "train", stop)
            if stop.is_set():
                ckpts = [int(p.name) for p in (d / "train" / "checkpoints").glob("*") if p.name.isdigit()]
                say(f"  {run.name}: stopped at a checkpoint, step {max(ckpts, default=0)} of {run.steps}")
                return False
            write_json(d / "train.json", {"steps": run.steps, "stage": run.stage, "last": last})
            return True

        return go

    def _exporter(self, run: Run) -> Callable[[], bool]:
        def go() -> bool:
            from train.export import export

            d = self.run_dir(run)
            ema = self.config(run).optimizer.ema_decay > 0
            path = export(d / "train", d / "export", ema=ema, overwrite=True)
            write_json(d / "export.json", {"path": str(path), "ema": ema})
            return True

        return go

    def policy(self, run: Run):
        """The run's exported policy; the last one stays loaded (rows that share an export reuse its
        compiled functions)."""
        from sketcher_jax.agent import Policy

        if self._policy is None or self._policy[0] != run.name:
            self._policy = None  # free the previous one first
            self._policy = (run.name, Policy.load(self.run_dir(run) / "export"))
        return self._policy[1]

    def env(self, task: str, size: int):
        """One env object per (task, size) and process: `mjx_envs.evaluate` caches its compiled
        functions on it, so every row evaluates with them."""
        import mjx_envs

        if (task, size) not in self._envs:
            self._envs[task, size] = mjx_envs.make(task, image_width=size, image_height=size)
        return self._envs[task, size]

    def _evaluator(self, name: str, task: str) -> Callable[[], bool]:
        def go() -> bool:
            from mjx_envs.evaluate import evaluate_agent, make_hitl
            from sketcher_jax.agent import AgentConfig

            t0 = time.monotonic()
            row, spec, run = ROWS[name], self.spec, self.runs[name]
            policy = self.policy(run)
            env = self.env(task, policy.image_size)
            hitl = make_hitl(row.hitl, policy.image_size)
            m = evaluate_agent(
                env,
                policy,
                spec["num_envs"],
                spec["eval_seed"],
                spec["max_steps"] or env.max_steps,
                config=AgentConfig(
                    ablate=row.ablate, ground_sketch=row.ground, replan_every=spec.get("replan_every")
                ),
                hitl=hitl,
                chunk=min(self.chunk, spec["num_envs"]),
                progress=False,
                video=self.dir / "video" / name if self.video_envs else None,
                video_envs=self.video_envs,
            )
            m.update(row=name, run=run.name, hitl_mode=row.hitl, phase_s=time.monotonic() - t0)
            write_json(self.eval_path(name, task), m)
            lo, hi = m["success_ci95"]
            say(
                f"  {name}/{task}: success {m['success_rate']:.3f} [{lo:.3f}, {hi:.3f}] over "
                f"{m['num_envs']}, failures {m['failures']}"
            )
            return True

        return go

    # -- driving --

    def execute(self) -> list[str]:
        """Runs the phases not done yet (within the budget); returns the names of those left."""
        phases = self.plan()
        for ph in phases:
            if ph.done():
                say(f"skip {ph.name} (done)")
                continue
            need = self.min_s(ph)
            if self.budget.left() < need:
                say(f"stop before {ph.name}: {self.budget.left():.0f} s left, it needs about {need:.0f} s")
                break
            say(f"start {ph.name}")
            t0 = time.monotonic()
            finished = ph.run()
            say(f"{'done' if finished else 'paused'} {ph.name} in {time.monotonic() - t0:.1f} s")
            if not finished:
                break
        return [ph.name for ph in phases if not ph.done()]


# -- the table --------------------------------------------------------------------------------------------


def table(workdir: Path, tasks: list[str]) -> dict:
    """{row: {task: cell}} of every finished evaluation in `workdir` (rows in `ROWS` order)."""
    out: dict = {}
    for row in ROWS:
        for task in tasks:
            m = read_json(workdir / "eval" / row / f"{task}.json")
            if m is None:
                continue
            out.setdefault(row, {})[task] = {
                "success_rate": m["success_rate"],
                "ci95": m["success_ci95"],
                "subtask_completion": m["subtask_completion_mean"],
                "n": m["num_envs"],
                "failures": m["failures"],
                "subtask_completion_per_subtask": m["subtask_completion"],
                "parse_failure_rate": m["parse_failure_rate"],
                "reasoning_calls_per_episode": m["reasoning_calls_per_episode"],
                "hitl_corrections": m["hitl_corrections"],
                "seed": m["seed"],
                "max_steps": m["max_steps"],
            }
    return out


def table_markdown(tab: dict, spec: dict, missing: str = "pending") -> str:
    """table.md: success [95 % CI] and subtask completion per row and task (`missing` where a cell has no
    result), then the failure causes."""
    from mjx_envs.evaluate import BOX_IOU_MIN, CAUSES, POINT_TOLERANCE

    tasks = spec["tasks"]
    lines = [
        f"# Ablation table: variant `{spec['variant']}`, {spec['steps']} stage-3 steps, "
        f"{spec['episodes']} training episodes per task"
        + (", curriculum stage 1 -> 2 -> 3" if spec["curriculum"] else ""),
        "",
        f"Success rate [95 % Wilson interval] (subtask completion) over {spec['num_envs']} held-out "
        f"episodes per task (evaluation seed {spec['eval_seed']}, the same for every row).",
        "",
        "| row | " + " | ".join(tasks) + " |",
        "|---|" + "---|" * len(tasks),
    ]
    for row, cells in tab.items():
        vals = []
        for t in tasks:
            c = cells.get(t)
            vals.append(
                missing
                if c is None
                else f"{100 * c['success_rate']:.1f} % [{100 * c['ci95'][0]:.1f}, {100 * c['ci95'][1]:.1f}] "
                f"({c['subtask_completion']:.2f})"
            )
        lines.append(f"| {row} | " + " | ".join(vals) + " |")
    lines += [
        "",
        f"Failure causes (first cause per failed episode; sketch off target = box IoU < {BOX_IOU_MIN} or a "
        f"point more than {100 * POINT_TOLERANCE:.0f} % of the image width away):",
        "",
        "| row | task | " + " | ".join(CAUSES) + " |",
        "|---|---|" + "---|" * len(CAUSES),
    ]
    for row, cells in tab.items():
        for t, c in cells.items():
            lines.append(f"| {row} | {t} | " + " | ".join(str(c["failures"][k]) for k in CAUSES) + " |")
    lines += ["", "Rows:", ""] + [f"- `{r}`: {ROWS[r].doc}" for r in tab]
    return "\n".join(lines) + "\n"


def draw_chart(tab: dict, spec: dict, path: Path, missing: str = "pending") -> None:
    """chart.png: one panel per task, a bar per row (success rate) with its 95 % Wilson interval; drawn
    with OpenCV (no plotting library needed)."""
    import cv2
    import numpy as np

    rows, tasks = list(ROWS if not tab else tab), spec["tasks"]
    font, aa = cv2.FONT_HERSHEY_SIMPLEX, cv2.LINE_AA
    label_w, plot_w, pitch, top, bottom, pad = 150, 300, 22, 56, 34, 16
    panel_w, panel_h = label_w + plot_w + 70, top + pitch * len(rows) + bottom
    cols = min(3, len(tasks))
    lines = math.ceil(len(tasks) / cols)
    title = "Success rate with 95% Wilson interval"
    detail = (
        f"variant {spec['variant']}, {spec['steps']} stage-3 steps, {spec['episodes']} training episodes and "
        f"{spec['num_envs']} held-out evaluation episodes per task"
    )
    header = 58
    width = max(cols * panel_w, cv2.getTextSize(detail, font, 0.45, 1)[0][0]) + 2 * pad
    img = np.full((header + lines * panel_h + pad, width, 3), 255, np.uint8)
    cv2.putText(img, title, (pad, 24), font, 0.6, (0, 0, 0), 1, aa)
    cv2.putText(img, detail, (pad, 46), font, 0.45, (60, 60, 60), 1, aa)
    palette = [
        (180, 119, 31),
        (14, 127, 255),
        (44, 160, 44),
        (40, 39, 214),
        (189, 103, 148),
        (75, 86, 140),
        (194, 119, 227),
        (127, 127, 127),
        (34, 189, 188),
        (207, 190, 23),
        (120, 60, 10),
        (60, 120, 200),
        (90, 90, 30),
    ]  # fmt: skip  (BGR, one per row)
    for j, task in enumerate(tasks):
        x0, y0 = pad + (j % cols) * panel_w, header + (j // cols) * panel_h
        px = x0 + label_w
        cv2.putText(img, task, (x0, y0 + 24), font, 0.55, (0, 0, 0), 1, aa)
        y_axis = y0 + top + pitch * len(rows)
        for tick in (0, 25, 50, 75, 100):
            x = px + plot_w * tick // 100
            cv2.line(img, (x, y0 + top - 8), (x, y_axis), (225, 225, 225), 1)
            cv2.putText(img, f"{tick}%", (x - 12, y_axis + 16), font, 0.38, (90, 90, 90), 1, aa)
        for i, row in enumerate(rows):
            y = y0 + top + pitch * i
            cv2.putText(img, row, (x0, y + 11), font, 0.42, (0, 0, 0), 1, aa)
            cell = tab.get(row, {}).get(task)
            if cell is None:
                cv2.putText(img, missing, (px + 4, y + 11), font, 0.38, (150, 150, 150), 1, aa)
                continue
            color = palette[list(ROWS).index(row) % len(palette)]
            x1 = px + round(plot_w * cell["success_rate"])
            cv2.rectangle(img, (px, y), (max(px + 1, x1), y + 14), color, -1)
            lo, hi = (px + round(plot_w * v) for v in cell["ci95"])
            cv2.line(img, (lo, y + 7), (hi, y + 7), (0, 0, 0), 1, aa)
            for x in (lo, hi):
                cv2.line(img, (x, y + 2), (x, y + 12), (0, 0, 0), 1, aa)
            text = f"{100 * cell['success_rate']:.0f}%"
            cv2.putText(img, text, (max(hi, x1) + 5, y + 11), font, 0.38, (0, 0, 0), 1, aa)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.stem}.tmp-{uuid.uuid4().hex[:8]}.png"
    if not cv2.imwrite(str(tmp), img):
        raise OSError(f"could not write {tmp}")
    os.replace(tmp, path)


def write_table(workdir: Path, spec: dict, missing: str = "pending") -> dict:
    """table.json, table.md and chart.png of the finished evaluations in `workdir`; returns the table."""
    tab = table(workdir, spec["tasks"])
    write_json(workdir / "table.json", tab)
    md = table_markdown(tab, spec, missing)
    tmp = workdir / f".table.md.tmp-{uuid.uuid4().hex[:8]}"
    tmp.write_text(md)
    os.replace(tmp, workdir / "table.md")
    draw_chart(tab, spec, workdir / "chart.png", missing)
    return tab


# -- CLI ----------------------------------------------------------------------------------------------------

SPEC_FILE = "experiment.json"


def _parser() -> argparse.ArgumentParser:
    from configs.base import VARIANTS

    rows = "\n".join(f"  {name:18s} {row.doc}" for name, row in ROWS.items())
    p = cli.ArgumentParser(
        prog="python -m train.experiment",
        description=__doc__.split("\n\n")[0],
        epilog=f"rows:\n{rows}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--workdir", required=True, help="experiment directory (created; resumed when it exists)")
    p.add_argument("--variant", default="small", help=f"model variant, one of {', '.join(VARIANTS)}")
    p.add_argument("--rows", default=None, help="comma-separated rows (default: all; see below)")
    p.add_argument(
        "--tasks", nargs="+", default=None, help="tasks to train and evaluate (default: the config's)"
    )
    p.add_argument(
        "--episodes", type=int, default=None, help="training episodes per task (default: the config's)"
    )
    p.add_argument("--steps", type=int, default=None, help="stage-3 training steps (default: the config's)")
    p.add_argument("--num-envs", type=int, default=128, help="evaluation episodes per task and row")
    p.add_argument("--max-steps", type=int, default=None, help="episode limit (default: each task's)")
    p.add_argument(
        "--replan-every", type=int, default=None, help="actions executed per chunk (default: the whole chunk)"
    )
    p.add_argument("--seed", type=int, default=0, help="training seed (data and model)")
    p.add_argument("--eval-seed", type=int, default=0, help="evaluation seed (held-out layouts, every row)")
    p.add_argument("--disturb", type=float, default=0.0, help="training data: disturbance probability")
    p.add_argument(
        "--curriculum", action="store_true", help="train stage 1 -> 2 -> 3 (adds no_stage1, no_stage2)"
    )
    p.add_argument(
        "--stage1-fraction", type=float, default=0.25, help="stage-1 steps as a fraction of --steps"
    )
    p.add_argument(
        "--stage2-fraction", type=float, default=0.25, help="stage-2 steps as a fraction of --steps"
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="stage-3 config override (repeatable)"
    )
    p.add_argument("--time-budget", type=float, default=None, help="seconds: stop cleanly before this")
    p.add_argument(
        "--chunk", type=int, default=None, help="envs per compiled batch (default: 32 on CPU, else 128)"
    )
    p.add_argument("--video-envs", type=int, default=1, help="MP4s per row and task (0: none)")
    return p


def _spec(a, cfg) -> dict:
    """What every phase's result depends on: a workdir is only resumed with the same spec."""
    return {
        "variant": a.variant,
        "tasks": list(a.tasks or cfg.data.tasks),
        "episodes": cfg.data.episodes_per_task if a.episodes is None else a.episodes,
        "steps": cfg.num_train_steps if a.steps is None else a.steps,
        "num_envs": a.num_envs,
        "max_steps": a.max_steps,
        "replan_every": a.replan_every,
        "seed": a.seed,
        "eval_seed": a.eval_seed,
        "disturb": a.disturb,
        "curriculum": a.curriculum,
        "stage_fractions": {"1": a.stage1_fraction, "2": a.stage2_fraction},
        "set": parse_set(a.set),
    }


def _check(a, spec: dict) -> list[str]:
    """Validates the command line; returns the selected rows."""
    import mjx_envs

    if any(key in ("model.variant", "variant", "data.path", "data.tasks") for key, _ in spec["set"]):
        raise UsageError("--set may not change the variant, data path or tasks: use --variant / --tasks")
    unknown = sorted(set(spec["tasks"]) - set(mjx_envs.TASKS))
    if unknown:
        raise UsageError(f"unknown tasks {unknown}; tasks: {', '.join(sorted(mjx_envs.TASKS))}")
    for name, v, lo in (
        ("--episodes", spec["episodes"], 1),
        ("--steps", spec["steps"], 1),
        ("--num-envs", a.num_envs, 1),
    ):
        if v < lo:
            raise UsageError(f"{name} must be >= {lo}, got {v}")
    if a.max_steps is not None and a.max_steps < 1:
        raise UsageError(f"--max-steps must be >= 1, got {a.max_steps}")
    if a.replan_every is not None and a.replan_every < 1:
        raise UsageError(f"--replan-every must be >= 1, got {a.replan_every}")
    if a.chunk is not None and a.chunk < 1 or a.video_envs < 0:
        raise UsageError(f"--chunk must be >= 1 and --video-envs >= 0, got {a.chunk}, {a.video_envs}")
    if not 0.0 <= a.disturb <= 1.0:
        raise UsageError(f"--disturb must be a probability in [0, 1], got {a.disturb}")
    if not (0.0 < a.stage1_fraction and 0.0 < a.stage2_fraction):
        raise UsageError("--stage1-fraction and --stage2-fraction must be > 0")
    if a.time_budget is not None and a.time_budget <= 0:
        raise UsageError(f"--time-budget must be > 0 seconds, got {a.time_budget}")
    available = [r for r, row in ROWS.items() if a.curriculum or not row.curriculum_only]
    if a.rows is None:
        return available
    rows = [r.strip() for r in a.rows.split(",") if r.strip()]
    bad = [r for r in rows if r not in ROWS]
    if bad:
        raise UsageError(f"unknown rows {bad}; rows: {', '.join(ROWS)}")
    need = [r for r in rows if r not in available]
    if need:
        raise UsageError(f"rows {need} compare training curricula: add --curriculum")
    if not rows:
        raise UsageError("--rows selects no row")
    return list(dict.fromkeys(rows))


def _resume_spec(workdir: Path, spec: dict) -> None:
    """Writes the spec into a new workdir, or checks that an existing one was made with the same."""
    old = read_json(workdir / SPEC_FILE)
    if old is None:
        write_json(workdir / SPEC_FILE, spec)
        return
    diff = sorted(k for k in set(old) | set(spec) if old.get(k) != json.loads(json.dumps(spec.get(k))))
    if diff:
        detail = ", ".join(f"{k}: {old.get(k)!r} there, {spec.get(k)!r} now" for k in diff)
        raise UsageError(
            f"{workdir} holds an experiment with other settings ({detail}); use another --workdir"
        )


def main(argv=None) -> int:
    p = _parser()
    a = p.parse_args(argv)
    workdir = Path(a.workdir).expanduser().absolute()
    try:
        from configs import stage3
        from configs.base import VARIANTS

        if a.variant not in VARIANTS:
            raise UsageError(f"unknown variant {a.variant!r}; variants: {', '.join(VARIANTS)}")
        spec = _spec(a, stage3.get_config(a.variant))
        rows = _check(a, spec)
        import jax

        chunk = a.chunk or (32 if jax.default_backend() == "cpu" else 128)
        exp = Experiment(workdir, spec, rows, Budget(a.time_budget), chunk=chunk, video_envs=a.video_envs)
        _resume_spec(workdir, spec)
    except UsageError as e:
        return cli.fail(p.prog, e)
    cli.setup(a.verbosity, a.compile_cache)
    say(f"{workdir}: rows {', '.join(rows)}; tasks {', '.join(spec['tasks'])}")
    left = exp.execute()
    tab = write_table(workdir, spec)
    print(table_markdown(tab, spec), flush=True)
    say(f"table: {workdir / 'table.md'}, {workdir / 'chart.png'}")
    if left:
        say(f"{len(left)} phases left (run the same command again): {', '.join(left)}")
        return EXIT_LEFT
    say("all phases done")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
