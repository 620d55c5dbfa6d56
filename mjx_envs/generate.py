"""Annotated expert demonstrations from the MJX tabletop suite, written as a sketcher episode dataset.

    python -m mjx_envs.generate --task place_a2b_left [--task stack_blocks ...] --episodes 100 --out DIR \
        [--seed 0] [--image-size 224] [--chunk 16] [--max-steps N] [--disturb P] [--action-noise M] \
        [--reference-box] [--overwrite] [--no-progress]

Why: the model trains on (ego + wrist images, proprio, action) trajectories annotated with subtasks,
Visual Sketches and reasoning. In simulation all of that comes from ground truth, so no automatic
annotation (`sketcher_jax.data.annotate`) is needed.

How: `chunk` envs run the vectorised scripted expert under jit + vmap; one jitted step renders ego and
wrist RGB (the JAX ray caster), reads the ground-truth sketch arrays and the subtask index, takes the
expert's action and steps the physics. It is compiled once per (task, image size) and process and reused
for every chunk (Python loop over steps, so a chunk stops as soon as all its envs are finished). Frame t
holds the observation of state t and the action sent from it. An episode ends `SETTLE_STEPS` frames after
the first successful state; episodes with a physics failure, without success within `max_steps`, or with
an unusable ground truth (at a subtask start or a scene change) are dropped (and counted). Subtasks come
from the env's subtask index (steps after success belong to the last subtask); each sketch is the ground
truth at its subtask's first step; reasoning comes from templates grounded in the object colours and the
subtask texts. Tasks whose episodes use fewer subtasks than `task.num_subtasks` (tidy_table) are
annotated with the ones they use.

Disturbances (`--disturb P`, `EnvConfig.disturb_prob`): with probability P an episode has one object
moved mid-episode (the expert replans); that step is recorded as a scene change of the annotation
(`Annotation.scene_changes`), which makes it a reasoning sample (re-plan of the running subtask), with
its own plan (`Annotation.replans`): the ground-truth sketch and reasoning at that step, where the
moved object now is.

Noise injection (`--action-noise M`, metres; DART): the executed command gets a smooth random offset
of scale M while the expert moves (`expert.noisy`), and the frame records the clean command. A cloned
policy then sees states off the clean path labelled with the way back, which it needs in closed loop,
where its own errors take it off that path.

Reference box (`--reference-box`, `EnvConfig.reference_box`; off by default): block tasks' sketches get a
second box, the object the goal is placed against (`Task.reference`), and the spatial reasoning names it.
Off, the sketch has the moved object's box only. Evaluate with the same setting (`mjx_envs.evaluate
--reference-box`): `--hitl gt` and the oracle draw the env's ground truth.

Determinism: episode i of a task depends only on (seed, task, i) (its env key is folded in, its text
paraphrases come from a numpy generator seeded likewise), so the same seed gives identical arrays.
On CPU keep `chunk` <= 32 (a vmapped batch of 64 envs hangs in XLA's CPU runtime with jax 0.10.2).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import os
import re
import time
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import mjx_envs
from mjx_envs import expert, scene, sketch_gt
from mjx_envs.env import batched_physics, batched_views
from sketcher_jax import cli
from sketcher_jax.data.annotate import (
    DONE_NONE_TEMPLATES,
    DONE_TEMPLATES,
    RECALL_TEMPLATES,
    SCENE_TEMPLATES,
    ObjectInfo,
    region_name,
    scene_list,
)
from sketcher_jax.data.episodes import (
    Annotation,
    DatasetError,
    Episode,
    Replan,
    Subtask,
    read_info,
    write_dataset,
)
from sketcher_jax.sketch import SketchError

log = logging.getLogger(__name__)

SETTLE_STEPS = 4  # frames kept after the first successful state (the gripper opening / retreating)
NOISE_STREAM = 0x0D0A  # folded into the episode key for the injected action noise (disturbances use 1)
MAX_ACTION_NOISE = 0.05  # m: the largest scale accepted (0.03 keeps 793 of 800 episodes; RESULTS.md)
GENERATOR_VERSION = 2  # part of the builtin dataset's cache key: bump when the episodes change


# -- compiled rollout ---------------------------------------------------------------------------------


def rollout_fns(
    task: str, image_size: int, disturb: float = 0.0, masks: bool = False, reference_box: bool = False
):
    """(env, the batched ego + wrist render, jitted batched reset, batched record-and-step), built once
    per process and (task, image size, disturbance probability, masks, `EnvConfig.reference_box`).

    With `masks`, every record also holds "masks" bool[N, S, S]: each object's pixels in the ego view
    (what automatic annotation sees; `sketcher_jax.data.agreement`). `step(state, expert_state,
    action_noise=0.0)`: with noise > 0 (m) the executed action carries the expert's injected noise
    (`expert.noisy`) while the record keeps the clean action; the noise scale is traced, so clean and
    noisy rollouts share one compilation. The step is four jitted calls: the rendering
    (`mjx_envs.env.batched_views`) and the physics (`mjx_envs.env.batched_physics`), each compiled once
    for all the tasks of a scene, then record-and-prepare and the step's end (task-specific).

    jit caches per input shape, so every chunk size compiles once and is reused afterwards.
    """
    return _build_rollout_fns(str(task), int(image_size), float(disturb), bool(masks), bool(reference_box))


@functools.cache
def _build_rollout_fns(task: str, image_size: int, disturb: float, masks: bool, reference_box: bool):
    env = mjx_envs.make(
        task,
        image_width=image_size,
        image_height=image_size,
        disturb_prob=disturb,
        reference_box=reference_box,
    )
    views = batched_views(env)  # compiled once per scene and image size, shared by its tasks
    geom_body = jnp.asarray(env.mj_model.geom_bodyid, jnp.int32)  # an object's pixels: any geom of its body
    obj_body = jnp.asarray(env.obj_body, jnp.int32)

    def reset_one(rng):
        s = env.reset(rng)
        return s, expert.init(env, s)

    def step_one(s, es, images, action_noise):
        """Record state t (its images, proprio, GT) and the expert's action a_t, and prepare the step to
        t + 1."""
        gt = sketch_gt.gt_arrays(env, s)
        k = env.current_subtask(s.info)
        obj, _, _ = env.task.goal(env, s.data, s.info["task"], k)
        prev_cmd = es.cmd
        action, es = expert.act(env, s, es)
        rng = jax.random.fold_in(s.info["rng"], NOISE_STREAM)
        executed = expert.noisy(action, prev_cmd, rng, s.info["step"], action_noise)
        data, disturbed = env.prepare_step(s, executed)
        rec = {
            "base_rgb": images[scene.EGO_CAMERA]["rgb"],
            "wrist_rgb": images[scene.WRIST_CAMERA]["rgb"],
            "state": s.obs["state"],
            "action": action,
            "subtask": s.info["subtask"],
            "obj": jnp.asarray(obj, jnp.int32),
            "disturbed": s.info["disturbed"] & (s.info["disturb_step"] == s.info["step"]),  # moved at t
            **{f"gt_{key}": v for key, v in gt.items() if key != "subtask"},
        }
        if masks:
            seg = images[scene.EGO_CAMERA]["segmentation"]  # geom ids, -1 = background
            body = jnp.where(seg >= 0, geom_body[jnp.maximum(seg, 0)], -1)
            rec["masks"] = body[None] == obj_body[:, None, None]
        return data, disturbed, executed, es, rec

    record = jax.jit(jax.vmap(step_one, in_axes=(0, 0, 0, None)))
    physics = batched_physics(env)
    finish = jax.jit(jax.vmap(env.finish_step))

    def step(s, es, action_noise: float = 0.0):
        data, disturbed, executed, es, rec = record(s, es, views(s.data), jnp.float32(action_noise))
        nxt = finish(s, executed, *physics(data), disturbed)
        rec["failed"] = nxt.info["failed"]  # the step from t blew up
        return nxt, es, rec

    return env, views, jax.jit(jax.vmap(reset_one)), step


def _episode_keys(seed: int, task: str, start: int, count: int) -> jax.Array:
    """u32[count, 2] env keys of episodes start .. start + count - 1: each depends on (seed, task, i) only."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(task.encode()) & 0x7FFFFFFF)
    return jnp.stack([jax.random.fold_in(base, i) for i in range(start, start + count)])


