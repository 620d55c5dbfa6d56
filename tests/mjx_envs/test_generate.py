"""mjx_envs.generate on CPU: shapes, GT annotation, determinism, CLI dataset, builtin dataset cache.

Kept fast: one task (place_a2b_left, ~40 steps), 2 episodes, 32 px, chunk 2, so the batched
record-and-step function compiles once per process and every later rollout takes about a second
(`reference_box` episodes are rebuilt from a replay through it, not rolled out with a compile of their own).
"""

import dataclasses
import os
import zlib

import jax
import numpy as np
import pytest

import mjx_envs
from mjx_envs import expert, generate, sketch_gt
from mjx_envs.env import ACTION_DIM, PROPRIO_DIM, batched_physics, batched_views
from sketcher_jax.data import EpisodeReader, SampleBuilder, SampleConfig, read_info
from sketcher_jax.sketch import box_iou, parse, validate
from sketcher_jax.text import SequenceBuilder, Tokenizer, parse_reasoning

TASK, N, SIZE, CHUNK, SEED = "place_a2b_left", 2, 32, 2, 3
KW = dict(seed=SEED, image_size=SIZE, chunk=CHUNK, progress=False)
ARRAYS = ("base_rgb", "wrist_rgb", "state", "action")


@pytest.fixture(scope="module")
def episodes():
    eps = generate.generate_episodes(TASK, N, **KW)
    assert len(eps) == N, "the expert should solve every seed of place_a2b_left"
    return eps


def _same(a, b):
    for k in ARRAYS:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    assert a.language_instruction == b.language_instruction
    assert a.annotation == b.annotation


def test_shapes_annotation_sketches_and_text(episodes):
    env = mjx_envs.make(TASK)
    for ep in episodes:
        T = ep.num_steps
        assert SIZE < T <= env.task.max_steps
        assert ep.base_rgb.shape == ep.wrist_rgb.shape == (T, SIZE, SIZE, 3)
        assert ep.base_rgb.dtype == ep.wrist_rgb.dtype == np.uint8
        assert ep.base_rgb.std() > 5 and ep.wrist_rgb.std() > 5  # rendered, not blank
        assert ep.state.shape == (T, PROPRIO_DIM) and ep.action.shape == (T, ACTION_DIM)
        assert np.all(np.isfinite(ep.state)) and np.all(np.isfinite(ep.action))
        assert ep.action[:, 4].max() == 1.0 and ep.action[-1, 4] == 0.0  # grasped, then released
        assert ep.language_instruction.strip()
        subs = ep.annotation.subtasks
        assert len(subs) == env.task.num_subtasks
        assert subs[0].start == 0 and subs[-1].end == T
        assert all(a.end == b.start for a, b in zip(subs, subs[1:]))
        ep.annotation.check(T)
        for s in subs:
            assert s.text.startswith("place the ") and "to the left of the" in s.text
            assert s.temporal.strip() and s.spatial.strip()
            assert ep.language_instruction in s.temporal and s.text in s.temporal
            assert not any(f" {w} a " in f" {s.temporal} {s.spatial} " for w in ("the", "a", "an"))
            sk = validate(parse(s.sketch), SIZE, SIZE)
            # one box (the moved block): the reference box is off by default
            assert len(sk.boxes) == len(sk.points) == len(sk.star_points) == len(sk.arrows) == 1
            (x1, y1, x2, y2), (px, py) = sk.boxes[0], sk.points[0]
            assert x1 <= px <= x2 and y1 <= py <= y2  # grasp point on the target's box
            assert sk.arrows[0] == (*sk.points[0], *sk.star_points[0])
            assert all(float(v).is_integer() for v in sk.boxes[0] + sk.points[0] + sk.star_points[0])
            colour, ref = (
                s.text.split()[2],
                s.text.split()[-2],
            )  # "place the <colour> block ... the <ref> block"
            assert colour in s.spatial
            assert not any(t.format(ref=f"{ref} block") in s.spatial for t in generate._REFERENCE)
    assert not np.array_equal(episodes[0].base_rgb[0], episodes[1].base_rgb[0])  # different seeds


