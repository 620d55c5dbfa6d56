"""Batched closed-loop evaluation in MJX: the scripted expert or a trained Action-Sketcher.

    python -m mjx_envs.evaluate --task stack_blocks --policy expert --num-envs 64 --seed 0 --out metrics.json
    python -m mjx_envs.evaluate --task stack_blocks --policy runs/x/export --num-envs 32 --out metrics.json \
        [--hitl oracle|oracle_target|gt] [--ablate no_sketch|task_level] [--video DIR] [--replan-every N]
        [--reference-box] [--ground-sketch] [--quantize int8]

N envs run in chunks of `--chunk` under jit + vmap (Python loop over control steps, progress bar).
With a checkpoint, `sketcher_jax.agent.SketchAgent` drives them (See-Think-Sketch-Act: batched gate,
reasoning decode and action sampling; envs in different modes share every call). metrics.json holds
success_rate with its 95 % Wilson interval, per-subtask completion, physics failure rate, episode
lengths (first success step); for the agent also reasoning calls per episode, parse failures,
fallbacks, mode switches, HITL corrections, the time split (prefill / reasoning / action / physics /
rendering / host) and `success_per_second` (success rate / wall seconds of an episode, the paper's
SR-per-time view). `--video DIR` writes MP4s of the first `--video-envs` envs with the current
sketch and subtask overlaid. `evaluate_agent` is also what training calls for in-training evaluation.
`--reference-box` (`EnvConfig.reference_box`) gives block tasks' ground-truth sketches the second box
(the object the goal is placed against), as `mjx_envs.generate --reference-box` does: pass it when the
policy was trained on such data, so that the ground-truth sketches `--hitl gt` / `oracle` hand the policy
are like the ones it was trained on.

Held-out layouts: evaluation env keys come from their own stream (`eval_keys`: the seed folded with
`EVAL_STREAM`, then split), while training episodes use `generate._episode_keys` (the seed folded with
the task's crc32, then the episode index), so an evaluation never replays a training layout, whatever
the two seeds (tests/mjx_envs/test_protocol.py checks keys and reset layouts).

Failure attribution (agent only): every failed episode gets the first cause, in time, among
`CAUSES` (see `attribute_failure`): the agent's counters and memory are read after each control step
and compared with the ground truth of that step; metrics hold `failure_causes` (per episode, None for
a success) and `failures` ({cause: count}).

Grasp funnel (expert and agent): `grasp_funnel` holds the share of episodes that ever got each stage
of grasping their current subtask's object, in order (each stage implies the ones before): `reach`
(tool centre point within `REACH_M` of the object in x, y), `descend` (and below the object centre +
`DESCEND_M`), `close` (and the fingers closed by more than `CLOSE_M`), `lift` (the object's centre
`LIFT_M` above its resting height, the expert's own test, while closed over it). It says where a
failing policy stops.

Placement (expert and agent): `placement` says how precisely the first lifted object was put down, for
a failing policy that grasps: when the fingers first open again after the lift, the object's distance
from its subtask's goal in x, y (`xy_mm`) and in height (`dz_mm`; a block that missed the one below
falls by its height), medians and 90th percentiles over the episodes that released one (`n`). A stack
holds within 0.7 block half-sizes (about 14 mm; `tasks.base.on_top`).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import math
import sys
import time
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import mjx_envs
from mjx_envs import expert, scene, sketch_gt
from mjx_envs.env import ACTION_DIM, batched_step, batched_views
from mjx_envs.video import VideoWriter, frame
from sketcher_jax import cli
from sketcher_jax.sketch import Sketch, SketchError, box_iou

log = logging.getLogger(__name__)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


# -- jitted batched pieces (built once per env object) ------------------------------------------------


@functools.cache
def batched_expert_fns(env):
    """(reset f(rngs[B]) -> (State, ExpertState), step f(State, ExpertState) -> same), batched: the reset
    and the expert's action are jitted per task, the env step is `batched_step` (its physics compiled
    once per scene, whatever the task)."""

    def reset_one(rng):
        s = env.reset(rng)
        return s, expert.init(env, s)

    act, env_step = jax.jit(jax.vmap(functools.partial(expert.act, env))), batched_step(env)

    def step(s, es):
        action, es = act(s, es)
        return env_step(s, action), es

    return jax.jit(jax.vmap(reset_one)), step


@functools.cache
def batched_env_fns(env):
    """(reset, observe, step), jitted over a batch: observe(State) -> (ego u8[B,H,W,3], wrist, GT
    sketch arrays); step(State, f32[B, 5]) -> State. Images at the env's image size. The rendering
    (`batched_views`) and the physics (`batched_step`) are compiled once per scene, whatever the task."""
    views, gt = batched_views(env), jax.jit(jax.vmap(functools.partial(sketch_gt.gt_arrays, env)))

    def observe(s):
        images = views(s.data)
        return images[scene.EGO_CAMERA]["rgb"], images[scene.WRIST_CAMERA]["rgb"], gt(s)

    return jax.jit(jax.vmap(env.reset)), observe, batched_step(env)


REACH_M, DESCEND_M, CLOSE_M, LIFT_M = 0.015, 0.02, 0.005, 0.03  # grasp funnel thresholds (m)
FUNNEL = ("reach", "descend", "close", "lift")


def grasp_stages(env, s) -> jax.Array:
    """bool[4]: the grasp stages (`FUNNEL`) one env is in now, for the object of its current subtask."""
    d = s.data
    obj, _, _ = env.task.goal(env, d, s.info["task"], env.current_subtask(s.info))
    p, ee = env.obj_pos(d)[obj], env.ee_pos(d)
    reach = jnp.linalg.norm(ee[:2] - p[:2]) < REACH_M
    descend = reach & (ee[2] < p[2] + DESCEND_M)
    close = descend & (env.finger_opening(d) < scene.FINGER_OPEN - CLOSE_M)
    lift = close & (p[2] > jnp.asarray(env.obj_half)[obj] + LIFT_M)  # raised in the closed gripper
    return jnp.stack([reach, descend, close, lift])


@functools.cache
def funnel_fn(env):
    """jitted f(seen bool[B, 4], State[B]) -> seen | `grasp_stages` of each env (module docstring). It
    stays on the device: the loops read it once per chunk, so it adds no host sync to a control step."""
    return jax.jit(lambda seen, s: seen | jax.vmap(lambda one: grasp_stages(env, one))(s))


def placement_init(batch: int) -> dict[str, jax.Array]:
    """The `placement_fn` carry of `batch` envs: nothing lifted, nothing placed."""
    return {
        "k": jnp.full((batch,), -1, jnp.int32),  # the subtask whose object was first lifted
        "done": jnp.zeros((batch,), bool),
        "xy": jnp.full((batch,), jnp.nan, jnp.float32),
        "dz": jnp.full((batch,), jnp.nan, jnp.float32),
    }


@functools.cache
def placement_fn(env):
    """jitted f(carry, State[B]) -> carry: the first release after a lift, measured against the goal of
    the subtask the object was lifted for (module docstring, "Placement"); on the device like
    `funnel_fn`."""

    def one(c, s):
        d, tvars = s.data, s.info["task"]
        held = env.finger_opening(d) < scene.FINGER_OPEN - CLOSE_M
        k = jnp.where((c["k"] < 0) & grasp_stages(env, s)[3], env.current_subtask(s.info), c["k"])
        obj_k, goal, _ = env.task.goal(env, d, tvars, jnp.maximum(k, 0))
        err = env.obj_pos(d)[obj_k] - goal
        now = (k >= 0) & ~c["done"] & ~held
        return {
            "k": k,
            "done": c["done"] | now,
            "xy": jnp.where(now, jnp.linalg.norm(err[:2]), c["xy"]),
            "dz": jnp.where(now, err[2], c["dz"]),
        }

    return jax.jit(jax.vmap(one))


def placement_summary(placed: np.ndarray, xy: np.ndarray, dz: np.ndarray) -> dict[str, Any]:
    """The `placement` metrics of episodes (placed bool[N], xy / dz f[N] in metres)."""
    mm = {"xy_mm": 1000 * xy[placed], "dz_mm": 1000 * dz[placed]}
    out: dict[str, Any] = {"n": int(placed.sum())}
    for name, v in mm.items():
        out[f"{name}_median"] = float(np.median(v)) if v.size else None
        out[f"{name}_p90"] = float(np.percentile(np.abs(v), 90)) if v.size else None
    return out


# Folded into the seed before evaluation keys are split off: a key stream of its own, disjoint from the
# training episodes' (`generate._episode_keys` folds in the task name's crc32 instead).
EVAL_STREAM = zlib.crc32(b"mjx_envs.evaluate:held-out") & 0x7FFFFFFF


def eval_keys(seed: int, num_envs: int) -> jax.Array:
    """u32[num_envs, 2] env keys of evaluation episodes 0 .. num_envs - 1 (the same for every task and
    policy, so all rows of a comparison see the same layouts; held out from training, see above)."""
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_STREAM), num_envs)


def _chunks(seed: int, num_envs: int, chunk: int) -> tuple[jax.Array, int]:
    """Env keys padded to whole chunks (the last chunk repeats the last key) and the chunk size."""
    rngs = eval_keys(seed, num_envs)
    chunk = max(1, min(chunk, num_envs))
    n = -(-num_envs // chunk) * chunk
    return jnp.concatenate([rngs, jnp.repeat(rngs[-1:], n - num_envs, axis=0)]), chunk


def _final(env, state, funnel: jax.Array, placed: dict) -> dict[str, np.ndarray]:
    return {
        "funnel": np.asarray(funnel),
        "placed": np.asarray(placed["done"]),
        "place_xy": np.asarray(placed["xy"]),
        "place_dz": np.asarray(placed["dz"]),
        "success": np.asarray(state.metrics["success"]) > 0,
        "failed": np.asarray(state.info["failed"]),
        "sub": np.asarray(state.info["subtask_done"], np.float64),
        "active": np.asarray(jax.vmap(env.task.active_subtasks)(state.info["task"]), bool),
        "len": np.asarray(state.info["success_step"]),
        "disturbed": np.asarray(state.info["disturbed"]),
    }


def _gt_sketch(env, gt: dict, b: int):
    try:
        return sketch_gt.to_sketch(env, {k: v[b] for k, v in gt.items()})
    except SketchError:
        return None  # the target is not visible / projects outside the image


def summarize(env, finals: list[dict], num_envs: int, **extra) -> dict:
    """The metrics dict shared by every policy: success with CI, subtasks, failures, lengths."""
    cat = {k: np.concatenate([f[k] for f in finals])[:num_envs] for k in finals[0]}
    success, failed, sub, lengths = cat["success"], cat["failed"], cat["sub"], cat["len"]
    active = cat["active"]  # episodes may use fewer subtasks (tidy_table): unused ones do not count
    used = active.sum(axis=0)
    per_subtask = [
        float((sub[:, j] * active[:, j]).sum() / used[j]) if used[j] else None for j in range(len(used))
    ]
    k, solved = int(success.sum()), int((lengths >= 0).sum())
    lo, hi = wilson_interval(k, num_envs)
    ok_len = lengths[success & (lengths > 0)]
    return {
        "task": env.task.name,
        "num_envs": num_envs,
        "success_rate": k / num_envs,
        "success_ci95": [lo, hi],
        "num_success": k,
        # the check passed at some step (the episode would have ended there, as RoboTwin and LIBERO stop
        # at success), even if later actions undid it: success_rate counts only what holds at the end
        "solved_rate": solved / num_envs,
        "solved_ci95": list(wilson_interval(solved, num_envs)),
        "physics_failure_rate": float(failed.mean()),  # episodes whose physics blew up
        "subtask_completion": per_subtask,
        "subtask_completion_mean": float((sub * active).sum() / max(active.sum(), 1)),
        "grasp_funnel": {name: float(cat["funnel"][:, i].mean()) for i, name in enumerate(FUNNEL)},
        "placement": placement_summary(cat["placed"], cat["place_xy"], cat["place_dz"]),
        "disturbed_rate": float(cat["disturbed"].mean()),
        "episode_length_mean": float(ok_len.mean()) if ok_len.size else None,
        "episode_length_median": float(np.median(ok_len)) if ok_len.size else None,
        "episode_lengths": [int(x) if s else None for x, s in zip(lengths, success)],
        "control_hz": 1.0 / env.dt,
        "env_config": dataclasses.asdict(env.config),  # what was evaluated: disturbances, reference box, ...
        "backend": jax.default_backend(),
        **extra,
    }


# -- the scripted expert --------------------------------------------------------------------------------


def evaluate_expert(
    env,
    num_envs: int,
    seed: int,
    max_steps: int,
    progress: bool = True,
    chunk: int = 32,
    *,
    video: str | Path | None = None,
    video_envs: int = 4,
) -> dict:
    """Roll out the expert on `num_envs` seeds derived from `seed`; returns the metrics dict.

    Envs run in chunks of `chunk` through one compiled batched step (the last chunk is padded).
    On CPU, keep chunks small: with jax 0.10.2 we saw a batch of 64 envs hang in XLA's CPU runtime.
    With `video`, the first chunk is also rendered and its first `video_envs` envs are written as MP4s
    with the ground-truth sketch of the current subtask.
    """
    reset, step = batched_expert_fns(env)
    rngs, chunk = _chunks(seed, num_envs, chunk)
    nchunks = len(rngs) // chunk
    writer = VideoWriter(video, env.task.name, min(video_envs, chunk), 1.0 / env.dt) if video else None
    bar = None
    log.info("%s: compiling the expert's batched step (%d envs per chunk)", env.task.name, chunk)
    finals, compile_s, run_s = [], 0.0, 0.0
    for c in range(nchunks):
        t0 = time.time()
        state, es = reset(rngs[c * chunk : (c + 1) * chunk])
        funnel, placed = jnp.zeros((chunk, len(FUNNEL)), bool), placement_init(chunk)
        for t in range(max_steps):
            if writer is not None and c == 0:
                _, observe, _ = batched_env_fns(env)
                ego, _, gt = jax.device_get(observe(state))
                _record(env, writer, state, ego, gt, None, "expert")
            state, es = step(state, es)
            funnel, placed = funnel_fn(env)(funnel, state), placement_fn(env)(placed, state)
            if t == 0:
                jax.block_until_ready(state)
                if c == 0:
                    compile_s = time.time() - t0
                    bar = cli.progress_bar(nchunks * max_steps, env.task.name, "step", progress)
                t1 = time.time()
            if bar is not None:
                bar.update(1)
        jax.block_until_ready(state)
        run_s += time.time() - t1
        finals.append(_final(env, state, funnel, placed))
    if bar is not None:
        bar.close()
    if writer is not None:
        writer.close()
    return summarize(
        env,
        finals,
        num_envs,
        policy="expert",
        seed=seed,
        max_steps=max_steps,
        compile_s=compile_s,
        run_s=run_s,
        chunk=chunk,
        physics_steps_per_s=nchunks * chunk * (max_steps - 1) * env.config.n_substeps / max(run_s, 1e-9),
    )


def _record(env, writer: VideoWriter, state, ego, gt, agent, status: str) -> None:
    """Adds one frame per recorded env from `state`'s rendered ego view and GT arrays: the agent's
    sketch and subtask, or (no agent) the ground truth's."""
    sub = np.asarray(state.info["subtask"])
    tvars = jax.device_get(state.info["task"])
    for i in writer.frames:
        if agent is not None:
            m = agent.memory[i]
            idle = "(no subtask yet)" if agent.policy.ablation.reasoning else f"(action only) {m.instruction}"
            sketch, caption, mode = m.sketch, m.subtask or idle, f"{status} | {m.mode}"
        else:
            k = min(int(sub[i]), env.task.num_subtasks - 1)
            sketch = _gt_sketch(env, gt, i)
            caption, mode = env.subtask_text({key: v[i] for key, v in tvars.items()}, k), status
        writer.add(i, frame(ego[i], sketch, caption, mode))