# -- reasoning templates ------------------------------------------------------------------------------

_WHY_SINGLE = (
    "doing that completes the whole task.",
    "this single step is all the task needs.",
    "once it is done the instruction is satisfied.",
)
_WHY_FIRST = (
    "it comes first because the later steps build on it.",
    "this has to happen first so that the rest can follow.",
    "the order of the task starts with this step.",
)
_WHY_MIDDLE = (
    "the previous step is in place, so this one can follow.",
    "it is the next step of the task now that the last one is done.",
)
_WHY_LAST = (
    "it is the last step left to finish the task.",
    "only this step remains to complete the instruction.",
    "after it the task is complete.",
)
_NEXT = (
    "Next I should {next}: {why}",
    "Now I will {next}; {why}",
    "So the next step is to {next}, because {why}",
)
_SPATIAL = (
    "The box marks the {target} where it is now, in the {region} of the image; the point on it is where I "
    "grasp it, the star marks where it has to go ({goal}), and the arrow shows the motion from the grasp "
    "point to the star.",
    "I outline the {target} with a box ({region} of the image), put a point where to grasp it and a star "
    "at its goal, {goal}; the arrow from point to star is the path to move it along.",
    "The {target} is in the {region} of the image, so the box goes around it and the grasp point sits at "
    "its centre; the star marks its goal, {goal}, and the arrow joins the two.",
)
_SPATIAL_IN_PLACE = (  # rotations: the object turns where it stands (star on the grasp point, no motion)
    "The box marks the {target} in the {region} of the image and the point is where I grasp it; it stays "
    "where it is, so the star sits on the grasp point, and the rotation arrow says to turn it 90 degrees "
    "{way} as seen from above.",
    "I box the {target} ({region} of the image) and mark its grasp point; its goal is the same spot, so the "
    "star and the arrow collapse onto that point, and the curved arrow shows the quarter turn {way}.",
)
_REFERENCE = (  # the sketch's second box (EnvConfig.reference_box): the object the goal is placed against
    " A second box outlines the {ref}, which the goal is placed against.",
    " The {ref}, which fixes the goal, gets a box of its own.",
)
_ROTATION = (
    " The rotation arrow says to turn it 90 degrees {way} as seen from above.",
    " The curved arrow at the grasp point marks the quarter turn {way}.",
)


