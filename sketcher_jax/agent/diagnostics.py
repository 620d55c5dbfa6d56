"""Open-loop diagnostics of a policy on held-out episodes, with teacher forcing.

Why: a closed-loop failure can come from grounding (the sketch misses the object), from acting (the
chunk misses although the sketch is right), from the gate, or from the conversion between model and
env (normalisation, padding, chunk offsets). These numbers tell them apart (issue 14):

  action     mean absolute error of the predicted chunk against the expert's, per env action dim in
             report units (`ACTION_UNITS`: mm, deg, gripper), at action samples. The memory is the
             ground truth (history, subtask and sketch of the last plan, drawn on its reference view,
             as training shows it) and the gate is forced to act.
  reasoning  at reasoning samples, with the memory of the plans before: how often the gate reasons,
             and of the greedy reasoning decoded where it does, the parse failure rate (what the agent
             rejects), the subtask text's exact-match rate, the IoU of the sketch's first box (the
             object to move) and of its second where the ground truth has one (the object the goal is
             placed against), point / star errors (px, `data.annotate.compare_sketches`; per image axis
             for the first point and star too: on a grid layout a reasoner can find an object's column
             and miss its row), and how
             many of the decoded sketches are distinct (next to the same share of the ground truth):
             a reasoner that writes a few memorised templates whatever the image shows is ungrounded
             even when its errors look moderate.
  grounding  (`grounding_report`, also for stage-1 models) greedy answers to the stage-1 grounding and
             pointing questions (`data.corpora.stage1_samples`) on held-out frames: box IoU, box-centre
             and point errors in px. It tells whether the image pathway has formed at all.
  swap       how far the predicted chunk moves (mean abs) when the base view, the wrist view, the
             sketch (reference view + sketch arrays) or the state comes from a sample of another episode,
             with the same flow noise and every other input unchanged, next to how far the expert
             chunks of the two samples are apart. A policy that reads the images and the sketch moves
             by a large part of that spread when they change; one that copies proprio moves with the
             state only.

Inputs are built with `Policy` (`prompt`, `sketch_fields`, `batch`, `model_state` inside it), in the
model's frame, as `SketchAgent` builds them for an env rendered at the policy's image size; chunks go
back to env units with `Policy.env_actions` and the proprio state they were predicted from.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Iterator, Sequence

import jax
import numpy as np

from sketcher_jax.agent.grounding import ground_sketches, numbers
from sketcher_jax.agent.policy import Policy
from sketcher_jax.data.annotate import compare_sketches
from sketcher_jax.data.corpora import question_role, stage1_samples
from sketcher_jax.data.episodes import Episode, EpisodeReader
from sketcher_jax.data.samples import Plan, SampleBuilder, SampleConfig, resize
from sketcher_jax.sketch import Sketch, SketchError, box_iou, validate
from sketcher_jax.text import decode_generation

# Report name and scale of each env action dim: MJX's `ACTION_LAYOUT` (x, y, z in m, yaw in rad, gripper).
ACTION_UNITS: tuple[tuple[str, float], ...] = (
    ("x_mm", 1e3),
    ("y_mm", 1e3),
    ("z_mm", 1e3),
    ("yaw_deg", 180.0 / math.pi),
    ("gripper", 1.0),
)
SWAPS = ("base_view", "wrist_view", "sketch", "state")


def policy_samples(policy: Policy) -> SampleBuilder:
    """The `SampleBuilder` of the samples `policy` was trained on: its frame, sequence layout, state /
    action transform, norm stats and ablation."""
    config = SampleConfig(
        policy.horizon,
        image_size=policy.image_size,
        action_dim=policy.model.config.action_dim,
        sketch_spec=policy.sketch_spec,
        norm_mode=policy.norm_mode,
        io=policy.io,
        ablation=policy.ablation,
    )
    return SampleBuilder(policy.sequences, config, policy.norm_stats)


@dataclasses.dataclass(frozen=True)
class _Moment:
    """What the agent sees and holds at one step of an episode, in the model's frame (S x S)."""

    episode: int
    base: np.ndarray  # u8[S, S, 3]
    wrist: np.ndarray  # u8[S, S, 3]
    reference: np.ndarray  # u8[S, S, 3] view the sketch is drawn on (zeros without one)
    sketch: Sketch | None  # None: the sketch image slot is masked
    prompt: dict[str, np.ndarray]  # Policy.prompt of the memory
    state: np.ndarray  # f32[P] env proprio
    expert: np.ndarray  # f32[n, A] the expert's env actions from this step, n <= H
    target: tuple[str, Sketch] | None = None  # reasoning samples: the plan's subtask text and sketch