# -- failure attribution -----------------------------------------------------------------------------------

# Causes of a failed episode, in the order that breaks ties between causes found at the same step.
CAUSES = ("parse_failure", "wrong_subtask", "sketch_off_target", "gate_stuck", "action")
BOX_IOU_MIN = 0.5  # a sketch's first box is on target with IoU >= this against the ground-truth box
POINT_TOLERANCE = 0.08  # grasp point, goal star and arrow ends: on target within this share of the width


@dataclasses.dataclass(frozen=True)
class StepRecord:
    """What attribution reads of one env at one control step, after the agent's decisions.

    Attributes:
      subtask: the env's ground-truth subtask index at the step (`state.info['subtask']`).
      reasoned: the agent made a reasoning call (parsed or not).
      fell_back: a reasoning call had every attempt fail to parse / validate (the agent kept its
        previous sketch and subtask).
      acted: the gate chose <BOA> on its own (an action forced after too many reasonings does not count).
      subtask_ok: after an accepted reasoning: the agent's subtask text is the ground truth's.
      sketch_ok: after an accepted reasoning: `sketch_on_target` (None: no usable ground truth).
    """

    subtask: int
    reasoned: bool = False
    fell_back: bool = False
    acted: bool = False
    subtask_ok: bool | None = None
    sketch_ok: bool | None = None


