"""Agreement of the automatic annotation (`annotate`) with ground-truth annotations.

    python -m sketcher_jax.data.agreement --task stack_blocks --episodes 8 [--image-size 64] [--seed 0]

generates expert episodes in MJX (as `mjx_envs.generate` does, with the same ground-truth annotation)
and, per step, the ego camera's segmentation masks of every object; `annotate` then sees only what it
would see on real data (the actions' gripper command and the object masks) and its subtasks and
sketches are scored against the simulator's:

  boundary_recall   share of GT subtask starts that an automatic subtask starts within `--tol` steps of
  boundary_error    mean |start difference| of subtasks paired in order (steps)
  count_match       share of episodes with as many automatic subtasks as GT ones
  box_iou           mean IoU of the automatic box (visible-mask box at the segment's first visible step)
                    with the GT box (projected 3-D box of the object at the subtask start); a GT
                    sketch's second box (the object the goal is placed against, which annotation from
                    the gripper and the masks cannot tell) is left out of the comparison
  point_error       mean distance of the grasp points (px); star_error: of the goal stars (px)

`episode_agreement` / `summarise` / `format_report` work on any episodes with GT annotations and
masks or boxes (the tests use synthetic ones).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import zlib
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from sketcher_jax.data.annotate import GripperConfig, ObjectInfo, annotate, compare_annotations
from sketcher_jax.data.episodes import Annotation, Episode
from sketcher_jax.sketch import parse

METRICS = ("boundary_recall", "boundary_error", "count_match", "box_iou", "point_error", "star_error")


def boundary_recall(auto: Annotation, gt: Annotation, tol: int) -> float:
    """Share of GT subtask starts with an automatic subtask start within `tol` steps."""
    starts = np.array([s.start for s in auto.subtasks])
    if not gt.subtasks:
        return float("nan")
    if not len(starts):
        return 0.0
    return float(np.mean([np.min(np.abs(starts - g.start)) <= tol for g in gt.subtasks]))


def episode_agreement(
    episode: Episode,
    objects: Sequence[ObjectInfo],
    *,
    masks: np.ndarray | None = None,
    boxes: np.ndarray | None = None,
    gripper: GripperConfig | None = None,
    tol: int = 2,
    seed: int = 0,
) -> dict[str, float]:
    """Annotates `episode` (ignoring its annotation) and scores the result against its annotation."""
    if episode.annotation is None:
        raise ValueError("episode_agreement needs an episode with a ground-truth annotation")
    gripper = GripperConfig() if gripper is None else gripper
    auto = annotate(
        episode.replace(annotation=None), objects, masks=masks, boxes=boxes, gripper=gripper, seed=seed
    )
    row = compare_annotations(auto, _moved_object_boxes(episode.annotation))
    row["boundary_recall"] = boundary_recall(auto, episode.annotation, tol)
    row["count_match"] = float(row["num_subtasks_diff"] == 0)
    return row


def _moved_object_boxes(ann: Annotation) -> Annotation:
    """`ann` with each subtask's sketch cut to its first box (the moved object's; see `box_iou` above)."""

    def first_box(sub):
        sk = parse(sub.sketch)
        return dataclasses.replace(sub, sketch=dataclasses.replace(sk, boxes=sk.boxes[:1]).to_json())

    return dataclasses.replace(ann, subtasks=tuple(map(first_box, ann.subtasks)))


def summarise(rows: Sequence[dict[str, float]]) -> dict[str, float]:
    """Mean of every metric over episodes (NaNs skipped) and the episode count."""
    out: dict[str, float] = {"episodes": float(len(rows))}
    for m in METRICS:
        v = np.array([r[m] for r in rows], np.float64)
        out[m] = float(np.nanmean(v)) if len(v) and not np.all(np.isnan(v)) else float("nan")
    return out


def format_report(summaries: dict[str, dict[str, float]], tol: int) -> str:
    """A markdown table, one row per task."""
    head = ["task", "episodes", f"boundary recall (+-{tol})", "boundary err (steps)", "count match"]
    head += ["box IoU", "point err (px)", "star err (px)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task, s in summaries.items():
        vals = [task, f"{int(s['episodes'])}", f"{s['boundary_recall']:.3f}", f"{s['boundary_error']:.2f}"]
        vals += [
            f"{s['count_match']:.3f}",
            f"{s['box_iou']:.3f}",
            f"{s['point_error']:.2f}",
            f"{s['star_error']:.2f}",
        ]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines)


# -- MJX episodes with object masks -------------------------------------------------------------------


def mjx_episodes_with_masks(
    task: str, num_episodes: int, *, seed: int = 0, image_size: int = 64, chunk: int = 8
) -> Iterator[tuple[Episode, np.ndarray, list[ObjectInfo]]]:
    """(episode with the GT annotation of `mjx_envs.generate`, ego masks bool[T, K, H, W], objects).

    Rolls out like `mjx_envs.generate.iter_episodes` (same keys, same cut, same ground truth via its
    `_build_episode`), recording the ego camera's segmentation as well."""
    import jax
    import jax.numpy as jnp

    from mjx_envs import generate

    env, _, reset, step = generate.rollout_fns(task, image_size, masks=True)
    objects = generate._objects(env)
    chunk = min(chunk, num_episodes)
    for c0 in range(0, num_episodes, chunk):
        n = min(chunk, num_episodes - c0)
        keys = generate._episode_keys(seed, task, c0, n)
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], chunk - n, axis=0)])
        state, es = reset(keys)
        records = []
        for t in range(env.task.max_steps):
            state, es, rec = step(state, es)
            records.append(rec)
            succ, failed = np.asarray(state.info["success_step"]), np.asarray(state.info["failed"])
            if np.all(failed | ((succ >= 0) & (t >= succ + generate.SETTLE_STEPS))):
                break
        rec = {k: np.stack([np.asarray(r[k]) for r in records], axis=1) for k in records[0]}
        tvars_all = jax.tree.map(np.asarray, state.info["task"])
        nframes = rec["subtask"].shape[1]
        for b in range(n):
            i = c0 + b
            j = int(succ[b])
            if j < 0 or j >= nframes:
                continue
            T = min(j + 1 + generate.SETTLE_STEPS, nframes)
            if np.any(rec["failed"][b, :T]):
                continue
            ep_rng = np.random.default_rng([seed, zlib.crc32(task.encode()), i])
            tvars = jax.tree.map(lambda x, b=b: x[b], tvars_all)
            ep = generate._build_episode(env, rec, b, T, tvars, ep_rng)
            if ep is not None:
                yield ep, rec["masks"][b, :T], objects