def _objects(env) -> list[ObjectInfo]:
    """How the reasoning names each object of the scene ("red block", "blue bar", "red cup")."""
    return [ObjectInfo(b.noun, b.color) for b in env.scene_config.blocks]


def _goal_phrase(env, tvars: dict, k: int) -> str:
    """Where subtask k's object must end up, in words ("on top of the red block"): the task's."""
    return env.task.goal_text(env, tvars, k)


def _reasoning(env, tvars, k: int, texts: Sequence[str], instruction: str, gt: dict, obj: int, rng):
    """(temporal, spatial) reasoning of subtask k: recall, scene, last completed subtask, why this one;
    and why each sketch primitive (box, grasp point, goal star, arrow, rotation)."""
    pick = lambda options: options[int(rng.integers(len(options)))]  # noqa: E731
    objects, nsub = _objects(env), len(texts)
    why = pick(
        _WHY_SINGLE if nsub == 1 else _WHY_FIRST if k == 0 else _WHY_LAST if k == nsub - 1 else _WHY_MIDDLE
    )
    temporal = " ".join(
        [
            pick(RECALL_TEMPLATES).format(instruction=instruction.strip().rstrip(".")),
            pick(SCENE_TEMPLATES).format(
                objects=scene_list([ObjectInfo(t) for t in env.task.scene_objects(env, tvars)])
            ),
            pick(DONE_NONE_TEMPLATES) if k == 0 else pick(DONE_TEMPLATES).format(last=texts[k - 1]),
            pick(_NEXT).format(next=texts[k], why=why),
        ]
    )
    size = env.config.image_width, env.config.image_height
    region = region_name(*(float(v) for v in gt["point"]), *size)
    rot, target = int(gt["rotation"]), objects[obj].label
    way = "counter-clockwise" if rot > 0 else "clockwise"
    if rot and np.allclose(gt["point"], gt["star"], atol=1.0):
        return temporal, pick(_SPATIAL_IN_PLACE).format(target=target, region=region, way=way)
    spatial = pick(_SPATIAL).format(target=target, region=region, goal=_goal_phrase(env, tvars, k))
    if int(gt.get("ref", -1)) >= 0:
        spatial += pick(_REFERENCE).format(ref=objects[int(gt["ref"])].label)
    if rot:
        spatial += pick(_ROTATION).format(way=way)
    return temporal, spatial