def attribute_failure(steps: Sequence[StepRecord], *, reasoning: bool = True) -> str:
    """The first cause (one of `CAUSES`) of a failed episode from its per-step records.

    Each cause is found at a step: parse_failure where a reasoning fell back, wrong_subtask /
    sketch_off_target where an accepted reasoning's subtask text / sketch misses the ground truth,
    gate_stuck where a subtask started (step 0 or the GT index went up) and the agent never made a
    reasoning call from there to the end, or at step 0 when the gate never chose to act. The earliest
    wins (ties in `CAUSES` order); none found: "action" (the episode failed in acting on a good plan).
    `reasoning=False` (a policy trained without reasoning) does not expect reasoning calls.
    """
    found = []
    last_call = max((t for t, s in enumerate(steps) if s.reasoned), default=-1)
    for t, s in enumerate(steps):
        if s.fell_back:
            found.append((t, "parse_failure"))
        if s.subtask_ok is False:
            found.append((t, "wrong_subtask"))
        if s.sketch_ok is False:
            found.append((t, "sketch_off_target"))
        starts = t == 0 or s.subtask > steps[t - 1].subtask
        if reasoning and starts and last_call < t:
            found.append((t, "gate_stuck"))
    if steps and not any(s.acted for s in steps):
        found.append((0, "gate_stuck"))
    if not found:
        return "action"
    return min(found, key=lambda f: (f[0], CAUSES.index(f[1])))[1]


