"""The See-Think-Sketch-Act loop: gate handling, retries and fallback on malformed sketches, the
human-in-the-loop callback, the oracle corrector, ablations. The model is the real `tiny` network
(random weights); its gate and reasoning are scripted so every branch is exercised deterministically."""

import json

import jax
import numpy as np
import pytest

from sketcher_jax import checkpoints
from sketcher_jax.agent import AgentConfig, OracleCorrector, Policy, PolicyError, SketchAgent
from sketcher_jax.agent.grounding import grounded, questions
from sketcher_jax.data.corpora import question_prompt
from sketcher_jax.data.samples import SKETCH_PREFIX, Ablation
from sketcher_jax.sketch import Sketch, to_arrays
from sketcher_jax.text import format_reasoning
from tests.agent._scripted import scripted_policy

B, S, P = 3, 64, 13
GOOD = Sketch(
    boxes=((10, 10, 30, 30),), points=((20, 20),), star_points=((40, 40),), arrows=((20, 20, 40, 40),)
)
OTHER = Sketch(boxes=((5, 40, 20, 60),), points=((12, 50),))


@pytest.fixture(scope="module")
def policy():
    return scripted_policy()


def obs(seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (B, S, S, 3), dtype=np.uint8)
    return base, base[:, ::-1].copy(), np.zeros((B, P), np.float32)


def reasoning(subtask, sketch=GOOD):
    return format_reasoning("I see the blocks.", subtask, "the red block is left", sketch)


def script(policy, gates, texts):
    policy.script(gates, texts)


def fresh(policy, gates, texts, **kw):
    script(policy, gates, texts)
    agent = SketchAgent(policy, AgentConfig(**kw.pop("config", {})), action_dim=5, **kw)
    agent.reset(["stack the blocks"] * B, jax.random.key(1))
    return agent


def test_mixed_modes_in_one_batch_and_memory_updates(policy):
    # Row 0 reasons then acts; rows 1-2 act at once. One batched call serves all.
    agent = fresh(
        policy, [[True, False, False], [False, False, False]], {0: [reasoning("pick the red block")]}
    )
    a = agent.act(*obs())
    assert a.shape == (B, 5) and np.isfinite(a).all()
    m = agent.memory[0]
    assert m.subtask == "pick the red block" and m.sketch == GOOD and m.history == []
    np.testing.assert_array_equal(m.reference, obs()[0][0])
    assert agent.memory[1].sketch is None and agent.memory[1].mode == "action"
    c = agent.counts
    assert c["reasoning_calls"].tolist() == [1, 0, 0] and c["action_chunks"].tolist() == [1, 1, 1]
    assert c["mode_switches"].tolist() == [1, 0, 0] and c["parse_failures"].sum() == 0
    assert policy.decide_calls == 2
    # The chunk (H = 4) runs on while the gate is read at every step: one prefill per step, no new chunk.
    for _ in range(policy.horizon - 1):
        agent.act(*obs())
    assert policy.decide_calls == 2 + policy.horizon - 1 and c["action_chunks"].tolist() == [1, 1, 1]
    # A new subtask pushes the finished one into the history.
    script(policy, [[True, False, False], [False] * 3], {0: [reasoning("place it on blue")]})
    agent.act(*obs(1))
    assert agent.memory[0].history == ["pick the red block"] and agent.memory[0].subtask == "place it on blue"


def _rows(cache, logits, rows):
    """The per-row parts of a decision's KV cache (k / v have the batch second) and logits."""
    k, v, rest = np.asarray(cache.k), np.asarray(cache.v), (cache.key_mask, cache.position, cache.last_hidden)
    return [k[:, rows], v[:, rows], *(np.asarray(x)[rows] for x in (*rest, logits))]


