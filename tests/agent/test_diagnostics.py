"""Open-loop diagnostics: the model <-> env conversion reproduces the expert, the report's mechanics
(teacher-forced inputs, shared flow noise in the swaps, reasoning scores) on a random `tiny` policy."""

import copy
import dataclasses
import json

import jax
import numpy as np
import pytest

from configs import stage3
from sketcher_jax.agent import Policy, format_grounding, format_report, grounding_report, open_loop_report
from sketcher_jax.agent.diagnostics import ACTION_UNITS, SWAPS, policy_samples
from sketcher_jax.data import (
    EpisodeReader,
    PolicyIO,
    SampleBuilder,
    SampleConfig,
    policy_norm_stats,
    write_dataset,
)
from sketcher_jax.data.corpora import QUESTION_ROLES, question_role, stage1_samples
from sketcher_jax.data.samples import Ablation
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.sketch import parse
from sketcher_jax.text import Tokenizer
from tests.data import _synthetic as synthetic

PROPRIO, ACTION = 13, 5  # MJX: qpos x, y, z, yaw, fingers, their qvel, gripper command; x, y, z, yaw, gripper
BATCH = 4


def mjx_like(seed: int):
    """A synthetic episode (32 px, two subtasks, a scene change) with MJX-shaped state and actions."""
    ep = synthetic.episode(seed)
    rng = np.random.default_rng(seed)
    T = ep.num_steps
    state = np.concatenate(
        [rng.uniform(-0.3, 0.3, (T, 4)), rng.uniform(0, 0.04, (T, 2)), rng.normal(size=(T, 7))], 1
    )
    action = np.concatenate([state[:, :4] + rng.normal(0, 0.02, (T, 4)), (ep.action[:, -1:] + 1) / 2], 1)
    return ep.replace(state=state.astype(np.float32), action=action.astype(np.float32))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """(random tiny policy with the stage-3 state/action transform and the model-space norm stats of
    the dataset, the dataset directory, its episodes); as `train.main` and `Policy.load` build them."""
    data = tmp_path_factory.mktemp("diagnostics") / "data"
    episodes = [mjx_like(seed) for seed in range(3)]
    write_dataset(data, episodes)
    cfg = stage3.get_config("tiny")
    io = PolicyIO.from_config(cfg.data)
    model = SketcherModel(get_model_config("tiny"))
    stats = policy_norm_stats(EpisodeReader(data), io, model.config.action_horizon)
    params = model.init(jax.random.key(0))
    policy = Policy(model, params, Tokenizer(), max_len=cfg.data.max_len, norm_stats=stats, io=io)
    return policy, data, episodes


def test_expert_chunk_round_trips_through_the_agent_conversion(setup):
    """The expert's normalised chunk of every training action sample, mapped back by the agent's
    `Policy.env_actions` from the state it was taken at, is the expert's env chunk; the sample's state
    is the agent's `Policy.model_state`. Samples are built as `train.main` builds them."""
    policy, data, episodes = setup
    c = policy.model.config
    io = PolicyIO.from_config(stage3.get_config("tiny").data)
    assert io.delta_action_dims > 0 and io.state_dims is not None  # the transform really is exercised
    samples = SampleConfig(c.action_horizon, image_size=c.vision.image_size, action_dim=c.action_dim, io=io)
    stats = policy_norm_stats(EpisodeReader(data), io, c.action_horizon)
    builder = SampleBuilder(policy.sequences, samples, stats)
    for ep in episodes:
        rows = [builder.action(ep, t) for t in range(ep.num_steps)]
        chunks = np.stack([r["actions"] for r in rows])
        mask = np.stack([r["action_mask"] for r in rows])
        assert np.all(chunks[..., ACTION:] == 0) and not mask[..., ACTION:].any()
        env = policy.env_actions(chunks, ACTION, ep.state)
        for t in range(ep.num_steps):
            n = int(mask[t, :, 0].sum())
            assert n == min(c.action_horizon, ep.num_steps - t)
            np.testing.assert_allclose(env[t, :n], ep.action[t : t + n], rtol=0, atol=2e-6)
        np.testing.assert_allclose(
            policy.model_state(ep.state), np.stack([r["state"] for r in rows]), atol=1e-6
        )