def sketch_on_target(sketch: Sketch | None, gt: Sketch | None, width: int) -> bool | None:
    """Whether `sketch` marks the ground truth's target and goal: its first box has IoU >= `BOX_IOU_MIN`
    with the GT box, its first point / star / arrow ends lie within `POINT_TOLERANCE * width` px of the
    GT grasp point / goal star / arrow ends. Kinds the sketch lacks are not judged (ablation rows drop
    some); a sketch with none of them is off target. None without a ground truth to compare with."""
    if gt is None or not gt.boxes:
        return None
    if sketch is None:
        return False
    tol = POINT_TOLERANCE * width
    near = lambda a, b: math.dist(a, b) <= tol  # noqa: E731
    checks = []
    if sketch.boxes:
        checks.append(box_iou(sketch.boxes[0], gt.boxes[0]) >= BOX_IOU_MIN)
    if sketch.points and gt.points:
        checks.append(near(sketch.points[0], gt.points[0]))
    if sketch.star_points and gt.star_points:
        checks.append(near(sketch.star_points[0], gt.star_points[0]))
    if sketch.arrows and gt.arrows:
        (a, g) = sketch.arrows[0], gt.arrows[0]
        checks.append(near(a[:2], g[:2]) and near(a[2:], g[2:]))
    return bool(checks) and all(checks)