# -- episodes -----------------------------------------------------------------------------------------


@dataclasses.dataclass
class GenerationStats:
    """Counts of one task's generation: requested, kept, dropped by reason, frames kept, seconds."""

    task: str
    requested: int = 0
    kept: int = 0
    physics_failure: int = 0
    no_success: int = 0
    bad_ground_truth: int = 0
    steps: int = 0
    compile_s: float = 0.0
    seconds: float = 0.0

    @property
    def dropped(self) -> int:
        return self.physics_failure + self.no_success + self.bad_ground_truth

    def summary(self) -> str:
        per_ep = self.seconds / max(self.requested, 1)
        return (
            f"{self.task}: kept {self.kept}/{self.requested} episodes (dropped {self.dropped}: "
            f"{self.physics_failure} physics failure, {self.no_success} no success, "
            f"{self.bad_ground_truth} bad ground truth), {self.steps} steps, {self.seconds:.1f} s "
            f"({per_ep:.2f} s/episode, first compile {self.compile_s:.1f} s)"
        )


def _integer_pixels(gt: dict) -> dict:
    """GT sketch arrays on integer pixels (the sketch is a text target: short numbers, as annotate's):
    boxes grow outwards to whole pixels, points round, and the arrow keeps its ends on the points."""

    def whole(box) -> np.ndarray:
        lo = np.floor(np.asarray(box[:2], np.float32))
        return np.concatenate([lo, np.maximum(np.ceil(np.asarray(box[2:], np.float32)), lo + 1)])

    g = dict(gt, bbox=whole(gt["bbox"]))
    if "ref_bbox" in gt:
        g["ref_bbox"] = whole(gt["ref_bbox"])
    g["point"], g["star"] = np.round(np.asarray(gt["point"])), np.round(np.asarray(gt["star"]))
    g["arrow"] = np.concatenate([g["point"], g["star"]])
    return g