MJX_GRIPPER = GripperConfig(index=-1, threshold=0.5)  # the expert commands 0 (open) / 1 (closed)


def mjx_agreement(
    task: str, num_episodes: int, *, seed: int = 0, image_size: int = 64, chunk: int = 8, tol: int = 2
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    rows = [
        episode_agreement(ep, objects, masks=masks, gripper=MJX_GRIPPER, tol=tol, seed=seed)
        for ep, masks, objects in mjx_episodes_with_masks(
            task, num_episodes, seed=seed, image_size=image_size, chunk=chunk
        )
    ]
    return summarise(rows), rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Agreement of automatic annotation with MJX ground truth")
    p.add_argument("--task", action="append", required=True, help="repeatable")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--chunk", type=int, default=8, help="envs per compiled batch (CPU: keep <= 32)")
    p.add_argument("--tol", type=int, default=2, help="boundary tolerance in steps")
    a = p.parse_args(argv)
    summaries = {}
    for task in a.task:
        t0 = time.perf_counter()
        summaries[task], _ = mjx_agreement(
            task, a.episodes, seed=a.seed, image_size=a.image_size, chunk=a.chunk, tol=a.tol
        )
        print(
            f"{task}: {int(summaries[task]['episodes'])} episodes in {time.perf_counter() - t0:.0f} s",
            file=sys.stderr,
        )
    print(format_report(summaries, a.tol))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