def test_the_scripted_gate_is_the_last_token_of_the_cache(policy):
    """A scripted gate reaches the KV cache: rows scripted <BOA> get the cache and logits of `decide`
    with the action forced, rows scripted <BOR> those of the network's own gate (<BOR> on every row for
    these weights), and the agent's actions after a scripted <BOA> are sampled from the forced <BOA>
    cache, not from the network's <BOR> one."""
    c, params = policy.model.config, policy.params
    agent = fresh(policy, [[False, True, False]], {})
    batch = agent._batch(*obs())
    own = policy.model_decide(params, batch, np.zeros(B, bool))
    forced = policy.model_decide(params, batch, np.ones(B, bool))
    assert np.asarray(own[2]).tolist() == [c.bor_id] * B and np.asarray(forced[2]).tolist() == [c.boa_id] * B
    cache, logits, gate, _ = policy.decide(params, batch, np.zeros(B, bool))
    assert gate.tolist() == [c.boa_id, c.bor_id, c.boa_id]
    for rows, ref in (([0, 2], forced), ([1], own)):
        for got, want in zip(_rows(cache, logits, rows), _rows(ref[0], ref[1], rows), strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    agent = fresh(policy, [[False] * 3], {})
    first = agent.act(*obs())
    key = jax.random.split(jax.random.key(1))[1]  # the agent's first key (`fresh` resets it with key(1))
    chunks = [np.asarray(policy.act(params, d[0], d[3], key)) for d in (forced, own)]
    np.testing.assert_allclose(first, policy.env_actions(chunks[0], 5, obs()[2])[:, 0], rtol=1e-5, atol=1e-6)
    assert np.abs(chunks[1] - chunks[0])[:, 0, :5].max() > 1e-2  # after <BOR> the same noise acts otherwise


def mixed_gate_params(params, c, seed=21):
    """The fixture's weights (whose gate reads <BOR> on every row of `obs`) with the <BOA> embedding
    moved to <BOR>'s plus a fixed random vector: on obs(0) the gate logit margins <BOR> - <BOA> become
    about 2.2, 0.83, -3.9 (rows 0, 1 reason, row 2 acts) and, once rows 0 and 1 hold the subtask "pick
    the red block" and the sketch GOOD, 4.1, -0.59 (row 0 reasons again, row 1 acts)."""
    emb = np.array(params["llm"]["input_embedding"])
    emb[c.boa_id] = emb[c.bor_id] + np.random.default_rng(seed).normal(size=emb.shape[1])
    return {**params, "llm": {**params["llm"], "input_embedding": jax.numpy.asarray(emb)}}


def test_the_model_gate_drives_the_loop(policy, monkeypatch):
    """No scripted gate: the real tiny network's gate is read at every decision. Row 2 reads <BOA> and
    acts at once; row 1 reads <BOR>, reasons, reads <BOA> on its new subtask and sketch and acts; row 0
    reads <BOR> twice and is forced to act after `max_reasoning_per_step` reasonings."""
    c = policy.model.config
    bor, boa = c.bor_id, c.boa_id
    seen, model_decide = [], policy.model_decide

    def spy(params, batch, force):
        out = model_decide(params, batch, force)
        seen.append((np.asarray(force).tolist(), np.asarray(out[2]).tolist()))
        return out

    monkeypatch.setattr(policy, "model_decide", spy)
    monkeypatch.setattr(policy, "params", mixed_gate_params(policy.params, c))
    texts = {
        0: [reasoning("pick the red block"), reasoning("place it", OTHER)],
        1: [reasoning("pick the red block")],
    }
    agent = fresh(policy, None, texts)
    actions = agent.act(*obs())
    assert actions.shape == (B, 5) and np.isfinite(actions).all()
    assert [gate for _, gate in seen][:2] == [[bor, bor, boa], [bor, boa, seen[1][1][2]]]
    assert seen[2] == ([True, False, False], [boa, seen[2][1][1], seen[2][1][2]])  # row 0 forced
    cnt = agent.counts
    assert cnt["decisions"].tolist() == [3, 2, 1] and cnt["reasoning_calls"].tolist() == [2, 1, 0]
    assert cnt["forced_actions"].tolist() == [1, 0, 0] and cnt["action_chunks"].tolist() == [1, 1, 1]
    assert [m.subtask for m in agent.memory] == ["place it", "pick the red block", None]
    assert [m.mode for m in agent.memory] == ["action"] * 3 and cnt["mode_switches"].tolist() == [1, 1, 0]


def test_the_gate_is_read_at_every_step_so_reasoning_happens_on_that_frame(policy):
    """Training labels <BOR> on the frame where a subtask starts (`data.samples`): an agent in the middle
    of a chunk must reason on that frame, store it as the reference view and act on a fresh chunk."""
    agent = fresh(policy, [[False] * 3], {})
    agent.act(*obs(0))
    script(policy, [[False, True, False], [False] * 3], {1: [reasoning("place it", OTHER)]})
    agent.act(*obs(1))
    m = agent.memory[1]
    assert m.subtask == "place it" and m.sketch == OTHER
    np.testing.assert_array_equal(m.reference, obs(1)[0][1])
    c = agent.counts
    assert c["decisions"].tolist() == [2, 3, 2] and c["action_chunks"].tolist() == [1, 2, 1]
    assert [len(x.queue) for x in agent.memory] == [
        policy.horizon - 2,
        policy.horizon - 1,
        policy.horizon - 2,
    ]


def test_what_the_run_trained_with_shapes_the_agent(policy, monkeypatch):
    """`Policy.ablation` (from the export's config): no reasoning -> always act; no sketch image -> the
    slot stays masked; removed primitive kinds never reach the sketch; a spatial-free target parses."""
    monkeypatch.setattr(policy, "ablation", Ablation(reasoning=False))
    agent = fresh(policy, [[True] * 3], {})
    agent.act(*obs())
    assert agent.counts["reasoning_calls"].sum() == 0 and agent.counts["action_chunks"].tolist() == [1, 1, 1]
    assert agent.counts["forced_actions"].sum() == 0 and policy.decide_calls == 1
    monkeypatch.setattr(policy, "ablation", Ablation(sketch_image=False, sketch_primitives=("box",)))
    no_spatial = format_reasoning("I see the blocks.", "pick", None, GOOD)
    agent = fresh(policy, [[True, False, False], [False] * 3], {0: [no_spatial]})
    agent.act(*obs())
    assert agent.memory[0].subtask == "pick" and agent.memory[0].sketch == Sketch(boxes=GOOD.boxes)
    batch = agent._batch(*obs())
    assert not batch["image_mask"][:, 2].any() and not batch["sketch_valid"].any()
    assert not batch[SKETCH_PREFIX + "box_mask"].any() and not batch["images"][:, 2].any()


def test_policy_load_reads_the_run_ablation(policy, tmp_path):
    export = checkpoints.save_export(tmp_path / "export", policy.params, policy.model.config)
    (export / "assets").mkdir()
    (export / "assets" / "tokenizer.model").write_bytes(policy.tokenizer.serialized_model)
    data = {"max_len": 448, "sketch_primitives": ["box", "arrow"], "spatial_reasoning": False}
    (export / "assets" / "config.json").write_text(json.dumps({"data": data}))
    loaded = Policy.load(export)
    assert loaded.ablation == Ablation(sketch_primitives=("box", "arrow"), spatial_reasoning=False)
    (export / "assets" / "config.json").write_text(json.dumps({"data": {"max_len": 448}}))
    assert Policy.load(export).ablation == Ablation()  # runs from before the knobs: everything on
    data["sketch_primitives"] = ["circle"]
    (export / "assets" / "config.json").write_text(json.dumps({"data": data}))
    with pytest.raises(PolicyError, match="config.json: data: sketch_primitives"):
        Policy.load(export)


def test_malformed_sketch_retries_then_keeps_the_previous_sketch(policy):
    bad = ['Temporal: x\nSubtask: grasp\nSpatial: y\nSketch: {"bbox": [[1, 2, 3]]}', "no fields at all"]
    agent = fresh(
        policy,
        [[True, True, False], [False] * 3],
        {0: [reasoning("first", GOOD)], 1: [bad[0], reasoning("fixed", OTHER)]},
        config={"retries": 1},
    )
    agent.act(*obs())
    c = agent.counts
    assert c["parse_failures"].tolist() == [0, 1, 0] and c["retries"].tolist() == [0, 1, 0]
    assert c["fallbacks"].sum() == 0 and agent.memory[1].sketch == OTHER
    # Next decision of row 0: every attempt is malformed -> fallback keeps GOOD and the subtask.
    for _ in range(policy.horizon - 1):
        agent.act(*obs())
    script(policy, [[True, False, False], [False] * 3], {0: bad})
    agent.act(*obs())
    assert agent.counts["fallbacks"].tolist() == [1, 0, 0] and agent.counts["parse_failures"][0] == 2
    assert agent.memory[0].sketch == GOOD and agent.memory[0].subtask == "first"
    assert agent.counts["forced_actions"][0] == 1  # acted on the kept sketch right away


@pytest.mark.parametrize("hold", [None, 0])
def test_after_a_fallback_the_env_acts_through_its_chunk_before_reading_the_gate(policy, hold):
    """A reasoner that never writes a usable sketch decodes once per executed chunk (default hold),
    not at every step; `fallback_hold=0` reads the gate again at the next step."""
    H = policy.horizon
    texts = {i: ["no fields at all"] * (2 * H) for i in range(B)}
    agent = fresh(policy, [[True, False, False]], texts, config={"retries": 0, "fallback_hold": hold})
    for _ in range(H + 1):
        agent.act(*obs())
    calls = agent.counts["reasoning_calls"].tolist()
    assert calls == ([2, 0, 0] if hold is None else [H + 1, 0, 0])  # steps 0 and H, or every step
    assert agent.counts["fallbacks"][0] == calls[0] and agent.counts["action_chunks"][0] == calls[0]


def test_gate_stuck_on_reasoning_is_forced_to_act(policy):
    agent = fresh(
        policy,
        [[True] * 3],
        {i: [reasoning(f"s{k}") for k in range(3)] for i in range(B)},
        config={"max_reasoning_per_step": 2},
    )
    agent.act(*obs())
    assert agent.counts["reasoning_calls"].tolist() == [2, 2, 2]
    assert agent.counts["forced_actions"].tolist() == [1, 1, 1]


def test_hitl_callback_sketch_is_what_gets_rendered(policy):
    seen = []

    def on_sketch(i, observation, proposed):
        seen.append((i, proposed, observation["gt"]))
        return OTHER if i == 2 else None

    agent = fresh(
        policy, [[False, False, True], [False] * 3], {2: [reasoning("pick", GOOD)]}, on_sketch=on_sketch
    )
    agent.act(*obs(), extras=[{"gt": i} for i in range(B)])
    assert seen == [(2, GOOD, 2)]
    assert agent.memory[2].sketch == OTHER and agent.counts["hitl_corrections"].tolist() == [0, 0, 1]
    assert "Sketch: " + OTHER.to_json() in agent.memory[2].reasoning
    batch = agent._batch(*obs())
    want = to_arrays(OTHER, policy.sketch_spec, width=S, height=S)
    np.testing.assert_array_equal(batch[SKETCH_PREFIX + "boxes"][2], want.boxes)
    assert batch["image_mask"][:, 2].tolist() == [False, False, True]


def test_hitl_callback_replaces_a_sketch_that_did_not_parse(policy):
    """A human is asked about a failed reasoning too (proposal None): its sketch and subtask are used and
    nothing falls back; a callback that gives none keeps the fallback."""
    seen = []

    def on_sketch(i, observation, proposed):
        seen.append((i, proposed, observation["proposed_subtask"]))
        return (OTHER, "fixed") if i == 0 else None

    agent = fresh(
        policy,
        [[True, True, False], [False] * 3],
        {0: ["no fields at all"], 1: ["no fields at all"]},
        config={"retries": 0},
        on_sketch=on_sketch,
    )
    agent.act(*obs())
    c = agent.counts
    assert seen == [(0, None, ""), (1, None, "")]
    assert c["parse_failures"].tolist() == [1, 1, 0] and c["fallbacks"].tolist() == [0, 1, 0]
    assert c["hitl_corrections"].tolist() == [1, 0, 0]
    assert agent.memory[0].sketch == OTHER and agent.memory[0].subtask == "fixed"
    assert agent.memory[1].sketch is None
    assert OracleCorrector()(0, {"gt_sketch": GOOD, "gt_subtask": "pick"}, None) == (GOOD, "pick")


def test_invalid_hitl_sketch_is_rejected_and_the_proposal_kept(policy):
    outside = Sketch(boxes=((10, 10, 500, 500),))
    agent = fresh(
        policy, [[True, False, False], [False] * 3], {0: [reasoning("pick")]}, on_sketch=lambda *_: outside
    )
    agent.act(*obs())
    assert agent.memory[0].sketch == GOOD and agent.counts["hitl_rejected"].tolist() == [1, 0, 0]


def test_ablations(policy):
    agent = fresh(
        policy,
        [[True] * 3, [False] * 3] * 3,
        {i: [reasoning("a", GOOD), reasoning("b", OTHER)] for i in range(B)},
        config={"ablate": "task_level"},
    )
    agent.act(*obs())
    for _ in range(policy.horizon):
        script(policy, [[True] * 3, [False] * 3], {i: [reasoning("b", OTHER)] for i in range(B)})
        agent.act(*obs())
    assert all(m.sketch == GOOD and m.subtask == "b" for m in agent.memory)  # text moves on, sketch stays
    agent = fresh(
        policy,
        [[True] * 3, [False] * 3],
        {i: [reasoning("a")] for i in range(B)},
        config={"ablate": "no_sketch"},
    )
    agent.act(*obs())
    batch = agent._batch(*obs())
    assert batch["image_mask"][:, 2].all() and not batch[SKETCH_PREFIX + "box_mask"].any()


def test_ground_sketch_puts_the_models_answers_to_stage1_questions_into_the_sketch(policy, monkeypatch):
    """`ground_sketch`: after the reasoning, one batched question call per primitive the sketch has, with
    stage 1's prompt for the new subtask; answers with the right count of numbers replace the box / grasp
    point, the arrow is re-anchored, an answer without numbers keeps the reasoning's goal star."""
    asked, answer = [], policy.answer
    monkeypatch.setattr(
        policy,
        "answer",
        lambda im, qs, act: asked.append([q for q, a in zip(qs, act) if a]) or answer(im, qs, act),
    )
    texts = {0: [reasoning("pick the red block."), "[12, 14, 28, 30]", "(21, 22)", "the goal"]}
    agent = fresh(policy, [[True, False, False]] * 4 + [[False] * 3], texts, config={"ground_sketch": True})
    agent.act(*obs())
    m = agent.memory[0]
    want = Sketch(
        boxes=((12, 14, 28, 30),), points=((21, 22),), star_points=((40, 40),), arrows=((21, 22, 40, 40),)
    )
    assert m.sketch == want and "Sketch: " + want.to_json() in m.reasoning
    assert agent.counts["grounded_primitives"].tolist() == [2, 0, 0]
    assert asked == [
        [question_prompt(role, "pick the red block")] for role in ("object box", "grasp point", "goal point")
    ]
    assert asked[0][0] == (  # the text stage 1 trains on (`corpora.stage1_samples`)
        "Locate the object to move for: pick the red block. Give its bounding box [x1, y1, x2, y2]. "
        "Answer in pixel coordinates of the image."
    )
    assert agent.memory[1].sketch is None and agent.counts["reasoning_calls"].tolist() == [1, 0, 0]
    # A second box is the reference object; answers that do not parse leave the sketch as it was.
    two = Sketch(boxes=((1, 1, 9, 9), (20, 20, 30, 30)), points=((5, 5),))
    assert grounded(two, {"reference box": "[21, 22, 31, 32]", "grasp point": None}) == (
        Sketch(boxes=((1, 1, 9, 9), (21, 22, 31, 32)), points=((5, 5),)),
        1,
    )
    assert questions("x", Sketch(points=((1, 2),))).keys() == {"grasp point"}


def test_oracle_corrector():
    oracle = OracleCorrector(tau=0.5)
    assert oracle(0, {"gt_sketch": GOOD}, GOOD) == GOOD
    assert oracle(0, {"gt_sketch": GOOD}, OTHER) == GOOD  # IoU 0 -> ground truth
    assert oracle(0, {"gt_sketch": GOOD}, Sketch()) == GOOD  # no box at all
    near = Sketch(boxes=((11, 11, 31, 31),))
    assert oracle(0, {"gt_sketch": GOOD}, near) == near
    assert oracle(0, {"gt_sketch": None}, near) == near  # no usable ground truth: keep the proposal
    with pytest.raises(KeyError, match="gt_sketch"):
        oracle(3, {}, near)
    with pytest.raises(ValueError, match="tau"):
        OracleCorrector(tau=0.0)
    judge = OracleCorrector(on_target=lambda sketch, gt: sketch.points == gt.points)  # replaces the box rule
    moved = Sketch(boxes=GOOD.boxes, points=((25, 25),))
    assert judge(0, {"gt_sketch": GOOD}, moved) == GOOD and oracle(0, {"gt_sketch": GOOD}, moved) == moved
    assert judge(0, {"gt_sketch": GOOD}, OTHER) == GOOD and judge(0, {"gt_sketch": GOOD}, GOOD) == GOOD


def test_bad_config_and_inputs(policy):
    with pytest.raises(ValueError, match="ablate"):
        AgentConfig(ablate="nothing")
    with pytest.raises(ValueError, match="replan_every"):
        AgentConfig(replan_every=0)
    agent = fresh(policy, [[False] * 3], {})
    with pytest.raises(ValueError, match="2 observations for 3 envs"):
        agent.act(*(x[:2] for x in obs()))