def _build_episode(env, rec: dict, b: int, T: int, tvars: dict, ep_rng) -> Episode | None:
    """Episode b of a chunk's records ([B, steps, ...] numpy) cut to T frames; None if its GT is unusable."""
    sub = rec["subtask"][b, :T]
    nsub = env.num_subtasks_of(tvars)
    starts = [int(np.argmax(sub >= k)) if np.any(sub >= k) else None for k in range(nsub)]
    if any(s is None for s in starts) or starts[0] != 0 or any(a >= c for a, c in zip(starts, starts[1:])):
        return None
    instruction = env.instruction(tvars, int(ep_rng.integers(1 << 30)))
    texts = [env.subtask_text(tvars, k) for k in range(nsub)]
    ends = [*starts[1:], T]

    def plan(k: int, t: int) -> tuple[str, str, str] | None:
        """(sketch JSON, temporal, spatial) of subtask k from the ground truth at step t; None if unusable."""
        gt = {key[3:]: rec[key][b, t] for key in rec if key.startswith("gt_")}
        if not bool(gt["visible"]):
            return None
        try:
            sketch = sketch_gt.to_sketch(env, _integer_pixels(gt)).to_json()
        except SketchError:
            return None
        return sketch, *_reasoning(env, tvars, k, texts, instruction, gt, int(rec["obj"][b, t]), ep_rng)

    subtasks, replans = [], []
    for k, (start, end) in enumerate(zip(starts, ends)):
        p = plan(k, start)
        if p is None:
            return None
        subtasks.append(Subtask(start, end, texts[k], p[0], temporal=p[1], spatial=p[2]))
    moved = [int(t) for t in np.nonzero(rec["disturbed"][b, :T])[0]] if "disturbed" in rec else []
    for t in moved:  # the re-plan at a scene change: where the moved object is now
        if t in starts:
            continue  # the subtask's own plan is already the ground truth at t
        p = plan(max(k for k, s in enumerate(starts) if s <= t), t)
        if p is None:
            return None
        replans.append(Replan(t, *p))
    return Episode(
        base_rgb=rec["base_rgb"][b, :T],
        wrist_rgb=rec["wrist_rgb"][b, :T],
        state=rec["state"][b, :T],
        action=rec["action"][b, :T],
        language_instruction=instruction,
        annotation=Annotation(subtasks=tuple(subtasks), scene_changes=tuple(moved), replans=tuple(replans)),
    )


