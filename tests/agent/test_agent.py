"""The See-Think-Sketch-Act loop: gate handling, retries and fallback on malformed sketches, the
human-in-the-loop callback, the oracle corrector, ablations. The model is the real `tiny` network
(random weights); its gate and reasoning are scripted so every branch is exercised deterministically."""

import json

import jax
import numpy as np
import pytest

from sketcher_jax import checkpoints
from sketcher_jax.agent import AgentConfig, OracleCorrector, Policy, PolicyError, SketchAgent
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


def test_bad_config_and_inputs(policy):
    with pytest.raises(ValueError, match="ablate"):
        AgentConfig(ablate="nothing")
    with pytest.raises(ValueError, match="replan_every"):
        AgentConfig(replan_every=0)
    agent = fresh(policy, [[False] * 3], {})
    with pytest.raises(ValueError, match="2 observations for 3 envs"):
        agent.act(*(x[:2] for x in obs()))