@pytest.fixture(scope="module")
def report(setup):
    policy, data, _ = setup
    return open_loop_report(policy, data, num_samples=8, seed=0, batch_size=BATCH)


def test_report_fields_and_table(setup, report):
    units = [name for name, _ in ACTION_UNITS]
    assert report["num_episodes"] == 3 and report["units"] == units
    assert report["action"]["n"] == 8
    assert all(v > 0 and np.isfinite(v) for v in report["action"]["mae"].values())
    r = report["reasoning"]
    assert r["n"] == 8 and 0 <= r["gate_reason_rate"] <= 1 and r["decoded"] <= r["n"]
    swap = report["swap"]
    assert swap["n"] == 8 and set(swap) == {"n", *SWAPS, "expert_spread"}
    assert swap["expert_spread"]["x_mm"] > 0
    assert all(v >= 0 for name in SWAPS for v in swap[name].values())
    assert json.loads(json.dumps(report)) == report
    table = format_report(report)
    assert "swap sketch" in table and "expert spread" in table and "x_mm" in table and "reasoning:" in table
    again = open_loop_report(setup[0], setup[2], num_samples=8, seed=0, batch_size=BATCH)
    assert again == report  # a dataset directory or its episodes; fixed seeds: the same report


def test_swaps_share_the_flow_noise(setup):
    """Trained without the sketch image, the agent masks it: swapping the sketch changes no input, and
    with the same flow noise the chunk does not move at all."""
    policy = copy.copy(setup[0])  # shares the compiled calls
    policy.ablation = Ablation(sketch_image=False)
    swap = open_loop_report(policy, setup[2], num_samples=BATCH, seed=1, batch_size=BATCH)["swap"]
    assert all(v == 0.0 for v in swap["sketch"].values())
    assert all(swap[k]["x_mm"] > 0 for k in ("base_view", "wrist_view", "state"))


