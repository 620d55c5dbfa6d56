"""`SketchAgent.act_chunk` (one decision per call, the whole chunk back: what the policy server serves)
and `on_sketch` answers that also edit the subtask. The real `tiny` network with random weights; the
gate and the reasoning text are scripted."""

import jax
import numpy as np
import pytest

from sketcher_jax.agent import AgentConfig, SketchAgent
from sketcher_jax.sketch import Sketch
from sketcher_jax.text import format_reasoning
from tests.agent._scripted import scripted_policy

B, S, P = 2, 64, 13
GOOD = Sketch(boxes=((10, 10, 30, 30),), points=((20, 20),))
EDITED = Sketch(boxes=((10, 10, 40, 44),), points=((20, 20),))


@pytest.fixture(scope="module")
def policy():
    return scripted_policy(max_reasoning_tokens=120)


def obs(seed=0):
    base = np.random.default_rng(seed).integers(0, 255, (B, S, S, 3), dtype=np.uint8)
    return base, base[:, ::-1].copy(), np.zeros((B, P), np.float32)


def agent_for(policy, gates, texts, config=None, **kw):
    policy.script(gates, texts)
    agent = SketchAgent(policy, config or AgentConfig(), action_dim=5, **kw)
    agent.reset(["stack the blocks"] * B, jax.random.key(1))
    return agent


def test_act_chunk_decides_every_call_and_returns_the_whole_chunk(policy):
    text = format_reasoning("I see blocks.", "pick the red block", "it is left", GOOD)
    agent = agent_for(policy, [[True, False], [False, False]], {0: [text]})
    chunk = agent.act_chunk(*obs())
    assert chunk.shape == (B, policy.horizon, 5) and chunk.dtype == np.float32 and np.isfinite(chunk).all()
    assert all(len(m.queue) == 0 for m in agent.memory)
    assert agent.memory[0].subtask == "pick the red block" and agent.memory[0].sketch == GOOD
    assert agent.counts["reasoning_calls"].tolist() == [1, 0] and policy.decide_calls == 2
    agent.act_chunk(*obs(1))  # a new decision although nothing is queued
    assert policy.decide_calls == 3 and agent.counts["action_chunks"].tolist() == [2, 2]
    # Leftovers of `act` are dropped: act_chunk always decides afresh.
    agent.act(*obs())
    assert len(agent.memory[0].queue) == policy.horizon - 1
    assert agent.act_chunk(*obs()).shape == (B, policy.horizon, 5) and policy.decide_calls == 5


def test_act_chunk_with_replan_every(policy):
    agent = agent_for(policy, [[False, False]], {}, AgentConfig(replan_every=2))
    assert agent.act_chunk(*obs()).shape == (B, 2, 5)
    with pytest.raises(ValueError, match="1 observations for 2 envs"):
        agent.act_chunk(*(x[:1] for x in obs()))


def test_on_sketch_may_edit_the_subtask(policy):
    seen = []

    def on_sketch(i, observation, proposed):
        seen.append((i, observation["proposed_subtask"], proposed))
        return (EDITED, "  pick the  blue block ") if i == 0 else (None, None)

    texts = {i: [format_reasoning("t", "pick the red block", "s", GOOD)] for i in range(B)}
    agent = agent_for(policy, [[True, True], [False, False]], texts, on_sketch=on_sketch)
    agent.act_chunk(*obs())
    assert seen == [(0, "pick the red block", GOOD), (1, "pick the red block", GOOD)]
    m0, m1 = agent.memory
    assert m0.sketch == EDITED and m0.subtask == "pick the blue block"
    assert "Subtask: pick the blue block" in m0.reasoning and "Sketch: " + EDITED.to_json() in m0.reasoning
    assert m1.sketch == GOOD and m1.subtask == "pick the red block"
    assert agent.counts["hitl_corrections"].tolist() == [1, 0]  # one correction, sketch and text together