def iter_episodes(
    task: str,
    num_episodes: int,
    *,
    seed: int,
    image_size: int = 224,
    chunk: int = 16,
    max_steps: int | None = None,
    progress: bool = True,
    stats: GenerationStats | None = None,
    disturb: float = 0.0,
    action_noise: float = 0.0,
    reference_box: bool = False,
) -> Iterator[Episode]:
    """Generates lazily (chunk by chunk) what `generate_episodes` returns; fills `stats` on the way.

    Streaming lets `write_dataset` consume the episodes without holding a whole dataset in memory, and
    an error raised here aborts the dataset write (its temporary directory is removed).
    """
    if task not in mjx_envs.TASKS:
        raise ValueError(f"unknown task {task!r}; available tasks: {', '.join(sorted(mjx_envs.TASKS))}")
    if num_episodes < 1 or chunk < 1 or image_size < 8:
        raise ValueError(
            f"need num_episodes >= 1, chunk >= 1, image_size >= 8; got {num_episodes}, {chunk}, {image_size}"
        )
    if not 0.0 <= disturb <= 1.0:
        raise ValueError(f"disturb (probability per episode) must be in [0, 1], got {disturb}")
    if not 0.0 <= action_noise <= MAX_ACTION_NOISE:
        raise ValueError(f"action_noise (m) must be in [0, {MAX_ACTION_NOISE}], got {action_noise}")
    stats = stats if stats is not None else GenerationStats(task)
    stats.requested += num_episodes
    t_start = time.perf_counter()
    env, _, reset, step = rollout_fns(task, int(image_size), float(disturb), reference_box=reference_box)
    max_steps = int(max_steps or env.max_steps)
    chunk = min(chunk, num_episodes)
    bar = None  # opened once the rollout step has compiled, so that its rate is the steady one
    if not stats.compile_s:
        log.info(
            "%s: compiling the MJX rollout step at %d px (once per task; its physics once per scene)",
            task,
            image_size,
        )
    try:
        for c0 in range(0, num_episodes, chunk):
            n = min(chunk, num_episodes - c0)
            keys = _episode_keys(seed, task, c0, n)
            keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], chunk - n, axis=0)])  # pad the last chunk
            t0 = time.perf_counter()
            state, es = reset(keys)
            records = []
            for t in range(max_steps):
                state, es, rec = step(state, es, action_noise)
                records.append(rec)
                if t == 0 and c0 == 0:
                    jax.block_until_ready(rec)
                    stats.compile_s = stats.compile_s or time.perf_counter() - t0
                    bar = cli.progress_bar(num_episodes, f"{task} @{image_size}px", "ep", progress)
                succ, failed = np.asarray(state.info["success_step"]), np.asarray(state.info["failed"])
                if np.all(failed | ((succ >= 0) & (t >= succ + SETTLE_STEPS))):
                    break
                if bar is not None and t % 5 == 0:
                    bar.set_postfix(step=t, refresh=False)
            rec = {k: np.stack([np.asarray(r[k]) for r in records], axis=1) for k in records[0]}
            tvars_all = jax.tree.map(np.asarray, state.info["task"])
            nframes = rec["subtask"].shape[1]
            for b in range(n):
                i = c0 + b
                ep_rng = np.random.default_rng([seed, zlib.crc32(task.encode()), i])
                j = int(succ[b])
                if j < 0 or j >= nframes:
                    stats.no_success += int(not failed[b])
                    stats.physics_failure += int(failed[b])
                    continue
                T = min(j + 1 + SETTLE_STEPS, nframes)
                if np.any(rec["failed"][b, :T]):
                    stats.physics_failure += 1
                    continue
                tvars = jax.tree.map(lambda x, b=b: x[b], tvars_all)
                ep = _build_episode(env, rec, b, T, tvars, ep_rng)
                if ep is None:
                    stats.bad_ground_truth += 1
                    continue
                stats.kept += 1
                stats.steps += T
                yield ep
            if bar is not None:
                bar.set_postfix(kept=stats.kept, dropped=stats.dropped, refresh=False)  # drawn by update
                bar.update(n)
    finally:
        if bar is not None:
            bar.close()
        stats.seconds += time.perf_counter() - t_start


def generate_episodes(
    task: str,
    num_episodes: int,
    *,
    seed: int,
    image_size: int = 224,
    chunk: int = 16,
    max_steps: int | None = None,
    progress: bool = True,
    disturb: float = 0.0,
    action_noise: float = 0.0,
    reference_box: bool = False,
) -> list[Episode]:
    """`num_episodes` expert rollouts of `task` as annotated `Episode`s, minus the dropped ones.

    Images are `image_size` square (ego = base_rgb, the sketch frame; wrist = wrist_rgb); `chunk` envs
    run per compiled batch; `max_steps` defaults to the env's (`TabletopEnv.max_steps`); `disturb` is the
    probability of a disturbance per episode; `action_noise` the scale (m) of the injected demonstration
    noise; `reference_box` gives block tasks' sketches the second box (module docstring). Same arguments
    -> identical episodes.
    """
    stats = GenerationStats(task)
    episodes = list(
        iter_episodes(
            task,
            num_episodes,
            seed=seed,
            image_size=image_size,
            chunk=chunk,
            max_steps=max_steps,
            progress=progress,
            stats=stats,
            disturb=disturb,
            action_noise=action_noise,
            reference_box=reference_box,
        )
    )
    log.info(stats.summary())
    if stats.dropped:
        log.warning("%s: dropped %d of %d episodes", task, stats.dropped, num_episodes)
    return episodes


# -- datasets -----------------------------------------------------------------------------------------