def scripted(policy: Policy, texts: list[str]) -> Policy:
    """`policy` whose gate always reasons and whose reasoning, row by row over the batches of the report
    (the last one padded with its last row), decodes to `texts`."""
    out = copy.copy(policy)
    padded = texts + [texts[-1]] * (-len(texts) % BATCH)
    calls = iter(range(len(padded) // BATCH))
    real_decide, tok = policy.decide, policy.tokenizer

    def decide(params, batch, force):
        cache, logits, gate, state = real_decide(params, batch, force)
        return cache, logits, np.where(force, gate, policy.model.config.bor_id), state

    def reason(params, cache, logits, rng, active, temperature):
        b = next(calls)
        tokens = np.full((BATCH, policy.max_reasoning_tokens), tok.pad_id, np.int32)
        lengths = np.zeros(BATCH, np.int32)
        for i, text in enumerate(padded[b * BATCH : (b + 1) * BATCH]):
            ids = [*tok.encode(text), tok.eor_id]
            tokens[i, : len(ids)], lengths[i] = ids, len(ids)
        return tokens, lengths

    out.decide, out.reason = decide, reason
    return out


def _targets(policy, episodes) -> list[str]:
    """The reasoning target of every reasoning sample, in (episode, step) order as the report takes them."""
    builder, targets = policy_samples(policy), []
    for ep in episodes:
        for p in builder.agent_plans(ep):
            text = ep.annotation.subtasks[p.subtask].text
            targets.append(
                policy.ablation.target(p.temporal, text, p.spatial, builder.model_sketch(ep, p.sketch))
            )
    return targets


def test_reasoning_scores(setup):
    """Reasoning that writes the plans' targets scores exact match and box IoU 1 with zero point errors;
    text without a sketch is a parse failure on every sample."""
    policy, _, episodes = setup
    targets = _targets(policy, episodes)
    n = len(targets)
    good = open_loop_report(scripted(policy, targets), episodes, num_samples=n, batch_size=BATCH)["reasoning"]
    assert good["n"] == good["decoded"] == n and good["gate_reason_rate"] == 1.0
    assert good["parse_failure_rate"] == 0.0 and good["subtask_exact_match"] == 1.0
    assert good["box_iou"] == pytest.approx(1.0) and good["point_error_px"] == pytest.approx(0.0, abs=1e-6)
    assert good["star_error_px"] == pytest.approx(0.0, abs=1e-6)
    assert good["point_error_xy_px"] == good["star_error_xy_px"] == pytest.approx([0.0, 0.0], abs=1e-6)
    assert good["ref_box_iou"] is None  # one-box sketches: no reference object
    assert good["distinct_sketches"] == good["distinct_truth"] > 1 / n
    # one memorised sketch whatever the frame: parsed, but only 1 of n distinct
    same = open_loop_report(scripted(policy, [targets[0]] * n), episodes, num_samples=n, batch_size=BATCH)
    assert same["reasoning"]["parse_failure_rate"] == 0.0
    assert same["reasoning"]["distinct_sketches"] == pytest.approx(1 / n)
    assert "distinct sketches" in format_report(same)
    for name in ("point", "star"):  # per axis: each <= the Euclidean error <= their sum
        (ex, ey), e = same["reasoning"][f"{name}_error_xy_px"], same["reasoning"][f"{name}_error_px"]
        assert max(ex, ey) <= e + 1e-6 and ex + ey >= e - 1e-6
    bad = open_loop_report(
        scripted(policy, ["Subtask: wave."] * n), episodes, num_samples=n, batch_size=BATCH
    )
    r = bad["reasoning"]
    assert r["parse_failure_rate"] == 1.0 and r["subtask_exact_match"] == 0.0 and r["box_iou"] is None
    assert r["point_error_xy_px"] is None and "point error - px," in format_report(bad)


def test_grounded_sketch_scores(setup):
    """`ground=True` scores the reasoning's sketches again after self-grounding: answers without numbers
    change nothing; a grasp-point answer moves the point and nothing else (one primitive per sketch)."""
    policy, _, episodes = setup
    targets = _targets(policy, episodes)
    n = len(targets)

    def answering(answer):
        out = scripted(policy, targets)
        out.answer = lambda images, questions, active: [answer(q) for q in questions]
        return open_loop_report(out, episodes, num_samples=n, batch_size=BATCH, ground=True)

    g = answering(lambda q: "I cannot tell")["reasoning"]["grounded"]
    assert g["box_iou"] == pytest.approx(1.0) and g["primitives_replaced"] == 0.0
    assert g["point_error_px"] == g["star_error_px"] == pytest.approx(0.0, abs=1e-6)
    report = answering(lambda q: "(0, 0)" if q.startswith("Point to where to grasp") else "no")
    r, g = report["reasoning"], report["reasoning"]["grounded"]
    assert (
        g["primitives_replaced"] == 1.0 and g["point_error_px"] > 1.0 and g["box_iou"] == pytest.approx(1.0)
    )
    assert r["point_error_px"] == pytest.approx(0.0, abs=1e-6)  # the reasoning's own score is unchanged
    assert "grounded sketches (--ground-sketch)" in format_report(report)
    assert (
        open_loop_report(scripted(policy, targets), episodes, num_samples=n, batch_size=BATCH)["reasoning"][
            "grounded"
        ]
        is None
    )


def test_reasoning_scores_each_box_by_its_role(setup):
    """With a second box in the ground truth (the object the goal is placed against) the first box and the
    second are scored apart: the right order scores 1 and 1, the two boxes swapped score neither."""
    policy, _, episodes = setup
    ref = (2.0, 2.0, 6.0, 6.0)

    def with_ref(ep):
        subs = []
        for sub in ep.annotation.subtasks:
            sk = parse(sub.sketch)
            subs.append(
                dataclasses.replace(sub, sketch=dataclasses.replace(sk, boxes=(*sk.boxes, ref)).to_json())
            )
        return ep.replace(annotation=dataclasses.replace(ep.annotation, subtasks=tuple(subs), replans=()))

    episodes = [with_ref(ep) for ep in episodes]
    builder = policy_samples(policy)
    right, swapped = [], []
    for ep in episodes:
        for p in builder.agent_plans(ep):
            text, sk = ep.annotation.subtasks[p.subtask].text, builder.model_sketch(ep, p.sketch)
            right.append(policy.ablation.target(p.temporal, text, p.spatial, sk))
            flip = dataclasses.replace(sk, boxes=sk.boxes[::-1])
            swapped.append(policy.ablation.target(p.temporal, text, p.spatial, flip))
    n = len(right)
    good = open_loop_report(scripted(policy, right), episodes, num_samples=n, batch_size=BATCH)
    assert good["reasoning"]["box_iou"] == pytest.approx(1.0)
    assert good["reasoning"]["ref_box_iou"] == pytest.approx(1.0)
    assert "reference box IoU" in format_report(good)
    bad = open_loop_report(scripted(policy, swapped), episodes, num_samples=n, batch_size=BATCH)["reasoning"]
    assert bad["box_iou"] < 0.5 and bad["ref_box_iou"] < 0.5


def test_grounding_scores(setup):
    """Answers that are the stage-1 targets score box IoU 1 and zero centre / point errors; answers
    without numbers count as unparsed, and every question is asked once."""
    policy, _, episodes = setup
    S = policy.image_size
    questions = [
        q for ep in episodes for q in stage1_samples(ep, image_size=S) if q.kind in ("grounding", "pointing")
    ]
    counts = {k: sum(q.kind == k for q in questions) for k in ("grounding", "pointing")}
    assert counts["grounding"] and counts["pointing"]
    n = len(questions)
    good = grounding_report(
        scripted(policy, [q.target for q in questions]), episodes, num_samples=n, batch_size=BATCH
    )
    assert {k: good[k]["n"] for k in counts} == counts
    assert good["grounding"]["box_iou"] == pytest.approx(1.0)
    assert good["grounding"]["centre_error_px"] == pytest.approx(0.0, abs=1e-6)
    assert good["pointing"]["point_error_px"] == pytest.approx(0.0, abs=1e-6)
    assert good["grounding"]["unparsed"] == good["pointing"]["unparsed"] == 0
    # each question role scored apart (these one-box sketches have no reference box)
    roles = {r: sum(question_role(q.prompt) == r for q in questions) for r in QUESTION_ROLES}
    assert {r: v["n"] for r, v in good["by_role"].items()} == {r: c for r, c in roles.items() if c}
    assert roles["grasp point"] and roles["goal point"] and not roles["reference box"]
    assert all(v["error_px"] == pytest.approx(0.0, abs=1e-6) for v in good["by_role"].values())
    assert "goal point 0.00 px" in format_grounding(good)
    bad = grounding_report(scripted(policy, ["nowhere"] * n), episodes, num_samples=n, batch_size=BATCH)
    assert bad["grounding"]["unparsed"] == counts["grounding"] and bad["grounding"]["box_iou"] == 0.0
    assert bad["pointing"]["point_error_px"] is None
    assert "unparsed" in format_grounding(bad)


def test_agreement_of_a_policy_with_itself_and_with_its_int8_weights(setup):
    """`agreement_report`: a policy agrees with itself exactly; under int8 weights the same export's
    chunks move by less than they differ between samples, and the shares are shares."""
    from sketcher_jax.agent import agreement_report

    policy, data, _ = setup
    same = agreement_report(policy, copy.copy(policy), data, num_samples=BATCH, batch_size=BATCH)
    assert same["reasoning"]["n"] == same["action"]["n"] == BATCH
    assert same["reasoning"]["identical"] == same["reasoning"]["gate_agreement"] == 1.0
    assert same["reasoning"]["token_agreement"] == 1.0 and same["action"]["chunk_mae"] == 0.0
    q8 = Policy(
        policy.model,
        policy.params,
        policy.tokenizer,
        max_len=stage3.get_config("tiny").data.max_len,
        norm_stats=policy.norm_stats,
        io=policy.io,
        quantize="int8",
    )
    got = agreement_report(policy, q8, data, num_samples=BATCH, batch_size=BATCH)
    r, a = got["reasoning"], got["action"]
    assert all(0.0 <= r[k] <= 1.0 for k in ("gate_agreement", "identical", "token_agreement"))
    assert 0.0 < a["chunk_mae"] < a["chunk_spread"], a
    assert json.loads(json.dumps(got)) == got