@pytest.fixture(scope="module")
def replay():
    """The episodes' keys replayed through the cached compiled step: (env, records [N, steps, ...] as
    `iter_episodes` stacks them, success steps, task variables, a `reference_box` env, and its GT records
    of the same states), the latter from a jit of `gt_arrays` alone instead of a second rollout compile."""
    env, _, reset, step = generate.rollout_fns(TASK, SIZE)
    ref_env = generate.rollout_fns(TASK, SIZE, reference_box=True)[0]  # built, never compiled
    assert ref_env.config.reference_box and not env.config.reference_box
    ref_gt = jax.jit(jax.vmap(lambda s: sketch_gt.gt_arrays(ref_env, s)))
    state, es = reset(generate._episode_keys(SEED, TASK, 0, N))
    recs, refs = [], []
    for _ in range(env.task.max_steps):
        refs.append({f"gt_{k}": v for k, v in ref_gt(state).items() if k != "subtask"})
        state, es, rec = step(state, es)
        recs.append(rec)
    stack = lambda rs: {k: np.stack([np.asarray(r[k]) for r in rs], axis=1) for k in rs[0]}  # noqa: E731
    tvars = jax.tree.map(np.asarray, state.info["task"])
    return env, stack(recs), np.asarray(state.info["success_step"]), tvars, ref_env, stack(refs)


def test_boundaries_and_sketch_match_the_env(episodes, replay):
    """Replays the same keys through the cached compiled step: subtask starts = the env's subtask index
    changes, the episode ends SETTLE_STEPS after success, the sketch is the GT at the subtask start."""
    env, rec, succ, _, _, _ = replay
    for b, ep in enumerate(episodes):
        assert ep.num_steps == succ[b] + 1 + generate.SETTLE_STEPS
        sub = rec["subtask"][b]
        for k, s in enumerate(ep.annotation.subtasks):
            assert s.start == int(np.argmax(sub >= k))
            gt = generate._integer_pixels(
                {k[3:]: v[b, s.start] for k, v in rec.items() if k.startswith("gt_")}
            )
            assert parse(s.sketch) == sketch_gt.to_sketch(env, gt)
        assert sub[succ[b]] == env.task.num_subtasks


def test_reference_box_adds_the_block_the_goal_is_placed_against(episodes, replay):
    """`reference_box`: the same episodes (rebuilt as `iter_episodes` builds them, from the reference env's
    GT) get a second box, block B's, with the star beside it ("to the left of B"), and the spatial
    reasoning one more sentence, naming B; everything else is the default's."""
    _, rec, _, tvars, ref_env, ref = replay
    rec = {**rec, **ref}  # the reference env's ground truth in place of the default's
    for b, ep in enumerate(episodes):
        ep_rng = np.random.default_rng([SEED, zlib.crc32(TASK.encode()), b])  # iter_episodes' own
        two = generate._build_episode(
            ref_env, rec, b, ep.num_steps, {k: v[b] for k, v in tvars.items()}, ep_rng
        )
        for k in ARRAYS:
            np.testing.assert_array_equal(getattr(two, k), getattr(ep, k), err_msg=k)
        assert two.language_instruction == ep.language_instruction
        for s, r in zip(ep.annotation.subtasks, two.annotation.subtasks, strict=True):
            assert (r.start, r.end, r.text, r.temporal) == (s.start, s.end, s.text, s.temporal)
            one, sk = parse(s.sketch), validate(parse(r.sketch), SIZE, SIZE)
            assert len(sk.boxes) == 2 and dataclasses.replace(sk, boxes=sk.boxes[:1]) == one
            assert all(float(v).is_integer() for v in sk.boxes[1])
            # "... to the left of B": the star sits beside B's box (left in the ego view), level with it
            (r1, ry1, _, ry2), (sx, sy) = sk.boxes[1], sk.star_points[0]
            assert sx < r1 and ry1 - 3 <= sy <= ry2 + 3
            named = {t.format(ref=f"{s.text.split()[-2]} block") for t in generate._REFERENCE}
            assert r.spatial.startswith(s.spatial) and r.spatial[len(s.spatial) :] in named