def same_subtask(text: str | None, gt: str) -> bool:
    """Subtask texts match up to case, spacing and a final full stop."""
    norm = lambda t: " ".join(t.lower().split()).rstrip(".")  # noqa: E731
    return text is not None and norm(text) == norm(gt)


def failure_breakdown(causes: Sequence[str | None]) -> dict[str, int]:
    """{cause: number of failed episodes} over `CAUSES` (zeros included); None (a success) is skipped."""
    return {c: sum(x == c for x in causes) for c in CAUSES}


class _EpisodeLog:
    """The `StepRecord`s of one chunk's envs: the agent's counters are read before and after every
    `act` call, its memory after, and compared with that step's ground truth."""

    WATCHED = ("decisions", "reasoning_calls", "fallbacks", "forced_actions")

    def __init__(self, env, tvars: dict, chunk: int):
        self.env = env
        self.tvars = [{k: v[b] for k, v in tvars.items()} for b in range(chunk)]
        self.records: list[list[StepRecord]] = [[] for _ in range(chunk)]
        self._texts: dict[tuple[int, int], str] = {}
        self._before: dict[str, np.ndarray] = {}

    def gt_subtask(self, b: int, k: int) -> str:
        """Env b's ground-truth text of subtask k (memoised: asked for at every step)."""
        if (b, k) not in self._texts:
            self._texts[b, k] = self.env.subtask_text(self.tvars[b], k)
        return self._texts[b, k]

    def before(self, agent) -> None:
        self._before = {k: agent.counts[k].copy() for k in self.WATCHED}

    def after(self, agent, gt: dict, running: np.ndarray) -> None:
        """Appends a record for every env still `running` (bool[chunk]) at this step."""
        d = {k: agent.counts[k] - self._before[k] for k in self.WATCHED}
        width = self.env.config.image_width
        for b in np.flatnonzero(running):
            k, m = int(gt["subtask"][b]), agent.memory[b]
            judged = d["reasoning_calls"][b] > d["fallbacks"][b]  # a reasoning was accepted
            gt_sketch = _gt_sketch(self.env, gt, b) if judged else None
            self.records[b].append(
                StepRecord(
                    subtask=k,
                    reasoned=bool(d["reasoning_calls"][b]),
                    fell_back=bool(d["fallbacks"][b]),
                    acted=bool(d["decisions"][b] - d["reasoning_calls"][b] - d["forced_actions"][b] > 0),
                    subtask_ok=same_subtask(m.subtask, self.gt_subtask(b, k)) if judged else None,
                    sketch_ok=sketch_on_target(m.sketch, gt_sketch, width) if judged else None,
                )
            )


class GroundTruthSketcher:
    """`on_sketch` callback of the ground-truth upper bound: every reasoning's sketch and subtask text
    become the ground truth of the env's current subtask (observation['gt_sketch'] and ['gt_subtask'],
    which `evaluate_agent` passes with any `hitl`), also where the model's reasoning did not parse;
    without a usable GT sketch the proposal's stays."""

    def __call__(
        self, env_index: int, observation: Mapping[str, Any], proposed: Sketch | None
    ) -> tuple[Sketch | None, str]:
        for key in ("gt_sketch", "gt_subtask"):
            if key not in observation:
                raise KeyError(f"env {env_index}: the ground-truth sketcher needs observation[{key!r}]")
        return observation["gt_sketch"], observation["gt_subtask"]


HITL_MODES = ("oracle", "oracle_target", "gt")


def make_hitl(mode: str | None, width: int, tau: float = 0.5):
    """The `on_sketch` callback of a HITL mode (None: none): "oracle" corrects a sketch whose target box
    has IoU < `tau`, "oracle_target" one that `sketch_on_target` (at `width` px) calls off target, "gt"
    takes sketch and subtask from the ground truth."""
    from sketcher_jax.agent import OracleCorrector

    if mode is None:
        return None
    if mode == "oracle":
        return OracleCorrector(tau)
    if mode == "oracle_target":
        return OracleCorrector(on_target=lambda sketch, gt: bool(sketch_on_target(sketch, gt, width)))
    if mode == "gt":
        return GroundTruthSketcher()
    raise ValueError(f"hitl must be one of {HITL_MODES} or None, got {mode!r}")


# -- the Action-Sketcher agent ----------------------------------------------------------------------------


