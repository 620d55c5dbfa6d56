"""The evaluate CLI with the scripted expert (metrics.json, --video MP4s with the ground-truth sketch),
failure attribution on hand-made step records, and attribution in the closed loop with a scripted
agent. The checkpoint path is covered by tests/agent/test_end_to_end.py."""

import dataclasses
import json
import types

import cv2
import jax
import numpy as np
import pytest

import mjx_envs
from mjx_envs import evaluate, sketch_gt
from mjx_envs import video as video_mod
from mjx_envs.evaluate import CAUSES, GroundTruthSketcher, StepRecord, attribute_failure, sketch_on_target
from mjx_envs.generate import _integer_pixels
from sketcher_jax.sketch import Sketch
from sketcher_jax.text import format_reasoning


def test_expert_metrics_and_video(tmp_path):
    out, video = tmp_path / "m.json", tmp_path / "video"
    args = ["--task", "place_a2b_left", "--num-envs", "3", "--chunk", "2", "--max-steps", "60"]
    assert (
        evaluate.main([*args, "--out", str(out), "--video", str(video), "--video-envs", "1", "--no-progress"])
        == 0
    )
    m = json.loads(out.read_text())
    assert m["policy"] == "expert" and m["num_envs"] == 3 and len(m["episode_lengths"]) == 3
    assert m["success_rate"] == 1.0 and m["subtask_completion"] == [1.0]
    assert m["grasp_funnel"] == dict.fromkeys(evaluate.FUNNEL, 1.0)  # the expert passes every stage
    assert m["placement"]["n"] == 3 and m["placement"]["xy_mm_p90"] < 2.0  # and puts the block down there
    assert m["solved_rate"] == 1.0
    assert m["env_config"]["reference_box"] is False and m["env_config"]["disturb_prob"] == 0.0
    assert sorted(p.name for p in video.iterdir()) == ["place_a2b_left_env0.mp4"]
    cap = cv2.VideoCapture(str(video / "place_a2b_left_env0.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 60
    ok, img = cap.read()
    assert ok and img.shape[:2] == (224 + video_mod.CAPTION_H, 224)


def test_cli_reference_box_flag(monkeypatch):
    """`--reference-box` makes the env's ground-truth sketches box the reference object; off without it."""
    seen = []

    class Made(Exception):
        pass

    def fake_make(task, **config):
        seen.append(config["reference_box"])
        raise Made

    monkeypatch.setattr(mjx_envs, "make", fake_make)
    for extra in ([], ["--reference-box"]):
        with pytest.raises(Made):
            evaluate.main(["--task", "place_a2b_left", "--no-progress", *extra])
    assert seen == [False, True]


def test_cli_quantize_flag_reaches_the_policy(monkeypatch, tmp_path, capsys):
    """`--quantize int8` loads the policy with int8 trunk weights; other values are refused by name."""
    from sketcher_jax.agent import Policy

    seen = []

    class Loaded(Exception):
        pass

    def fake_load(path, **kwargs):
        seen.append(kwargs.get("quantize"))
        raise Loaded

    monkeypatch.setattr(Policy, "load", fake_load)
    for extra in ([], ["--quantize", "int8"]):
        with pytest.raises(Loaded):
            evaluate.main(["--task", "place_a2b_left", "--policy", str(tmp_path), "--no-progress", *extra])
    assert seen == [None, "int8"]
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--task", "place_a2b_left", "--policy", str(tmp_path), "--quantize", "int4"])
    assert e.value.code == 2 and "invalid choice: 'int4'" in capsys.readouterr().err


def test_cli_oracle_target_corrects_what_the_attribution_calls_off_target(monkeypatch, tmp_path):
    """`--hitl oracle_target`: the simulated human also replaces a sketch whose box is right but whose goal
    star is off by more than the attribution's tolerance (0.08 x 64 px), which `--hitl oracle` keeps."""
    from sketcher_jax.agent import OracleCorrector, Policy

    got = {}

    class Built(Exception):
        pass

    def fake_evaluate(env, policy, *args, hitl=None, **kwargs):
        got["hitl"] = hitl
        raise Built

    monkeypatch.setattr(Policy, "load", lambda path, **kwargs: types.SimpleNamespace(image_size=64))
    monkeypatch.setattr(evaluate, "evaluate_agent", fake_evaluate)
    with pytest.raises(Built):
        evaluate.main(["--task", "place_a2b_left", "--policy", str(tmp_path), "--hitl", "oracle_target"])
    oracle, gt = got["hitl"], Sketch(boxes=((10, 10, 30, 30),), points=((20, 20),), star_points=((40, 40),))
    star_off = dataclasses.replace(gt, star_points=((40, 50),))  # 10 px from the goal
    star_near = dataclasses.replace(gt, star_points=((42, 41),))  # 2.2 px
    assert isinstance(oracle, OracleCorrector)
    assert (
        oracle(0, {"gt_sketch": gt}, star_off) == gt and oracle(0, {"gt_sketch": gt}, star_near) == star_near
    )
    assert OracleCorrector()(0, {"gt_sketch": gt}, star_off) == star_off  # the box rule alone keeps it
    with pytest.raises(ValueError, match="hitl must be one of"):
        evaluate.make_hitl("human", 64)


def test_cli_interrupted_writes_what_finished_and_exits_130(monkeypatch, tmp_path, capsys):
    """An interrupt inside the first chunk: one line, no traceback, nothing written; after it: the
    finished chunks' metrics are written and said to be partial. Exit code 130 either way."""
    from sketcher_jax.agent import Policy

    partial = {
        "interrupted": True,
        "num_envs": 2,
        "success_rate": 0.5,
        "success_ci95": [0.1, 0.9],
        "solved_rate": 0.5,
        "subtask_completion": [0.5],
        "placement": {"n": 0},
    }

    def fake_evaluate(*args, **kwargs):
        if not calls:
            calls.append(1)
            raise KeyboardInterrupt
        return dict(partial)

    calls = []
    monkeypatch.setattr(Policy, "load", lambda path, **kwargs: types.SimpleNamespace(image_size=64))
    monkeypatch.setattr(evaluate, "evaluate_agent", fake_evaluate)
    out = tmp_path / "m.json"
    argv = ["--task", "place_a2b_left", "--policy", str(tmp_path), "--num-envs", "4", "--out", str(out)]
    assert evaluate.main(argv) == 130 and not out.exists()
    err = capsys.readouterr().err
    assert "interrupted before the first chunk" in err and "Traceback" not in err
    assert evaluate.main(argv) == 130 and json.loads(out.read_text())["num_envs"] == 2
    assert "interrupted: 2 of 4 episodes finished" in capsys.readouterr().out


# -- failure attribution on hand-made records ------------------------------------------------------------


def _steps(n, subtasks=None, **at):
    """n records (GT subtask per step from `subtasks`, default 0) that act every step; `at[name]` =
    {step: value} sets fields at given steps."""
    out = []
    for t in range(n):
        fields = {"subtask": subtasks[t] if subtasks else 0, "acted": True}
        fields.update({k: v[t] for k, v in at.items() if t in v})
        out.append(StepRecord(**fields))
    return out


GOOD_STEP = {"reasoned": {0: True}, "subtask_ok": {0: True}, "sketch_ok": {0: True}}


@pytest.mark.parametrize(
    "steps, cause",
    [
        (_steps(6, **GOOD_STEP), "action"),  # a good plan, acted on: the action failed
        (_steps(6, reasoned={0: True, 3: True}, fell_back={3: True}, subtask_ok={0: True}), "parse_failure"),
        # the earliest cause wins, whatever its kind ...
        (
            _steps(
                6,
                reasoned={0: True, 4: True},
                subtask_ok={0: True, 4: True},
                sketch_ok={0: False, 4: True},
                fell_back={4: True},
            ),
            "sketch_off_target",
        ),
        # ... and at the same step the order of CAUSES breaks the tie
        (_steps(3, reasoned={0: True}, subtask_ok={0: False}, sketch_ok={0: False}), "wrong_subtask"),
        (_steps(3, reasoned={0: True}, fell_back={0: True}, subtask_ok={0: False}), "parse_failure"),
        # a sketch without ground truth to compare with is not judged
        (_steps(3, reasoned={0: True}, subtask_ok={0: True}, sketch_ok={0: None}), "action"),
        # the GT subtask advanced at step 3 and the agent never reasoned again
        (_steps(6, [0, 0, 0, 1, 1, 1], **GOOD_STEP), "gate_stuck"),
        # ... it did, late but right: not stuck
        (
            _steps(
                6,
                [0, 0, 0, 1, 1, 1],
                reasoned={0: True, 5: True},
                subtask_ok={0: True, 5: True},
                sketch_ok={0: True, 5: True},
            ),
            "action",
        ),
        (_steps(4), "gate_stuck"),  # never reasons at all
        (_steps(4, **GOOD_STEP, acted={t: False for t in range(4)}), "gate_stuck"),  # never acts
    ],
)
def test_attribute_failure(steps, cause):
    assert attribute_failure(steps) == cause


def test_attribute_failure_without_reasoning():
    """A policy trained without reasoning (pi0 baseline) is not blamed for not reasoning."""
    assert attribute_failure(_steps(4, [0, 0, 1, 1]), reasoning=False) == "action"
    assert attribute_failure(_steps(4, acted={t: False for t in range(4)}), reasoning=False) == "gate_stuck"


GT = Sketch(
    boxes=((10, 10, 30, 30),), points=((20, 20),), star_points=((50, 40),), arrows=((20, 20, 50, 40),)
)


@pytest.mark.parametrize(
    "sketch, on_target",
    [
        (GT, True),
        (GT.replace(boxes=((12, 12, 32, 32),)), True),  # IoU 0.68
        (GT.replace(boxes=((14, 14, 34, 34),)), False),  # IoU 0.47
        (GT.replace(points=((20, 26),)), False),  # 6 px > 8 % of 64 px
        (GT.replace(points=((20, 25),)), True),  # 5 px
        (GT.replace(star_points=((50, 50),)), False),
        (GT.replace(arrows=((20, 20, 40, 40),)), False),  # the arrow ends where the goal is not
        (GT.replace(boxes=()), True),  # w/o box: the rest is judged
        (Sketch(boxes=((10, 10, 30, 30),), arrows=((20, 20, 50, 40),)), True),  # w/o keypoint
        (Sketch(rotations=(("z", "cw", (20, 20)),)), False),  # nothing to compare: off target
        (None, False),
    ],
)
def test_sketch_on_target(sketch, on_target):
    assert sketch_on_target(sketch, GT, 64) is on_target


def test_sketch_on_target_without_ground_truth():
    assert sketch_on_target(GT, None, 64) is None


def test_subtask_match_and_breakdown():
    assert evaluate.same_subtask("Pick up  the red block.", "pick up the red block")
    assert not evaluate.same_subtask(None, "pick up the red block")
    assert not evaluate.same_subtask("pick up the blue block", "pick up the red block")
    counts = evaluate.failure_breakdown([None, "action", "gate_stuck", "action"])
    assert list(counts) == list(CAUSES) and counts["action"] == 2 and sum(counts.values()) == 3


def test_ground_truth_sketcher_needs_the_ground_truth():
    with pytest.raises(KeyError, match="gt_subtask"):
        GroundTruthSketcher()(0, {"gt_sketch": GT}, GT)
    assert GroundTruthSketcher()(0, {"gt_sketch": None, "gt_subtask": "x"}, GT) == (None, "x")


# -- attribution in the closed loop -------------------------------------------------------------------------


def test_attribution_in_the_closed_loop(monkeypatch):
    """A scripted agent over 5 envs: env 0 plans right, env 1 names the wrong subtask, env 2 draws off
    target, env 3 never parses, env 4 never reasons. Then the ground truth replaces every plan, the
    one that did not parse included. Last, two chunks of 5 interrupted in the second: the metrics cover
    the first; interrupted in the first, the interrupt propagates."""
    from sketcher_jax.agent import SketchAgent
    from tests.agent._scripted import scripted_policy

    policy = scripted_policy()
    S = policy.image_size
    env = mjx_envs.make("place_a2b_left", image_width=S, image_height=S)
    reset, observe, _ = evaluate.batched_env_fns(env)
    n, seed = 5, 3
    state = reset(evaluate.eval_keys(seed, n))
    _, _, gt = jax.device_get(observe(state))
    tvars = jax.device_get(state.info["task"])
    texts, sketches = [], []
    for b in range(n):
        texts.append(env.subtask_text({k: v[b] for k, v in tvars.items()}, 0))
        sketches.append(
            sketch_gt.to_sketch(env, _integer_pixels({k: v[b] for k, v in gt.items()}))
        )  # as trained
    x1, y1, x2, y2 = sketches[2].boxes[0]
    far = 0 if x1 > S / 2 else S - (x2 - x1) - 1  # the other half of the image
    off = Sketch(boxes=((far, y1, far + x2 - x1, y2),), points=((far + (x2 - x1) / 2, (y1 + y2) / 2),))

    def plan(subtask, sketch):
        return format_reasoning("I see the blocks.", subtask, "the block is there", sketch)

    def script():
        gates = [[True, True, True, True, False], [False] * n]
        garbage = ["no sketch here"] * 3  # the first attempt and both retries
        policy.script(
            gates,
            {
                0: [plan(texts[0], sketches[0])],
                1: [plan("stack the cups", sketches[1])],
                2: [plan(texts[2], off)],
                3: garbage,
            },
        )

    script()
    m = evaluate.evaluate_agent(env, policy, n, seed, 2, chunk=n, progress=False)
    assert m["failure_causes"] == [
        "action",
        "wrong_subtask",
        "sketch_off_target",
        "parse_failure",
        "gate_stuck",
    ]
    assert m["failures"] == dict(zip(CAUSES, [1, 1, 1, 1, 1]))
    assert m["grasp_funnel"] == dict.fromkeys(evaluate.FUNNEL, 0.0)  # 2 steps from home reach nothing
    assert m["attribution"]["point_tolerance_px"] == pytest.approx(0.08 * S)
    assert 0 < m["parse_failure_rate"] <= 1
    script()
    m = evaluate.evaluate_agent(env, policy, n, seed, 2, hitl=GroundTruthSketcher(), chunk=n, progress=False)
    assert m["failure_causes"] == ["action", "action", "action", "action", "gate_stuck"]
    # every plan is replaced (the GT sketch has unrounded coordinates): envs 0, 1 and 2, and env 3's
    # unparsed one, which then does not fall back
    assert m["hitl"] == "GroundTruthSketcher" and m["hitl_corrections"] == 4 and m["fallbacks"] == 0
    assert np.all(np.asarray(m["subtask_completion"]) == 0.0)  # 2 steps never finish a task
    assert not m["interrupted"] and m["num_envs"] == m["num_envs_requested"] == n

    act = SketchAgent.act

    def act_until(limit):  # SketchAgent.act that raises at its (limit + 1)-th call
        calls = []

        def interrupted_act(self, *args):
            calls.append(1)
            if len(calls) > limit:
                raise KeyboardInterrupt
            return act(self, *args)

        return interrupted_act

    for limit in (2, 0):  # 2 steps per chunk: the second chunk's first step, the first chunk's
        policy.script([[False] * n], {})
        monkeypatch.setattr(SketchAgent, "act", act_until(limit))
        if limit:
            m = evaluate.evaluate_agent(env, policy, 2 * n, seed, 2, chunk=n, progress=False)
            assert m["interrupted"] and (m["num_envs"], m["num_envs_requested"]) == (n, 2 * n)
            assert len(m["failure_causes"]) == n and len(m["steps_run"]) == 1
            assert m["failure_causes"] == ["gate_stuck"] * n  # scripted never to reason
        else:
            with pytest.raises(KeyboardInterrupt):
                evaluate.evaluate_agent(env, policy, 2 * n, seed, 2, chunk=n, progress=False)


def test_video_caption_wraps_to_the_frame():
    """Captions fit the frame's width on at most CAPTION_LINES lines, words intact, overflow marked."""
    text = (
        "place the red block to the left of the blue block, then stack the green block on the yellow block "
        * 2
    )
    lines = video_mod.wrap(text, 216)
    assert 1 < len(lines) <= video_mod.CAPTION_LINES and lines[-1].endswith("...")
    assert all(cv2.getTextSize(s, video_mod.FONT, video_mod.SCALE, 1)[0][0] <= 216 for s in lines)
    assert text.startswith(" ".join(lines).removesuffix("...").rstrip())
    assert video_mod.wrap("pick the red block", 216) == ["pick the red block"]
    small, big = (video_mod.frame(np.zeros((64, 64, 3), np.uint8), None, c, "step 1") for c in ("", text))
    assert small.shape == big.shape  # one frame size per video, whatever the caption


def test_funnel_stages_imply_the_ones_before():
    """A raised object counts as `lift` only in the closed gripper over it: a block knocked up or stacked
    by an open hand far away is no grasp (env 0); the same block held low in closed fingers passes every
    stage (env 1)."""
    env = mjx_envs.make("place_a2b_left", image_width=32, image_height=32)
    reset, _, _ = evaluate.batched_env_fns(env)
    state = reset(evaluate.eval_keys(0, 2))
    obj = np.asarray(state.info["task"]["objs"][:, 0])  # the block to move (subtask 0)
    xpos = np.array(state.data.xpos)
    qpos = np.array(state.data.qpos)
    body = env.obj_body[obj]
    xpos[[0, 1], body, 2] += 0.05  # both blocks 5 cm up
    qpos[1, 0:3] = xpos[1, body[1]]  # env 1: the tool centre point at the block, fingers closed on it
    qpos[1, 4:6] = 0.01
    state = state.replace(data=state.data.replace(xpos=xpos, qpos=qpos))
    seen = np.asarray(evaluate.funnel_fn(env)(np.zeros((2, len(evaluate.FUNNEL)), bool), state))
    np.testing.assert_array_equal(seen, [[False] * 4, [True] * 4])


def test_placement_is_measured_at_the_first_release_after_a_lift():
    """Env 0 lifts its block in closed fingers, then opens them with the block 10 mm beside its goal:
    the placement is 10 mm off in x, y; env 1 never lifts, so it has no placement."""
    env = mjx_envs.make("place_a2b_left", image_width=32, image_height=32)
    reset, _, _ = evaluate.batched_env_fns(env)
    state = reset(evaluate.eval_keys(0, 2))
    body = env.obj_body[np.asarray(state.info["task"]["objs"][:, 0])]
    goal = np.asarray(jax.vmap(lambda s: env.task.goal(env, s.data, s.info["task"], 0)[1])(state))
    xpos, qpos = np.array(state.data.xpos), np.array(state.data.qpos)
    xpos[0, body[0], 2] += 0.05
    qpos[0, 0:3], qpos[0, 4:6] = xpos[0, body[0]], 0.01  # env 0: the block held up in closed fingers
    carry = evaluate.placement_fn(env)(
        evaluate.placement_init(2), state.replace(data=state.data.replace(xpos=xpos, qpos=qpos))
    )
    assert np.asarray(carry["k"]).tolist() == [0, -1] and not np.asarray(carry["done"]).any()
    xpos[0, body[0]] = goal[0] + [0.0, 0.01, 0.0]
    qpos[0, 4:6] = mjx_envs.scene.FINGER_OPEN  # released beside the goal
    carry = evaluate.placement_fn(env)(carry, state.replace(data=state.data.replace(xpos=xpos, qpos=qpos)))
    assert np.asarray(carry["done"]).tolist() == [True, False]
    np.testing.assert_allclose(np.asarray(carry["xy"])[0], 0.01, atol=1e-6)
    np.testing.assert_allclose(np.asarray(carry["dz"])[0], 0.0, atol=1e-6)
    m = evaluate.placement_summary(
        np.asarray(carry["done"]), np.asarray(carry["xy"]), np.asarray(carry["dz"])
    )
    assert m["n"] == 1 and m["xy_mm_median"] == pytest.approx(10.0, abs=1e-3)


def test_a_success_undone_later_counts_as_solved_not_as_success():
    env = mjx_envs.make("place_a2b_left", image_width=32, image_height=32)
    final = {
        "funnel": np.ones((3, len(evaluate.FUNNEL)), bool),
        "placed": np.zeros(3, bool),
        "place_xy": np.full(3, np.nan),
        "place_dz": np.full(3, np.nan),
        "success": np.array([True, False, False]),  # the check at the last step
        "failed": np.zeros(3, bool),
        "sub": np.ones((3, 1)),
        "active": np.ones((3, 1), bool),
        "len": np.array([20, 31, -1]),  # env 1 was solved at step 31, then knocked apart
        "disturbed": np.zeros(3, bool),
    }
    m = evaluate.summarize(env, [final], 3)
    assert m["success_rate"] == pytest.approx(1 / 3) and m["solved_rate"] == pytest.approx(2 / 3)
    assert m["solved_ci95"] == pytest.approx(list(evaluate.wilson_interval(2, 3)))
    assert m["placement"] == {
        "n": 0,
        "xy_mm_median": None,
        "xy_mm_p90": None,
        "dz_mm_median": None,
        "dz_mm_p90": None,
    }