def write_generated(
    out: str | os.PathLike,
    tasks: Sequence[str],
    episodes_per_task: int,
    *,
    seed: int,
    image_size: int = 224,
    chunk: int = 16,
    max_steps: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    name: str = "",
    disturb: float = 0.0,
    action_noise: float = 0.0,
    reference_box: bool = False,
    format: str = "sketcher",
) -> tuple[dict, list[GenerationStats]]:
    """Generates every task's episodes into one dataset at `out`, streamed and written atomically.

    `format`: "sketcher" (our array_record episodes, what training reads) or "rlds" (a TFDS-format RLDS
    dataset with array_record shards, `sketcher_jax.data.rlds` SKETCHER layout, annotation included;
    opens with `tfds.builder_from_directory`). Returns (info, per-task stats); for "rlds" the info
    holds `num_episodes` and `num_steps` only. Any error (bad task, generation failure, nothing kept,
    interrupt) leaves no dataset behind: the writers rename their temporary directory only at the end.
    """
    if format not in ("sketcher", "rlds"):
        raise ValueError(f"format must be 'sketcher' or 'rlds', got {format!r}")
    for t in tasks:
        if t not in mjx_envs.TASKS:
            raise ValueError(f"unknown task {t!r}; available tasks: {', '.join(sorted(mjx_envs.TASKS))}")
    if not tasks:
        raise ValueError("no tasks given")
    all_stats = [GenerationStats(t) for t in tasks]

    def stream():
        for t, st in zip(tasks, all_stats):
            yield from iter_episodes(
                t,
                episodes_per_task,
                seed=seed,
                image_size=image_size,
                chunk=chunk,
                max_steps=max_steps,
                progress=progress,
                stats=st,
                disturb=disturb,
                action_noise=action_noise,
                reference_box=reference_box,
            )
            log.debug(st.summary())  # the CLI prints it; callers get it returned

    name = name or "mjx_" + "+".join(tasks)
    if format == "rlds":
        from sketcher_jax.data.rlds import write_rlds

        steps = [0]

        def counted():
            for ep in stream():
                steps[0] += ep.num_steps
                yield ep

        n = write_rlds(out, counted(), name=re.sub(r"[^a-z0-9_]", "_", name.lower()), overwrite=overwrite)
        return {"num_episodes": n, "num_steps": steps[0]}, all_stats
    info = write_dataset(out, stream(), overwrite=overwrite, name=name)
    return info, all_stats


# The quickstart evaluates 4 envs: generating in chunks of 4 compiles the physics and the step's end at
# the evaluation's batch shape, so `mjx_envs.evaluate` loads them from the persistent compilation cache.
BUILTIN_CPU_CHUNK = 4


def builtin_dataset(
    tasks: tuple[str, ...],
    episodes_per_task: int,
    cache_dir: Path,
    seed: int,
    image_size: int = 64,
    *,
    chunk: int | None = None,
    progress: bool = True,
) -> Path:
    """The built-in MJX dataset for training: cache_dir/<key>, generated on first use, reused after.

    The key names tasks, episodes per task, seed and image size, plus a short hash of those, the chunk
    (the float results depend on the batch size) and `GENERATOR_VERSION` (so a generator change never
    reuses stale episodes). A cached directory that does not read back (`read_info`) is regenerated.
    `chunk` (envs per compiled batch) defaults to `BUILTIN_CPU_CHUNK` on a CPU, where a step's cost
    is linear in the batch, and 16 elsewhere.
    """
    tasks = tuple(tasks)
    chunk = chunk or (BUILTIN_CPU_CHUNK if jax.default_backend() == "cpu" else 16)
    spec = {
        "tasks": list(tasks),
        "episodes": episodes_per_task,
        "seed": seed,
        "image_size": image_size,
        "chunk": chunk,
        "version": GENERATOR_VERSION,
        "settle": SETTLE_STEPS,
    }
    digest = hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:8]
    readable = re.sub(r"[^A-Za-z0-9_.+-]", "_", "+".join(tasks))[:80]
    path = (
        Path(cache_dir).expanduser() / f"mjx_{readable}_e{episodes_per_task}_s{seed}_px{image_size}_{digest}"
    )
    try:
        info = read_info(path)
        log.info(
            "builtin dataset: reusing %s (%d episodes, %d steps)",
            path,
            info["num_episodes"],
            info.get("num_steps", -1),
        )
        return path
    except DatasetError as e:
        if path.exists():
            log.warning("builtin dataset: %s does not read back (%s); regenerating it", path, e)
    log.info(
        "builtin dataset: generating %d episodes x %s at %d px (seed %d) into %s",
        episodes_per_task,
        ",".join(tasks),
        image_size,
        seed,
        path,
    )
    t0 = time.perf_counter()
    try:
        info, stats = write_generated(
            path,
            tasks,
            episodes_per_task,
            seed=seed,
            image_size=image_size,
            chunk=chunk,
            overwrite=path.exists(),
            progress=progress,
            name=path.name,
        )
    except OSError as e:
        # Another process may have finished the same dataset first (then our final rename fails).
        try:
            read_info(path)
        except DatasetError:
            raise e from None
        log.info("builtin dataset: %s was written concurrently; reusing it", path)
        return path
    log.info(
        "builtin dataset: wrote %s: %d episodes, %d steps in %.0f s",
        path,
        info["num_episodes"],
        info["num_steps"],
        time.perf_counter() - t0,
    )
    return path