def _record(sub: np.ndarray, obj: int) -> dict:
    """A one-env chunk record ([1, T, ...], as `generate.rollout_fns` records) with blank images, the
    given subtask index per step, and a fixed ground-truth sketch for object `obj`."""
    T = len(sub)
    return {
        "base_rgb": np.zeros((1, T, SIZE, SIZE, 3), np.uint8),
        "wrist_rgb": np.zeros((1, T, SIZE, SIZE, 3), np.uint8),
        "state": np.zeros((1, T, PROPRIO_DIM), np.float32),
        "action": np.zeros((1, T, ACTION_DIM), np.float32),
        "subtask": sub[None],
        "obj": np.full((1, T), obj),
        "gt_bbox": np.tile([4.2, 5.5, 9.7, 12.1], (1, T, 1)),
        "gt_point": np.tile([7.0, 8.4], (1, T, 1)),
        "gt_star": np.tile([20.6, 3.0], (1, T, 1)),
        "gt_arrow": np.tile([7.0, 8.4, 20.6, 3.0], (1, T, 1)),
        "gt_rotation": np.zeros((1, T), np.int32),
        "gt_visible": np.ones((1, T), bool),
        "disturbed": np.zeros((1, T), bool),
    }


def test_multi_subtask_annotation_from_subtask_index():
    """Two subtasks (stack_blocks, host side only, nothing compiled): starts at the index changes, steps
    after success go to the last subtask, temporal reasoning names the completed subtask."""
    env = mjx_envs.make("stack_blocks", image_width=SIZE, image_height=SIZE)
    T, sub = 9, np.array([0, 0, 0, 1, 1, 1, 2, 2, 2])
    rec = _record(sub, obj=1)
    del rec["disturbed"]  # records from before disturbances existed still build
    tvars = {"objs": np.array([0, 1, 2]), "perm": np.arange(4)}
    ep = generate._build_episode(env, rec, 0, T, tvars, np.random.default_rng(0))
    (a, b) = ep.annotation.subtasks
    assert (a.start, a.end, b.start, b.end) == (0, 3, 3, T)
    assert (a.text, b.text) == tuple(env.subtask_text(tvars, k) for k in range(2))
    assert a.text in b.temporal and "red block" in a.spatial and "green block" in b.spatial
    assert parse(a.sketch).boxes == ((4, 5, 10, 13),)
    rec["gt_visible"][0, 3] = False  # the GT at a subtask start is unusable -> episode dropped
    assert generate._build_episode(env, rec, 0, T, tvars, np.random.default_rng(0)) is None


def test_same_seed_identical_arrays(episodes):
    again = generate.generate_episodes(TASK, N, **KW)
    assert len(again) == N
    for a, b in zip(episodes, again):
        _same(a, b)


def test_tasks_of_one_scene_share_the_compiled_physics_and_rendering(replay):
    """The rollout step's physics and rendering (most of its compile time) are one jitted function each
    per scene (and n_substeps / image size): the other block tasks reuse what `place_a2b_left` compiled
    (and so does `mjx_envs.evaluate`, through the same functions); another scene gets its own."""
    env, views = replay[0], generate.rollout_fns(TASK, SIZE)[1]
    physics = batched_physics(env)
    for fn in (physics, views):  # the episodes were stepped through them (one entry per batch shape)
        assert fn._cache_size() >= 1
    for task in ("place_a2b_right", "stack_blocks"):
        other = generate.rollout_fns(task, SIZE)  # built, not compiled
        assert batched_physics(other[0]) is physics and other[1] is views is batched_views(other[0])
    cups = mjx_envs.make("place_cups_on_plates", image_width=SIZE, image_height=SIZE)
    assert cups.scene_config != env.scene_config and batched_physics(cups) is not physics
    assert batched_views(cups) is not views
    coarser = mjx_envs.make(TASK, image_width=SIZE, image_height=SIZE, n_substeps=10)
    assert batched_physics(coarser) is not physics and batched_views(coarser) is views
    larger = mjx_envs.make(TASK, image_width=2 * SIZE, image_height=2 * SIZE)
    assert batched_views(larger) is not views