def _moment(
    policy: Policy,
    builder: SampleBuilder,
    ep: Episode,
    e: int,
    t: int,
    memory: Plan | None,
    first: Plan | None,
    target: Plan | None = None,
) -> _Moment:
    """Step t of episode e with the agent holding plan `memory` (None: nothing planned yet)."""
    ab, S = policy.ablation, policy.image_size
    texts = [s.text for s in ep.annotation.subtasks] if ep.annotation is not None else []
    shown = first if ab.task_level_sketch and memory is not None else memory
    has = shown is not None and ab.sketch_image  # trained without the sketch image: always masked
    base = resize(ep.base_rgb[t], S)
    return _Moment(
        episode=e,
        base=base,
        wrist=resize(ep.wrist_rgb[t], S),
        reference=resize(ep.base_rgb[shown.reference], S) if has else np.zeros_like(base),
        sketch=builder.model_sketch(ep, shown.sketch) if has else None,
        prompt=policy.prompt(
            ep.language_instruction,
            texts[: memory.subtask] if memory is not None else [],
            texts[memory.subtask] if memory is not None else None,
        ),
        state=ep.state[t],
        expert=ep.action[t : t + policy.horizon],
        target=(texts[target.subtask], builder.model_sketch(ep, target.sketch)) if target else None,
    )


def _index(episodes: Sequence[Episode] | EpisodeReader) -> list[tuple[int, list[int]]]:
    """(num_steps, annotated reasoning steps) per episode; a dataset's from its index, unread."""
    if isinstance(episodes, EpisodeReader):
        return [
            (int(e["num_steps"]), [int(t) for t in e.get("reasoning_steps", [])])
            for e in episodes.info["episodes"]
        ]
    return [(ep.num_steps, ep.annotation.reasoning_steps() if ep.annotation else []) for ep in episodes]


def _choose(rng: np.random.Generator, refs: list[tuple[int, int]], n: int) -> list[tuple[int, int]]:
    """Up to n of the (episode, step) refs, drawn without replacement, in (episode, step) order."""
    if len(refs) <= n:
        return refs
    return [refs[i] for i in np.sort(rng.choice(len(refs), n, replace=False))]


def _batches(items: list, size: int) -> Iterator[tuple[int, list, int]]:
    """(batch index, `size` items, number of real ones) over `items`; the last batch repeats its last
    item, so every call has one shape (one compilation)."""
    for b, i in enumerate(range(0, len(items), size)):
        rows = items[i : i + size]
        yield b, rows + [rows[-1]] * (size - len(rows)), len(rows)


def _inputs(policy: Policy, rows: list[_Moment]) -> dict[str, np.ndarray]:
    S = policy.image_size
    return policy.batch(
        np.stack([m.base for m in rows]),
        np.stack([m.wrist for m in rows]),
        np.stack([m.reference for m in rows]),
        np.array([m.sketch is not None for m in rows]),
        [policy.sketch_fields(m.sketch, S, S) for m in rows],
        [m.prompt for m in rows],
        np.stack([m.state for m in rows]),
    )


def _chunks(policy: Policy, moments: list[_Moment], key: jax.Array, batch_size: int) -> np.ndarray:
    """Model-space chunks f32[N, H, action_dim] with the gate forced to act. Batch b draws its flow
    noise from fold_in(key, b): two moment lists of one length get the same noise row by row."""
    out = []
    for b, rows, n in _batches(moments, batch_size):
        force = np.ones(len(rows), bool)
        cache, _, _, state = policy.decide(policy.params, _inputs(policy, rows), force)
        out.append(np.asarray(policy.act(policy.params, cache, state, jax.random.fold_in(key, b)))[:n])
    return np.concatenate(out)