# -- CLI ----------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    p = cli.ArgumentParser(prog="mjx_envs.generate", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--task", action="append", required=True, help=f"repeatable; one of {sorted(mjx_envs.TASKS)}"
    )
    p.add_argument("--episodes", type=int, required=True, help="episodes to roll out per task")
    p.add_argument("--out", required=True, help="dataset directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--chunk", type=int, default=16, help="envs per compiled batch (CPU: keep <= 32)")
    p.add_argument("--max-steps", type=int, default=None, help="control steps (default: the task's)")
    p.add_argument(
        "--disturb",
        type=float,
        default=0.0,
        metavar="P",
        help="probability per episode of a disturbance (an object moved mid-episode; a scene change)",
    )
    p.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        metavar="M",
        help="scale (m) of the noise injected into the executed commands while the expert moves (DART); "
        "frames record the clean commands",
    )
    p.add_argument(
        "--reference-box",
        action="store_true",
        help="block tasks: the ground-truth sketch draws a second box around the object the goal is placed "
        "against (and the reasoning names it); evaluate with the same flag",
    )
    p.add_argument(
        "--format",
        choices=("sketcher", "rlds"),
        default="sketcher",
        help="sketcher: our episodes (training reads these); rlds: TFDS-format RLDS (array_record)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    cli.setup(a.verbosity, a.compile_cache)
    for t in a.task:
        if t not in mjx_envs.TASKS:
            p.error(f"unknown task {t!r}; available: {', '.join(sorted(mjx_envs.TASKS))}")
    if not 0.0 <= a.disturb <= 1.0:
        p.error(f"--disturb must be a probability in [0, 1], got {a.disturb}")
    if not 0.0 <= a.action_noise <= MAX_ACTION_NOISE:
        p.error(f"--action-noise must be in [0, {MAX_ACTION_NOISE}] m, got {a.action_noise}")
    if os.path.exists(a.out) and not a.overwrite:
        p.error(f"{a.out} exists (pass --overwrite to replace it)")
    t0 = time.perf_counter()
    info, stats = write_generated(
        a.out,
        a.task,
        a.episodes,
        seed=a.seed,
        image_size=a.image_size,
        chunk=a.chunk,
        max_steps=a.max_steps,
        overwrite=a.overwrite,
        progress=not a.no_progress,
        disturb=a.disturb,
        action_noise=a.action_noise,
        reference_box=a.reference_box,
        format=a.format,
    )
    for st in stats:
        print(st.summary())
    print(
        f"wrote {info['num_episodes']} episodes ({info['num_steps']} steps) to {a.out} "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