def test_noise_vanishes_where_the_expert_holds_still():
    rng, action = jax.random.PRNGKey(0), np.array([0.1, 0.0, 0.1, 0.0, 1.0], np.float32)
    still = expert.noisy(action, action[:4], rng, np.int32(3), 0.02)
    np.testing.assert_array_equal(still, action)
    moving = expert.noisy(action, action[:4] - np.array([expert.VMAX, 0, 0, 0]), rng, np.int32(3), 0.02)
    assert 0 < np.abs(moving - action)[:3].max() < 0.1 and np.all(moving[3:] == action[3:])  # xyz only


def test_action_noise_leaves_the_path_and_labels_the_way_back(episodes):
    """With injected noise the expert still succeeds; the states leave the clean episode's path (same
    seeds), while the recorded labels stay the clean commands (they move at most VMAX per step)."""

    def lag(e):  # mean distance of the tool centre point from the command sent on the step before
        return np.abs(e.state[1:, :3] - e.action[:-1, :3]).mean()

    noisy = generate.generate_episodes(TASK, N, **KW, action_noise=0.03)
    assert len(noisy) == N
    for clean, ep in zip(episodes, noisy):
        np.testing.assert_array_equal(clean.base_rgb[0], ep.base_rgb[0])  # the same scene at reset
        assert np.abs(np.diff(ep.action[:, :3], axis=0)).max() <= expert.VMAX + 1e-6
        assert lag(ep) > 1.5 * lag(clean)
    with pytest.raises(ValueError, match="action_noise"):
        generate.generate_episodes(TASK, N, **KW, action_noise=-0.01)