def _mean(values) -> float | None:
    """Mean of the finite values, None when there are none (JSON-safe)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else None


def _axis_means(rows: list) -> list[float] | None:
    """Mean |x| and |y| error of rows f32[2] (None when there are none; JSON-safe)."""
    return np.mean(rows, axis=0).tolist() if rows else None


def _per_dim(abs_rows: np.ndarray, units) -> dict[str, float]:
    """Mean of abs differences f32[N, A] per dim, in report units."""
    return {name: float(abs_rows[:, d].mean() * s) for d, (name, s) in enumerate(units)}


def _reasoning(
    policy: Policy, moments: list[_Moment], key: jax.Array, batch_size: int, ground: bool = False
) -> dict:
    """Gate and greedy-reasoning scores at reasoning samples (see the module docstring); with `ground`,
    also of the same sketches after `grounding.ground_sketches` (what `AgentConfig.ground_sketch` acts on)."""
    bor, S = policy.model.config.bor_id, policy.image_size
    reasons, failures, exact, scores, got, truths = [], 0, [], [], [], []
    grounded: dict[str, list] = {"box_iou": [], "point": [], "star": [], "replaced": []}
    axis_errors: dict[str, list] = {"points": [], "star_points": []}  # |x|, |y| of the first of each
    boxes: tuple[list, list] = ([], [])  # IoU of the moved object's box / the reference object's, by index
    for b, rows, n in _batches(moments, batch_size):
        cache, logits, gate, _ = policy.decide(
            policy.params, _inputs(policy, rows), np.zeros(len(rows), bool)
        )
        active = np.asarray(gate) == bor
        greedy = np.zeros(len(rows), np.float32)
        tokens, lengths = policy.reason(
            policy.params, cache, logits, jax.random.fold_in(key, b), active, greedy
        )
        tokens, lengths = np.asarray(tokens), np.asarray(lengths)
        reasons.extend(active[:n])
        accepted = {}
        for i in np.flatnonzero(active[:n]):
            text, truth = rows[i].target
            try:  # the agent's acceptance test (`SketchAgent._reason`, AgentConfig.clip_sketch)
                r = decode_generation(policy.tokenizer, tokens[i, : lengths[i]])
                sketch = policy.ablation.keep(validate(r.sketch, S, S, spec=policy.sketch_spec, clip=True))
            except SketchError:
                failures += 1
                exact.append(False)
                continue
            exact.append(r.subtask == text)
            accepted[int(i)] = (r.subtask, sketch)
            scores.append(compare_sketches(sketch, truth))
            for field, errors in axis_errors.items():
                if getattr(sketch, field) and getattr(truth, field):
                    errors.append(np.abs(np.subtract(getattr(sketch, field)[0], getattr(truth, field)[0])))
            for i, truth_box in enumerate(truth.boxes[:2]):
                boxes[i].append(box_iou(sketch.boxes[i], truth_box) if len(sketch.boxes) > i else 0.0)
            got.append(repr(sketch))
            truths.append(repr(truth))
        if ground and accepted:
            views = np.stack([m.base for m in rows])
            for i, (new, replaced) in ground_sketches(policy, views, accepted).items():
                truth, sketch = rows[i].target[1], accepted[i][1]
                try:
                    sketch = policy.ablation.keep(validate(new, S, S, spec=policy.sketch_spec, clip=True))
                except SketchError:
                    replaced = 0  # the agent keeps the reasoning's sketch
                score = compare_sketches(sketch, truth)
                if truth.boxes:  # trained without boxes (`data.sketch_primitives`): nothing to score
                    grounded["box_iou"].append(
                        box_iou(sketch.boxes[0], truth.boxes[0]) if sketch.boxes else 0.0
                    )
                grounded["point"].append(score.point_error)
                grounded["star"].append(score.star_error)
                grounded["replaced"].append(replaced)
    decoded = len(exact)
    return {
        "n": len(moments),
        "gate_reason_rate": _mean(reasons),
        "decoded": decoded,
        "parse_failure_rate": failures / decoded if decoded else None,
        "subtask_exact_match": _mean(exact),
        "box_iou": _mean(boxes[0]),
        "ref_box_iou": _mean(boxes[1]),
        "point_error_px": _mean([s.point_error for s in scores]),
        "star_error_px": _mean([s.star_error for s in scores]),
        "point_error_xy_px": _axis_means(axis_errors["points"]),
        "star_error_xy_px": _axis_means(axis_errors["star_points"]),
        "distinct_sketches": len(set(got)) / len(got) if got else None,
        "distinct_truth": len(set(truths)) / len(truths) if truths else None,
        "grounded": {
            "box_iou": _mean(grounded["box_iou"]),
            "point_error_px": _mean(grounded["point"]),
            "star_error_px": _mean(grounded["star"]),
            "primitives_replaced": _mean(grounded["replaced"]),
        }
        if ground
        else None,
    }


def _swap(
    policy: Policy,
    moments: list[_Moment],
    env: np.ndarray,
    key: jax.Array,
    batch_size: int,
    rng: np.random.Generator,
    units,
) -> dict | None:
    """Chunk movement per swapped input and the expert spread over the same pairs; None with fewer
    than two episodes. `env` f32[N, H, A]: the unswapped chunks, predicted with `key`."""
    episodes = np.array([m.episode for m in moments])
    if len(set(episodes)) < 2:
        return None
    partner = [moments[rng.choice(np.flatnonzero(episodes != e))] for e in episodes]
    variants = {
        "base_view": [dataclasses.replace(m, base=p.base) for m, p in zip(moments, partner)],
        "wrist_view": [dataclasses.replace(m, wrist=p.wrist) for m, p in zip(moments, partner)],
        "sketch": [
            dataclasses.replace(m, reference=p.reference, sketch=p.sketch) for m, p in zip(moments, partner)
        ],
        "state": [dataclasses.replace(m, state=p.state) for m, p in zip(moments, partner)],
    }
    A, states = env.shape[-1], np.stack([m.state for m in moments])
    out = {"n": len(moments)}
    for name, swapped in variants.items():
        # Back to env units from the original state: what moves is the model's output, not the offset.
        moved = policy.env_actions(_chunks(policy, swapped, key, batch_size), A, states)
        out[name] = _per_dim(np.abs(moved - env).reshape(-1, A), units)
    spread = [np.abs(m.expert[: len(p.expert)] - p.expert[: len(m.expert)]) for m, p in zip(moments, partner)]
    out["expert_spread"] = _per_dim(np.concatenate(spread), units)
    return out


def sample_moments(
    policy: Policy,
    episodes: Sequence[Episode] | EpisodeReader,
    num_samples: int,
    rng: np.random.Generator,
    action_dims: int | None = None,
) -> tuple[list[_Moment], list[_Moment]]:
    """Up to `num_samples` action moments (any step, the memory of the plan in force) and reasoning
    moments (a plan's first step, the memory of the plans before, the plan as target), drawn with
    `rng`; `action_dims`: the env action dims every episode must have."""
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    index = _index(episodes)
    if not index:
        raise ValueError("the diagnostics need at least one episode")
    acts = _choose(rng, [(e, t) for e, (T, _) in enumerate(index) for t in range(T)], num_samples)
    reas = _choose(rng, [(e, t) for e, (_, steps) in enumerate(index) for t in steps], num_samples)
    builder, wanted = policy_samples(policy), set(reas)
    action, reasoning = [], []
    for e in sorted({e for e, _ in acts} | {e for e, _ in reas}):
        ep = episodes[e]
        if action_dims is not None and ep.action.shape[1] != action_dims:
            raise ValueError(f"episode {e} has {ep.action.shape[1]} action dims, expected {action_dims}")
        plans = builder.agent_plans(ep)
        first = plans[0] if plans else None
        for t in (t for i, t in acts if i == e):
            held = [p for p in plans if p.step <= t]
            action.append(_moment(policy, builder, ep, e, t, held[-1] if held else None, first))
        for i, p in enumerate(plans):
            if (e, p.step) in wanted:  # steps the policy's ablation plans nothing at are skipped
                memory = plans[i - 1] if i else None
                reasoning.append(_moment(policy, builder, ep, e, p.step, memory, first, target=p))
    return action, reasoning


def _episodes(episodes: str | os.PathLike | Sequence[Episode]) -> Sequence[Episode] | EpisodeReader:
    return EpisodeReader(episodes) if isinstance(episodes, (str, os.PathLike)) else episodes


def open_loop_report(
    policy: Policy,
    episodes: str | os.PathLike | Sequence[Episode],
    *,
    num_samples: int = 64,
    seed: int = 0,
    batch_size: int = 8,
    units: Sequence[tuple[str, float]] = ACTION_UNITS,
    ground: bool = False,
) -> dict:
    """Open-loop diagnostics (module docstring) of `policy` on held-out `episodes` (a dataset directory
    or episodes): up to `num_samples` action samples (error and swaps) and reasoning samples, drawn
    with `seed`, run `batch_size` at a time. `units`: report name and scale of each env action dim.
    `ground`: the reasoning's sketches are also scored after self-grounding (`reasoning.grounded`)."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    episodes = _episodes(episodes)
    rng = np.random.default_rng(seed)
    action, reasoning = sample_moments(policy, episodes, num_samples, rng, len(units))
    k_act, k_reason = jax.random.split(jax.random.key(seed))
    A, states = len(units), np.stack([m.state for m in action])
    env = policy.env_actions(_chunks(policy, action, k_act, batch_size), A, states)
    errors = np.concatenate([np.abs(c[: len(m.expert)] - m.expert) for c, m in zip(env, action)])
    return {
        "num_episodes": len(_index(episodes)),
        "units": [name for name, _ in units],
        "action": {"n": len(action), "mae": _per_dim(errors, units)},
        "reasoning": _reasoning(policy, reasoning, k_reason, batch_size, ground),
        "swap": _swap(policy, action, env, k_act, batch_size, rng, units),
    }


def _greedy(policy: Policy, moments: list[_Moment], key: jax.Array, batch_size: int):
    """(gate ids i32[N], greedy reasoning token lists) at `moments`, every row decoded."""
    gates, texts = [], []
    for b, rows, n in _batches(moments, batch_size):
        cache, logits, gate, _ = policy.decide(
            policy.params, _inputs(policy, rows), np.zeros(len(rows), bool)
        )
        every, greedy = np.ones(len(rows), bool), np.zeros(len(rows), np.float32)
        tokens, lengths = policy.reason(
            policy.params, cache, logits, jax.random.fold_in(key, b), every, greedy
        )
        tokens, lengths = np.asarray(tokens), np.asarray(lengths)
        gates.extend(np.asarray(gate)[:n])
        texts.extend(tokens[i, : lengths[i]].tolist() for i in range(n))
    return np.array(gates), texts


def agreement_report(
    reference: Policy,
    other: Policy,
    episodes: str | os.PathLike | Sequence[Episode],
    *,
    num_samples: int = 64,
    seed: int = 0,
    batch_size: int = 8,
) -> dict:
    """How closely `other` (the same export under `quantize="int8"`, say) reproduces `reference` at the
    held-out moments `open_loop_report` draws with `seed`: the gate's choice, the greedy reasoning
    (identical token sequences, and the share of the reference's tokens matched position by position),
    and the action chunk (mean |difference| in model space, same flow noise, next to the reference
    chunks' own spread over the samples: their mean |deviation| from the mean chunk)."""
    episodes = _episodes(episodes)
    action, reasoning = sample_moments(reference, episodes, num_samples, np.random.default_rng(seed))
    key = jax.random.key(seed)
    (g_ref, t_ref), (g_oth, t_oth) = (_greedy(p, reasoning, key, batch_size) for p in (reference, other))
    matched = sum(sum(a == b for a, b in zip(r, o)) for r, o in zip(t_ref, t_oth))
    c_ref, c_oth = (_chunks(p, action, key, batch_size) for p in (reference, other))
    return {
        "reasoning": {
            "n": len(reasoning),
            "gate_agreement": _mean(g_ref == g_oth),
            "identical": _mean([r == o for r, o in zip(t_ref, t_oth)]),
            "token_agreement": matched / max(sum(map(len, t_ref)), 1),
        },
        "action": {
            "n": len(action),
            "chunk_mae": float(np.abs(c_ref - c_oth).mean()),
            "chunk_spread": float(np.abs(c_ref - c_ref.mean(axis=0)).mean()),
        },
    }


def grounding_report(
    policy: Policy,
    episodes: str | os.PathLike | Sequence[Episode],
    *,
    num_samples: int = 64,
    seed: int = 0,
    batch_size: int = 8,
) -> dict:
    """Greedy answers to up to `num_samples` stage-1 grounding ("[x1, y1, x2, y2]") and pointing ("(x,
    y)") questions on `episodes`, asked as training asks them (the keyframe in image slot 0, the other
    slots masked), scored against the ground truth in the model's frame: {"grounding": {n, box_iou,
    centre_error_px, unparsed}, "pointing": {n, point_error_px, unparsed}, "by_role": {role: {n,
    error_px, unparsed}}}, the roles being `data.corpora.QUESTION_ROLES` (object / reference box by
    centre error, grasp / goal point). An answer without the right count of numbers (or a gate that does
    not reason) counts as unparsed."""
    if num_samples < 1 or batch_size < 1:
        raise ValueError(f"num_samples and batch_size must be >= 1, got {num_samples}, {batch_size}")
    episodes = _episodes(episodes)
    S = policy.image_size
    questions = [
        q
        for e in range(len(episodes))
        for q in stage1_samples(episodes[e], image_size=S)
        if q.kind in ("grounding", "pointing")
    ]
    if not questions:
        raise ValueError("grounding_report needs annotated episodes with a sketch box or point")
    rng = np.random.default_rng(seed)
    questions = [questions[i] for i in np.sort(rng.permutation(len(questions))[:num_samples])]
    scores: dict[str, dict[str, list]] = {k: {"score": [], "error": []} for k in ("grounding", "pointing")}
    by_role: dict[str, list] = {}
    for _, rows, n in _batches(questions, batch_size):
        images = np.stack([resize(np.asarray(q.images[0]), S) for q in rows])
        answers = policy.answer(images, [q.prompt for q in rows], np.ones(len(rows), bool))
        for i, q in enumerate(rows[:n]):
            truth = numbers(q.target)
            got = numbers(answers[i]) if answers[i] is not None else []
            ok = len(got) == len(truth)
            if q.kind == "grounding":
                centre = lambda v: np.array([(v[0] + v[2]) / 2, (v[1] + v[3]) / 2])  # noqa: E731
                scores["grounding"]["score"].append(box_iou(got, truth) if ok else 0.0)
                err = np.abs(centre(got) - centre(truth)).mean() if ok else np.nan
            else:
                err = np.abs(np.subtract(got, truth)).mean() if ok else np.nan
            scores[q.kind]["error"].append(err)
            by_role.setdefault(question_role(q.prompt) or q.kind, []).append(err)
    out = {}
    for kind, metric in (("grounding", "centre_error_px"), ("pointing", "point_error_px")):
        e = _error_summary(scores[kind]["error"])
        out[kind] = {"n": e["n"], metric: e["error_px"], "unparsed": e["unparsed"]}
        if kind == "grounding":
            out[kind]["box_iou"] = _mean(scores[kind]["score"])
    out["by_role"] = {role: _error_summary(errors) for role, errors in by_role.items()}
    return out


def _error_summary(errors: list[float]) -> dict:
    """{n, error_px (mean of the parsed), unparsed (NaN entries)} of a list of errors."""
    return {
        "n": len(errors),
        "error_px": _mean(errors),
        "unparsed": int(np.isnan(np.asarray(errors, np.float64)).sum()),
    }


def format_grounding(d: dict) -> str:
    """`grounding_report`'s dict as one line."""
    g, p = d["grounding"], d["pointing"]

    def num(v) -> str:
        return "-" if v is None else f"{v:.2f}"

    return (
        f"grounding (stage-1 questions, greedy): {g['n']} boxes, IoU {num(g.get('box_iou'))}, centre error "
        f"{num(g['centre_error_px'])} px, {g['unparsed']} unparsed; {p['n']} points, error "
        f"{num(p['point_error_px'])} px, {p['unparsed']} unparsed; by question: "
        + ", ".join(f"{role} {num(r['error_px'])} px ({r['n']})" for role, r in d.get("by_role", {}).items())
    )


def format_report(d: dict) -> str:
    """`open_loop_report`'s dict as a table (printed with every evaluation)."""

    def num(v, width: int = 9, digits: int = 2) -> str:
        return f"{'-':>{width}}" if v is None else f"{v:>{width}.{digits}f}"

    units = d["units"]
    rows = [("chunk error", d["action"]["mae"])]
    if d["swap"] is not None:
        rows += [(f"swap {name.replace('_', ' ')}", d["swap"][name]) for name in SWAPS]
        rows.append(("expert spread", d["swap"]["expert_spread"]))
    swap_n = d["swap"]["n"] if d["swap"] is not None else 0
    lines = [
        f"open loop, teacher forcing, {d['num_episodes']} episodes: {d['action']['n']} action samples "
        f"(chunk error = mean abs vs the expert; swaps move the chunk, mean abs over {swap_n} pairs)",
        f"{'':<18}" + "".join(f"{u:>9}" for u in units),
        *(f"{name:<18}" + "".join(num(v[u]) for u in units) for name, v in rows),
    ]

    def _xy(v) -> str:  # per-axis errors, when the report has them
        return "" if v is None else f" (x {v[0]:.1f}, y {v[1]:.1f})"

    r = d["reasoning"]
    ref = f"reference box IoU {num(r['ref_box_iou'], 0)}, " if r.get("ref_box_iou") is not None else ""
    lines.append(
        f"reasoning: {r['n']} samples, gate reasons {num(r['gate_reason_rate'], 0)}; "
        f"{r['decoded']} decoded: parse failures {num(r['parse_failure_rate'], 0)}, "
        f"subtask exact {num(r['subtask_exact_match'], 0)}, box IoU {num(r['box_iou'], 0)}, {ref}"
        f"point error {num(r['point_error_px'], 0, 1)} px{_xy(r.get('point_error_xy_px'))}, "
        f"star error {num(r['star_error_px'], 0, 1)} px{_xy(r.get('star_error_xy_px'))}, "
        f"distinct sketches {num(r.get('distinct_sketches'), 0)} "
        f"(ground truth {num(r.get('distinct_truth'), 0)})"
    )
    if (g := r.get("grounded")) is not None:
        lines.append(
            f"grounded sketches (--ground-sketch): box IoU {num(g['box_iou'], 0)}, point error "
            f"{num(g['point_error_px'], 0, 1)} px, star error {num(g['star_error_px'], 0, 1)} px, "
            f"{num(g['primitives_replaced'], 0, 1)} primitives replaced per sketch"
        )
    if (q := d.get("agreement")) is not None:
        lines.append(format_agreement(q))
    return "\n".join(lines)


def format_agreement(d: dict, name: str = "int8 weights") -> str:
    """`agreement_report`'s dict as one line."""
    r, a = d["reasoning"], d["action"]
    return (
        f"{name} vs float: gate {r['gate_agreement']:.3f}, reasoning identical {r['identical']:.3f} "
        f"(tokens {r['token_agreement']:.3f}) over {r['n']} samples; chunk |difference| "
        f"{a['chunk_mae']:.4f} against a spread of {a['chunk_spread']:.4f} over {a['n']} samples (model "
        "space)"
    )
