"""Automatic annotation of episodes without simulator ground truth (the paper's pipeline).

1. Subtask boundaries from gripper transitions: the gripper command dim of the action is binarised
   (`closed = a[:, index] > threshold`, or `<` with `closed_above=False`), runs shorter than
   `min_run` steps are debounced away, and a subtask ends at each release (closed -> open, the
   releasing step included); with `split="both"` grasps (open -> closed) also split. A trailing
   segment without any grasp is merged into the previous subtask.
2. Target object per subtask: the object whose centroid moves most between the segment's first and
   last step, from per-step object masks bool[T, K, H, W] or boxes f32[T, K, 4] (NaN = not visible)
   in base-camera pixels.
3. Sketch: the target's box at the segment start + a start (grasp) point at its centroid + an end
   (goal) star point at its final centroid + an arrow between them (its ends coincide with the
   points, so `to_arrays` anchors them). Integer pixels, clipped to the image.
4. Reasoning from templates with several paraphrases each, chosen by a seeded RNG and grounded in
   the object names/colours the caller gives: temporal (recall the instruction, summarise the scene,
   name the last completed subtask, justify the next) and spatial (why these primitives).

`compare_sketches` scores an automatic sketch against a ground-truth one (box IoU, point error).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from sketcher_jax.data.episodes import Annotation, Episode, Subtask
from sketcher_jax.sketch import Sketch, box_iou, validate


@dataclasses.dataclass(frozen=True)
class ObjectInfo:
    """How the reasoning names an object: "red cube" = colour + name (colour may be empty)."""

    name: str
    color: str = ""

    @property
    def label(self) -> str:
        return f"{self.color} {self.name}".strip()


@dataclasses.dataclass(frozen=True)
class GripperConfig:
    """Which action dim is the gripper command and how to binarise it."""

    index: int = -1
    threshold: float = 0.0
    closed_above: bool = True
    min_run: int = 2
    split: str = "release"  # "release" or "both"


# -- 1. boundaries ------------------------------------------------------------------------------------


def gripper_closed(actions: np.ndarray, cfg: GripperConfig = GripperConfig()) -> np.ndarray:
    """bool[T] closed command per step, with runs shorter than `cfg.min_run` flipped to their neighbours."""
    g = np.asarray(actions, np.float64)[:, cfg.index]
    closed = g > cfg.threshold if cfg.closed_above else g < cfg.threshold
    closed = closed.copy()
    if cfg.min_run > 1 and len(closed):
        changed = True
        while changed:  # flip the shortest interior run below min_run until none is left
            changed = False
            edges = np.flatnonzero(np.diff(closed.astype(np.int8))) + 1
            starts = np.concatenate([[0], edges])
            ends = np.concatenate([edges, [len(closed)]])
            lengths = ends - starts
            interior = (starts > 0) & (ends < len(closed))
            short = np.flatnonzero(interior & (lengths < cfg.min_run))
            if len(short):
                k = short[np.argmin(lengths[short])]
                closed[starts[k] : ends[k]] = ~closed[starts[k]]
                changed = True
    return closed


def segment_by_gripper(actions: np.ndarray, cfg: GripperConfig = GripperConfig()) -> list[tuple[int, int]]:
    """Subtask step ranges [(start, end)) covering [0, T), split at gripper transitions (see module doc)."""
    closed = gripper_closed(actions, cfg)
    T = len(closed)
    if cfg.split not in ("release", "both"):
        raise ValueError(f"split must be 'release' or 'both', got {cfg.split!r}")
    diff = np.diff(closed.astype(np.int8))
    releases = np.flatnonzero(diff < 0) + 1  # first open step after a closed run
    cuts = {int(r) + 1 for r in releases}  # the releasing step ends its subtask
    if cfg.split == "both":
        cuts |= {int(g) for g in np.flatnonzero(diff > 0) + 1}  # first closed step starts a subtask
    cuts = sorted(c for c in cuts if 0 < c < T)
    bounds = [0, *cuts, T]
    segs = [(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]
    if len(segs) > 1 and not closed[segs[-1][0] : segs[-1][1]].any() and cfg.split == "release":
        segs[-2:] = [(segs[-2][0], segs[-1][1])]  # trailing retreat without a grasp
    return segs


# -- 2. target object ---------------------------------------------------------------------------------


def boxes_from_masks(masks: np.ndarray) -> np.ndarray:
    """f32[T, K, 4] boxes (x1, y1, x2, y2; x2/y2 exclusive) of bool masks [T, K, H, W]; NaN if empty."""
    masks = np.asarray(masks, bool)
    T, K = masks.shape[:2]
    out = np.full((T, K, 4), np.nan, np.float32)
    rows, cols = masks.any(-1), masks.any(-2)  # [T, K, H], [T, K, W]
    for t in range(T):
        for k in range(K):
            ys, xs = np.flatnonzero(rows[t, k]), np.flatnonzero(cols[t, k])
            if len(ys):
                out[t, k] = (xs[0], ys[0], xs[-1] + 1, ys[-1] + 1)
    return out


def centroids(masks: np.ndarray | None = None, boxes: np.ndarray | None = None) -> np.ndarray:
    """f32[T, K, 2] centroids (x, y) from masks (mean of pixel centres) or boxes (centre); NaN if absent."""
    if (masks is None) == (boxes is None):
        raise ValueError("give exactly one of masks or boxes")
    if boxes is not None:
        b = np.asarray(boxes, np.float32)
        return np.stack([(b[..., 0] + b[..., 2]) / 2, (b[..., 1] + b[..., 3]) / 2], -1)
    m = np.asarray(masks, np.float32)
    H, W = m.shape[-2:]
    area = m.sum((-2, -1))
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = (m.sum(-2) * (np.arange(W) + 0.5)).sum(-1) / area
        cy = (m.sum(-1) * (np.arange(H) + 0.5)).sum(-1) / area
    return np.stack([cx, cy], -1).astype(np.float32)


def _first_valid(c: np.ndarray, steps: range) -> int | None:
    return next((t for t in steps if np.all(np.isfinite(c[t]))), None)


def moved_object(cents: np.ndarray, start: int, end: int) -> tuple[int, float]:
    """(object index, displacement px) of the object whose centroid moves most over steps [start, end)."""
    best, best_d = -1, -1.0
    for k in range(cents.shape[1]):
        c = cents[:, k]
        a, b = _first_valid(c, range(start, end)), _first_valid(c, range(end - 1, start - 1, -1))
        if a is None or b is None:
            continue
        d = float(np.hypot(*(c[b] - c[a])))
        if d > best_d:
            best, best_d = k, d
    if best < 0:
        raise ValueError(f"no object is visible in steps [{start}, {end})")
    return best, best_d


# -- 3. sketch ----------------------------------------------------------------------------------------


def make_sketch(box: Sequence[float], start: Sequence[float], goal: Sequence[float], width: int, height: int):
    """Box + grasp point + goal star + anchored arrow, rounded to integer pixels and clipped to the image."""
    r = lambda v, hi: float(min(max(round(float(v)), 0), hi))  # noqa: E731
    x1, y1, x2, y2 = r(box[0], width), r(box[1], height), r(box[2], width), r(box[3], height)
    x2, y2 = max(x2, min(x1 + 1, width)), max(y2, min(y1 + 1, height))
    if x2 <= x1:
        x1 = x2 - 1
    if y2 <= y1:
        y1 = y2 - 1
    p = (r(start[0], width), r(start[1], height))
    q = (r(goal[0], width), r(goal[1], height))
    sk = Sketch(boxes=((x1, y1, x2, y2),), points=(p,), star_points=(q,), arrows=((*p, *q),))
    return validate(sk, width, height)


# -- 4. reasoning text --------------------------------------------------------------------------------

RECALL_TEMPLATES = (
    "The task is to {instruction}.",
    "My instruction is to {instruction}.",
    "I was asked to {instruction}.",
)
SCENE_TEMPLATES = (
    "I can see {objects} on the table.",
    "The scene contains {objects}.",
    "In front of me there are {objects}.",
)
DONE_NONE_TEMPLATES = (
    "Nothing has been done yet.",
    "I have not completed any subtask so far.",
    "This is the beginning of the task.",
)
DONE_TEMPLATES = (
    "I have just finished: {last}.",
    "The last completed subtask was to {last}.",
    "I already managed to {last}.",
)
_NEXT = (
    "Next I should {next}, because the {target} is the object that has to move now.",
    "So the next step is to {next}, since the {target} still needs to be moved.",
    "Now I will {next}; moving the {target} is what the task requires next.",
)
_SPATIAL = (
    "The box marks the {target} in the {region} of the image, the dot is where to grasp it, and the arrow "
    "shows the motion {goal_region}, ending at the star.",
    "I outline the {target} with a box, put a point on its grasp location and draw an arrow from there "
    "{goal_region}; the star marks the goal.",
    "The {target} is in the {region}; a point shows the grasp and the arrow the motion {goal_region}, with a "
    "star where it must end up.",
)
_SUBTASK = (
    "move the {target} {goal}",
    "pick up the {target} and place it {goal}",
    "put the {target} {goal}",
)


def region_name(x: float, y: float, width: int, height: int) -> str:
    """'top left', 'middle right', 'centre', ...: the image third that (x, y) falls in."""
    h = "left" if x < width / 3 else "right" if x > 2 * width / 3 else "centre"
    v = "top" if y < height / 3 else "bottom" if y > 2 * height / 3 else "middle"
    return "centre" if (v, h) == ("middle", "centre") else f"{v} {h}"


def _goal_phrase(goal, boxes_end, target: int, objects: Sequence[ObjectInfo], width: int, height: int) -> str:
    """'into the blue bowl' if the goal lies in another object's box, 'next to the ...' if near one,
    else 'to the <region> of the table'."""
    best, best_d = None, np.inf
    for k, b in enumerate(boxes_end):
        if k == target or not np.all(np.isfinite(b)):
            continue
        if b[0] <= goal[0] <= b[2] and b[1] <= goal[1] <= b[3]:
            return f"onto the {objects[k].label}"
        d = np.hypot(goal[0] - (b[0] + b[2]) / 2, goal[1] - (b[1] + b[3]) / 2)
        if d < best_d:
            best, best_d = k, d
    if best is not None and best_d < 0.25 * max(width, height):
        return f"next to the {objects[best].label}"
    return f"to the {region_name(goal[0], goal[1], width, height)} of the table"


def scene_list(objects: Sequence[ObjectInfo]) -> str:
    labels = [f"a {o.label}" for o in objects]
    if len(labels) <= 1:
        return "".join(labels) or "nothing"
    return ", ".join(labels[:-1]) + " and " + labels[-1]


# -- the annotator ------------------------------------------------------------------------------------


def annotate(
    episode: Episode,
    objects: Sequence[ObjectInfo],
    *,
    masks: np.ndarray | None = None,
    boxes: np.ndarray | None = None,
    gripper: GripperConfig = GripperConfig(),
    subtask_texts: Sequence[str] | None = None,
    scene_changes: Sequence[int] = (),
    seed: int = 0,
) -> Annotation:
    """The automatic `Annotation` of `episode` (see the module docstring).

    Args:
      objects: names/colours of the K tracked objects, in mask/box order.
      masks / boxes: bool[T, K, H, W] or f32[T, K, 4] per step, in base-camera pixels (exactly one).
      subtask_texts: optional subtask texts (one per detected segment) instead of the template ones.
      scene_changes: steps to re-plan at (kept in the annotation).
      seed: picks the paraphrases (deterministic for a seed).
    """
    rng = np.random.default_rng(seed)
    H, W = episode.base_rgb.shape[1:3]
    if boxes is None:
        if masks is None:
            raise ValueError("give masks or boxes of the objects")
        boxes = boxes_from_masks(masks)
        cents = centroids(masks=masks)
    else:
        boxes = np.asarray(boxes, np.float32)
        cents = centroids(boxes=boxes)
    if boxes.shape[1] != len(objects):
        raise ValueError(f"{boxes.shape[1]} tracked objects but {len(objects)} ObjectInfos")
    segs = segment_by_gripper(episode.action, gripper)
    if subtask_texts is not None and len(subtask_texts) != len(segs):
        raise ValueError(f"{len(subtask_texts)} subtask texts for {len(segs)} detected segments")
    instruction = episode.language_instruction.strip().rstrip(".")
    pick = lambda options: options[int(rng.integers(len(options)))]  # noqa: E731
    subtasks, last = [], None
    for i, (start, end) in enumerate(segs):
        k, _ = moved_object(cents, start, end)
        t0 = _first_valid(cents[:, k], range(start, end))
        t1 = _first_valid(cents[:, k], range(end - 1, start - 1, -1))
        sketch = make_sketch(boxes[t0, k], cents[t0, k], cents[t1, k], W, H)
        target = objects[k].label
        goal = _goal_phrase(cents[t1, k], boxes[t1], k, objects, W, H)
        text = (
            subtask_texts[i] if subtask_texts is not None else pick(_SUBTASK).format(target=target, goal=goal)
        )
        temporal = " ".join(
            [
                pick(RECALL_TEMPLATES).format(instruction=instruction),
                pick(SCENE_TEMPLATES).format(objects=scene_list(objects)),
                pick(DONE_NONE_TEMPLATES) if last is None else pick(DONE_TEMPLATES).format(last=last),
                pick(_NEXT).format(next=text, target=target),
            ]
        )
        region = region_name(*cents[t0, k], W, H)
        spatial = pick(_SPATIAL).format(target=target, region=region, goal_region=goal)
        subtasks.append(
            Subtask(start, end, text, sketch.to_json(), temporal=temporal, spatial=spatial, keyframe=t0)
        )
        last = text
    return Annotation(subtasks=tuple(subtasks), scene_changes=tuple(scene_changes))


# -- evaluation ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SketchComparison:
    """Automatic vs ground-truth sketch: mean IoU of greedily matched boxes (0 for unmatched ones),
    mean pixel distance of matched points / star points (NaN if either has none), count match."""

    box_iou: float
    point_error: float
    star_error: float
    same_counts: bool


def _greedy(score: np.ndarray, maximise: bool) -> list[tuple[int, int]]:
    pairs, s = [], score.astype(np.float64).copy()
    for _ in range(min(s.shape)):
        idx = np.nanargmax(s) if maximise else np.nanargmin(s)
        i, j = np.unravel_index(idx, s.shape)
        pairs.append((int(i), int(j)))
        s[i, :], s[:, j] = np.nan, np.nan
        if np.all(np.isnan(s)):
            break
    return pairs


def _point_error(a, b) -> float:
    if not a or not b:
        return float("nan")
    d = np.hypot(*(np.asarray(a)[:, None, :] - np.asarray(b)[None, :, :]).transpose(2, 0, 1))
    return float(np.mean([d[i, j] for i, j in _greedy(d, maximise=False)]))


def compare_sketches(auto: Sketch, gt: Sketch) -> SketchComparison:
    """Scores `auto` against `gt` (see `SketchComparison`)."""
    if auto.boxes and gt.boxes:
        iou = np.array([[box_iou(a, b) for b in gt.boxes] for a in auto.boxes])
        matched = [iou[i, j] for i, j in _greedy(iou, maximise=True)]
        mean_iou = float(np.sum(matched) / max(len(auto.boxes), len(gt.boxes)))
    else:
        mean_iou = 1.0 if not auto.boxes and not gt.boxes else 0.0
    return SketchComparison(
        box_iou=mean_iou,
        point_error=_point_error(auto.points, gt.points),
        star_error=_point_error(auto.star_points, gt.star_points),
        same_counts=auto.counts() == gt.counts(),
    )


def compare_annotations(auto: Annotation, gt: Annotation) -> dict[str, float]:
    """Boundary error (mean |start difference| over subtasks paired in order), subtask count difference
    and the mean `compare_sketches` scores over the paired subtasks."""
    from sketcher_jax.sketch import parse

    n = min(len(auto.subtasks), len(gt.subtasks))
    scores = [compare_sketches(parse(a.sketch), parse(g.sketch)) for a, g in zip(auto.subtasks, gt.subtasks)]
    nanmean = lambda v: float(np.nanmean(v)) if len(v) and not np.all(np.isnan(v)) else float("nan")  # noqa: E731
    return {
        "num_subtasks_diff": float(len(auto.subtasks) - len(gt.subtasks)),
        "boundary_error": nanmean(
            [abs(a.start - g.start) for a, g in zip(auto.subtasks[:n], gt.subtasks[:n])]
        ),
        "box_iou": nanmean([s.box_iou for s in scores]),
        "point_error": nanmean([s.point_error for s in scores]),
        "star_error": nanmean([s.star_error for s in scores]),
    }