def evaluate_agent(
    env,
    policy,
    num_envs: int,
    seed: int,
    max_steps: int,
    *,
    config=None,
    hitl=None,
    chunk: int = 32,
    progress: bool = True,
    video: str | Path | None = None,
    video_envs: int = 4,
) -> dict:
    """Closed-loop evaluation of a `sketcher_jax.agent.Policy` (see the module docstring).

    `env` must render at the policy's image size (`mjx_envs.make(task, image_width=S, image_height=S)`);
    `hitl` is an `on_sketch` callback (e.g. `OracleCorrector()`, `GroundTruthSketcher()`); it receives
    the ground truth of the env's current subtask as observation['gt_sketch'] (None where the target is
    not visible) and observation['gt_subtask'] (its text). Episodes stop early once every env of a chunk
    succeeded or failed. Every failed episode gets a cause (`attribute_failure`; a policy trained without
    reasoning, `policy.ablation.reasoning` False, is not expected to reason). Interrupted (Ctrl-C, or
    SIGINT from `timeout`) after its first chunk, it reports the chunks that finished: `interrupted` True
    and `num_envs` below `num_envs_requested`.
    """
    from sketcher_jax.agent import COUNTERS, TIMERS, AgentConfig, SketchAgent

    config = config or AgentConfig()
    S = policy.image_size
    if (env.config.image_width, env.config.image_height) != (S, S):
        raise ValueError(
            f"the env renders {env.config.image_width}x{env.config.image_height} images, the policy {S}x{S}: "
            f"use mjx_envs.make(task, image_width={S}, image_height={S})"
        )
    reset, observe, step = batched_env_fns(env)
    rngs, chunk = _chunks(seed, num_envs, chunk)
    nchunks = len(rngs) // chunk
    agent = SketchAgent(policy, config, action_dim=ACTION_DIM, on_sketch=hitl)
    writer = VideoWriter(video, env.task.name, min(video_envs, chunk), 1.0 / env.dt) if video else None
    bar = None
    log.info(
        "%s: compiling the agent's reasoning, acting and the env step (%d envs per chunk)",
        env.task.name,
        chunk,
    )
    finals, counts, steps_run, causes = [], {k: [] for k in COUNTERS}, [], []
    timers = dict.fromkeys((*TIMERS, "render_s", "physics_s"), 0.0)
    compile_s, wall_s = 0.0, 0.0
    key = jax.random.PRNGKey(seed + 1)
    interrupted = False  # Ctrl-C or a timeout (SIGINT): report the chunks that finished
    for c in range(nchunks):
        try:
            t_chunk = time.perf_counter()
            state = reset(rngs[c * chunk : (c + 1) * chunk])
            tvars = jax.device_get(state.info["task"])
            first = c * chunk
            instructions = [
                env.instruction({k: v[b] for k, v in tvars.items()}, seed=seed * 100_003 + first + b)
                for b in range(chunk)
            ]
            key, sub = jax.random.split(key)
            agent.reset(instructions, sub)
            episodes = _EpisodeLog(env, tvars, chunk)
            funnel, placed = jnp.zeros((chunk, len(FUNNEL)), bool), placement_init(chunk)
            local = {"render_s": 0.0, "physics_s": 0.0}
            ran = max_steps
            for t in range(max_steps):
                t0 = time.perf_counter()
                ego, wrist, gt = jax.device_get(observe(state))
                proprio = np.asarray(state.obs["state"])
                t1 = time.perf_counter()
                local["render_s"] += t1 - t0
                finished = (np.asarray(state.info["success_step"]) >= 0) | np.asarray(state.info["failed"])
                if finished.all():
                    ran = t
                    break
                extras = None
                if hitl is not None:
                    extras = [
                        {
                            "gt_sketch": _gt_sketch(env, gt, b),
                            "gt_subtask": episodes.gt_subtask(b, int(gt["subtask"][b])),
                        }
                        for b in range(chunk)
                    ]
                episodes.before(agent)
                actions = agent.act(ego, wrist, proprio, extras)
                episodes.after(agent, gt, ~finished)
                if writer is not None and c == 0:  # the view the agent acted on, with its sketch
                    _record(env, writer, state, ego, gt, agent, f"step {t + 1}")
                t2 = time.perf_counter()
                state = jax.block_until_ready(step(state, jnp.asarray(actions)))
                local["physics_s"] += time.perf_counter() - t2
                funnel, placed = funnel_fn(env)(funnel, state), placement_fn(env)(placed, state)
                if c == 0 and t == 0:  # the first step compiles everything: keep it out of the timings
                    compile_s = time.perf_counter() - t_chunk
                    bar = cli.progress_bar(nchunks * max_steps, f"{env.task.name} agent", "step", progress)
                    base = {**agent.timers, **local}
                    for k in local:
                        local[k] = 0.0
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                bar.update(max_steps - ran)
            steps_run.append(ran)
            wall_s += time.perf_counter() - t_chunk
            for k in TIMERS:
                timers[k] += agent.timers[k] - (base[k] if c == 0 else 0.0)
            for k in local:
                timers[k] += local[k]
            for k in COUNTERS:
                counts[k].append(agent.counts[k])
            finals.append(_final(env, state, funnel, placed))
            causes += [
                None if ok else attribute_failure(rec, reasoning=policy.ablation.reasoning)
                for ok, rec in zip(finals[-1]["success"], episodes.records)
            ]
        except KeyboardInterrupt:
            finals = finals[: len(causes) // chunk]  # the chunks whose every episode has its cause
            if not finals:
                raise
            interrupted = True
            log.warning(
                "interrupted in chunk %d of %d: reporting the %d before it", c + 1, nchunks, len(finals)
            )
            break
    if bar is not None:
        bar.close()
    if writer is not None:
        writer.close()
    done = min(len(finals) * chunk, num_envs)  # num_envs unless interrupted
    steps_run, causes = steps_run[: len(finals)], causes[:done]
    per_env = {k: np.concatenate(v)[:done] for k, v in counts.items()}
    wall_s -= compile_s
    episode_s = wall_s / len(finals)  # envs of a chunk run side by side
    out = summarize(
        env,
        finals,
        done,
        interrupted=interrupted,
        num_envs_requested=num_envs,
        policy="agent",
        seed=seed,
        max_steps=max_steps,
        chunk=chunk,
        agent_config={k: getattr(config, k) for k in config.__dataclass_fields__},
        hitl=type(hitl).__name__ if hitl is not None else None,
        compile_s=compile_s,
        wall_s=wall_s,
        steps_run=steps_run,
        time_split_s=timers,
        episode_wall_s=episode_s,
        failure_causes=causes,
        failures=failure_breakdown(causes),
        attribution={"box_iou_min": BOX_IOU_MIN, "point_tolerance_px": POINT_TOLERANCE * S},
    )
    out["success_per_second"] = out["success_rate"] / max(episode_s, 1e-9)
    out["reasoning_calls_per_episode"] = float(per_env["reasoning_calls"].mean())
    out["mode_switches_per_episode"] = float(per_env["mode_switches"].mean())
    for k in ("decisions", "action_chunks", "parse_failures", "retries", "fallbacks", "forced_actions"):
        out[k] = int(per_env[k].sum())
    out["hitl_corrections"] = int(per_env["hitl_corrections"].sum())
    out["hitl_rejected"] = int(per_env["hitl_rejected"].sum())
    attempts = int(per_env["reasoning_calls"].sum() + per_env["retries"].sum())
    out["parse_failure_rate"] = out["parse_failures"] / attempts if attempts else 0.0  # per decode attempt
    out["reasoning_tokens"] = int(per_env["reasoning_tokens"].sum())
    out["reasoning_tokens_per_s"] = out["reasoning_tokens"] / max(timers["reasoning_s"], 1e-9)
    return out


# -- CLI ----------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    from sketcher_jax.agent import ABLATIONS

    p = cli.ArgumentParser(prog="mjx_envs.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, help=f"one of {sorted(mjx_envs.TASKS)}")
    p.add_argument(
        "--policy", default="expert", help="'expert' or an export directory (python -m train.export)"
    )
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=None, help="control steps (default: the env's)")
    p.add_argument("--disturb", type=float, default=0.0, help="probability per episode of a disturbance")
    p.add_argument(
        "--reference-box",
        action="store_true",
        help="block tasks: ground-truth sketches (--hitl gt / oracle) draw a second box around the object "
        "the goal is placed against; match the policy's training data (generate --reference-box)",
    )
    p.add_argument("--out", default="metrics.json")
    p.add_argument("--chunk", type=int, default=32, help="envs per compiled batch (CPU: keep <= 32)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--video", default=None, help="directory for MP4s of the first --video-envs envs")
    p.add_argument("--video-envs", type=int, default=4)
    p.add_argument(
        "--hitl",
        choices=HITL_MODES,
        default=None,
        help="oracle: simulated human corrects a sketch whose target box is off (IoU < --hitl-tau); "
        "oracle_target: also one whose point, star or arrow is (the failure attribution's test); "
        "gt: sketch and subtask from the ground truth",
    )
    p.add_argument("--hitl-tau", type=float, default=0.5, help="oracle: correct when target-box IoU < tau")
    p.add_argument("--ablate", choices=ABLATIONS, default=None)
    p.add_argument("--replan-every", type=int, default=None, help="actions executed per chunk (default H)")
    p.add_argument("--retries", type=int, default=2, help="resampling attempts for a malformed sketch")
    p.add_argument(
        "--ground-sketch",
        action="store_true",
        help="the model re-answers stage 1's box / point questions for each new sketch (agent.grounding)",
    )
    p.add_argument(
        "--quantize",
        choices=("int8",),
        default=None,
        help="int8 weight-only Gemma trunk (models.quantize): half the bytes of bf16 weights",
    )
    p.add_argument(
        "--diagnostics",
        default=None,
        metavar="DATASET_DIR",
        help="held-out episodes: open-loop diagnostics (chunk error, teacher-forced reasoning, swap test)",
    )
    p.add_argument("--diagnostics-samples", type=int, default=64, help="samples per diagnostic")
    a = p.parse_args(argv)
    cli.setup(a.verbosity, a.compile_cache)
    from sketcher_jax.agent import PolicyError
    from sketcher_jax.checkpoints import ExportError
    from sketcher_jax.data import DatasetError

    return cli.guard(p.prog, lambda: _run(p, a), (PolicyError, ExportError, DatasetError))


def _run(p: argparse.ArgumentParser, a: argparse.Namespace) -> int:
    if a.num_envs < 1:
        p.error(f"--num-envs must be >= 1, got {a.num_envs}")
    if a.task not in mjx_envs.TASKS:
        p.error(f"unknown task {a.task!r}; tasks: {', '.join(sorted(mjx_envs.TASKS))}")
    if a.policy == "expert":
        if a.hitl or a.ablate or a.diagnostics:
            p.error("--hitl, --ablate and --diagnostics apply to a model policy, not to the expert")
        env = mjx_envs.make(a.task, disturb_prob=a.disturb, reference_box=a.reference_box)
        steps = a.max_steps or env.max_steps
        metrics = evaluate_expert(
            env, a.num_envs, a.seed, steps, not a.no_progress, a.chunk, video=a.video, video_envs=a.video_envs
        )
    else:
        from sketcher_jax.agent import AgentConfig, Policy

        if not Path(a.policy).is_dir():
            p.error(f"--policy must be 'expert' or an export directory; {a.policy!r} is neither")
        if a.diagnostics and not (Path(a.diagnostics) / "dataset_info.json").is_file():
            p.error(f"--diagnostics must be a dataset directory; {a.diagnostics!r} has no dataset_info.json")
        policy = Policy.load(a.policy, quantize=a.quantize)
        S = policy.image_size
        hitl = make_hitl(a.hitl, S, a.hitl_tau)
        env = mjx_envs.make(
            a.task, image_width=S, image_height=S, disturb_prob=a.disturb, reference_box=a.reference_box
        )
        steps = a.max_steps or env.max_steps
        try:
            metrics = evaluate_agent(
                env,
                policy,
                a.num_envs,
                a.seed,
                steps,
                config=AgentConfig(
                    replan_every=a.replan_every,
                    retries=a.retries,
                    ablate=a.ablate,
                    ground_sketch=a.ground_sketch,
                ),
                hitl=hitl,
                chunk=a.chunk,
                progress=not a.no_progress,
                video=a.video,
                video_envs=a.video_envs,
            )
        except KeyboardInterrupt:  # before the first chunk finished (after it, the metrics say how many)
            print(
                f"{p.prog}: interrupted before the first chunk of envs finished: nothing written",
                file=sys.stderr,
            )
            return 130
        metrics["policy"] = str(Path(a.policy).absolute())
        metrics["quantize"] = a.quantize
        metrics["hitl_mode"] = a.hitl  # "oracle" and "oracle_target" are both an OracleCorrector
        if a.diagnostics and not metrics["interrupted"]:
            from sketcher_jax.agent import open_loop_report

            metrics["open_loop"] = open_loop_report(
                policy, a.diagnostics, num_samples=a.diagnostics_samples, seed=a.seed, ground=a.ground_sketch
            )
            if a.quantize:  # how far the quantised policy is from the export's own weights
                from sketcher_jax.agent import agreement_report

                metrics["open_loop"]["agreement"] = agreement_report(
                    Policy.load(a.policy),
                    policy,
                    a.diagnostics,
                    num_samples=a.diagnostics_samples,
                    seed=a.seed,
                )
    with open(a.out, "w") as f:
        json.dump(metrics, f, indent=2)
    lo, hi = metrics["success_ci95"]
    print(
        f"{a.task}: success {metrics['success_rate']:.3f} [{lo:.3f}, {hi:.3f}] "
        f"over {metrics['num_envs']} envs, "
        f"subtasks {[None if x is None else round(x, 3) for x in metrics['subtask_completion']]} -> {a.out}"
    )
    if metrics["solved_rate"] != metrics["success_rate"]:
        print(f"  solved at some step: {metrics['solved_rate']:.3f} (then undone in the others)")
    place = metrics["placement"]
    if place["n"]:
        print(
            f"  first placement ({place['n']} released): x/y error {place['xy_mm_median']:.1f} mm median, "
            f"{place['xy_mm_p90']:.1f} mm p90; height {place['dz_mm_median']:+.1f} mm median"
        )
    if "open_loop" in metrics:
        from sketcher_jax.agent import format_report

        print(format_report(metrics["open_loop"]))
    if metrics.get("interrupted"):
        print(
            f"  interrupted: {metrics['num_envs']} of {a.num_envs} episodes finished, the metrics cover those"
        )
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