def test_cli_writes_a_readable_dataset(episodes, tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["--task", TASK, "--episodes", str(N), "--out", str(out), "--seed", str(SEED)]
    args += ["--image-size", str(SIZE), "--chunk", str(CHUNK), "--no-progress"]
    assert generate.main(args) == 0
    assert f"kept {N}/{N}" in capsys.readouterr().out
    reader = EpisodeReader(out)
    assert len(reader) == N and reader.norm_stats() is not None
    for a, b in zip(episodes, reader):
        _same(a, b)
    with pytest.raises(SystemExit):  # exists, no --overwrite
        generate.main(args)


def test_cli_reference_box_flag(tmp_path, monkeypatch):
    """`--reference-box` reaches `write_generated` (and from there `rollout_fns`' env); off without it."""
    seen = []

    def fake(out, tasks, n, **kw):
        seen.append(kw["reference_box"])
        return {"num_episodes": 0, "num_steps": 0}, []

    monkeypatch.setattr(generate, "write_generated", fake)
    args = ["--task", TASK, "--episodes", "1", "--no-progress"]
    assert generate.main([*args, "--out", str(tmp_path / "a")]) == 0
    assert generate.main([*args, "--out", str(tmp_path / "b"), "--reference-box"]) == 0
    assert seen == [False, True]


def test_cli_writes_tfds_rlds(episodes, tmp_path):
    """`--format rlds`: a TFDS-format RLDS dataset that tfds opens and our RLDS reader maps back to the
    same episodes, annotation included."""
    import tensorflow_datasets as tfds

    from sketcher_jax.data.rlds import SKETCHER, RLDSReader

    out = tmp_path / "rlds"
    args = ["--task", TASK, "--episodes", str(N), "--out", str(out), "--seed", str(SEED), "--format", "rlds"]
    assert generate.main([*args, "--image-size", str(SIZE), "--chunk", str(CHUNK), "--no-progress"]) == 0
    builder = tfds.builder_from_directory(str(out))
    assert builder.info.splits["train"].num_examples == N
    for a, b in zip(episodes, RLDSReader(out, mapping=SKETCHER)):
        _same(a, b)


def test_generation_error_leaves_no_dataset(episodes, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        yield episodes[0]
        raise RuntimeError("boom")

    monkeypatch.setattr(generate, "iter_episodes", broken)
    with pytest.raises(RuntimeError, match="boom"):
        generate.write_generated(tmp_path / "ds", [TASK], N, seed=SEED, image_size=SIZE, progress=False)
    assert os.listdir(tmp_path) == []  # neither the dataset nor its temporary directory


def test_builtin_dataset_is_cached(episodes, tmp_path, monkeypatch):
    kw = dict(tasks=(TASK,), episodes_per_task=N, cache_dir=tmp_path, seed=SEED, image_size=SIZE)
    path = generate.builtin_dataset(**kw, chunk=CHUNK, progress=False)
    assert path.parent == tmp_path and f"px{SIZE}" in path.name and TASK in path.name
    assert read_info(path)["num_episodes"] == N
    _same(EpisodeReader(path)[1], episodes[1])
    mtime = os.stat(path / "dataset_info.json").st_mtime_ns

    def no_regeneration(*args, **kwargs):
        raise AssertionError("the cached dataset should have been reused")

    monkeypatch.setattr(generate, "iter_episodes", no_regeneration)
    assert generate.builtin_dataset(**kw, chunk=CHUNK, progress=False) == path
    assert os.stat(path / "dataset_info.json").st_mtime_ns == mtime


def test_builtin_dataset_key_holds_the_chunk(tmp_path, monkeypatch):
    """The chunk changes the episodes' float results, so it is part of the cache key; on a CPU it
    defaults to the quickstart evaluation's batch (BUILTIN_CPU_CHUNK)."""
    calls = []

    class Stop(Exception):
        pass

    def record(path, *args, chunk, **kwargs):
        calls.append((path, chunk))
        raise Stop

    monkeypatch.setattr(generate, "write_generated", record)
    kw = dict(tasks=(TASK,), episodes_per_task=N, cache_dir=tmp_path, seed=SEED, image_size=SIZE)
    for chunk in (None, CHUNK):
        with pytest.raises(Stop):
            generate.builtin_dataset(**kw, chunk=chunk, progress=False)
    assert [c for _, c in calls] == [generate.BUILTIN_CPU_CHUNK, CHUNK] and calls[0][0] != calls[1][0]


def test_rotation_reasoning_explains_the_turn():
    env = mjx_envs.make("rotate_object", image_width=SIZE, image_height=SIZE)
    tvars = {"objs": np.array([1]), "dir": np.array(-1.0), "perm": np.arange(4)}
    texts = [env.subtask_text(tvars, 0)]
    gt = {"point": np.array([10.0, 12.0]), "star": np.array([10.0, 12.0]), "rotation": np.array(-1)}
    temporal, spatial = generate._reasoning(env, tvars, 0, texts, "turn it", gt, 1, np.random.default_rng(0))
    assert "blue bar" in spatial and "clockwise" in spatial and "counter" not in spatial
    assert texts[0] in temporal and "turn it" in temporal


@pytest.fixture(scope="module")
def disturbed():
    """place_cups_on_plates with a disturbance in every episode (kept: the expert replanned)."""
    eps = generate.generate_episodes("place_cups_on_plates", N, **KW, disturb=1.0)
    assert len(eps) == N
    return eps


def test_new_task_with_disturbances_marks_scene_changes(disturbed):
    """The disturbance step is the annotation's scene change and a reasoning step with a re-plan of its
    own; texts name cups and plates."""
    task = "place_cups_on_plates"
    env = generate.rollout_fns(task, SIZE, 1.0)[0]
    lo, hi = env.config.disturb_window
    for ep in disturbed:
        ann = ep.annotation
        ann.check(ep.num_steps)
        assert len(ann.subtasks) == 2 and len(ann.scene_changes) == 1
        (d,) = ann.scene_changes
        assert lo <= d <= hi and d in ann.reasoning_steps()
        (replan,) = ann.replans
        assert replan.step == d and replan.temporal.strip() and "the plate nearest to it" in replan.spatial
        for s in ann.subtasks:
            assert " cup on the " in s.text and s.text.endswith(" plate")
            assert "the plate nearest to it" in s.spatial
            validate(parse(s.sketch), SIZE, SIZE)
    with pytest.raises(ValueError, match="disturb"):
        next(generate.iter_episodes(task, 1, seed=0, image_size=SIZE, disturb=2.0, progress=False))


def test_replan_sketch_boxes_the_moved_object(disturbed):
    """The re-plan sample's target box is where the disturbed object is at the scene-change frame (the
    env's ground truth there, replayed with the same keys), which the subtask's start box no longer is;
    the action samples after it act on that box."""
    task = "place_cups_on_plates"
    env, _, reset, step = generate.rollout_fns(task, SIZE, 1.0)
    state, es = reset(generate._episode_keys(SEED, task, 0, N))
    boxes = []
    for _ in range(max(ep.annotation.scene_changes[0] for ep in disturbed) + 1):
        state, es, rec = step(state, es)
        boxes.append(np.asarray(rec["gt_bbox"]))
    builder = SampleBuilder(
        SequenceBuilder(Tokenizer(), max_len=448, tokens_per_image=16, action_tokens=5), SampleConfig(4)
    )
    for b, ep in enumerate(disturbed):
        (d,) = ep.annotation.scene_changes
        k = ep.annotation.subtask_at(d)
        s = builder.reasoning(ep, d)
        tokens = s["tokens"][s["loss_mask"]][1:-1]  # between <BOR> and <EOR>
        box = parse_reasoning(builder.sequences.tokenizer.decode(tokens)).sketch.boxes[0]
        gx1, gy1, gx2, gy2 = boxes[d][b]
        x1, y1, x2, y2 = box  # whole pixels around the object (a ~5 px box at 32 px: IoU >= 0.5)
        assert x1 <= gx1 and y1 <= gy1 and x2 >= gx2 and y2 >= gy2 and box_iou(box, boxes[d][b]) >= 0.5
        assert box_iou(parse(ep.annotation.subtasks[k].sketch).boxes[0], boxes[d][b]) < 0.2
        after = builder.action(ep, d + 1)
        assert after["sketch/boxes"][0].tolist() == list(box)


def test_episode_with_fewer_active_subtasks():
    """tidy_table with 3 of its 5 objects (host side only): 6 subtasks, pick / place texts, the tray in
    the scene description, the parked objects not."""
    env = mjx_envs.make("tidy_table", image_width=SIZE, image_height=SIZE)
    T = 14
    sub = np.array([0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 10, 10])
    rec = _record(sub, obj=2)
    tvars = {"objs": np.array([2, 0, 3, 1, 4]), "perm": np.array([2, 0, 3, 1, 4]), "num": np.array(3)}
    ep = generate._build_episode(env, rec, 0, T, tvars, np.random.default_rng(0))
    subs = ep.annotation.subtasks
    assert [(s.start, s.end) for s in subs] == [(0, 2), (2, 4), (4, 6), (6, 8), (8, 10), (10, T)]
    assert [s.text for s in subs[:2]] == ["pick up the blue cup", "put the blue cup in the tray"]
    assert "lifted off the table" in subs[0].spatial and "inside the tray" in subs[1].spatial
    assert "tray" in subs[0].temporal and "purple cup" not in subs[0].temporal
    assert ep.annotation.scene_changes == ()
