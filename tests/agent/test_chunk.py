"""`SketchAgent.act_chunk` (one decision per call, the whole chunk back: what the policy server serves)
and `on_sketch` answers that also edit the subtask. The real `tiny` network with random weights; the
gate and the reasoning text are scripted."""

import jax
import numpy as np
import pytest

from sketcher_jax.agent import AgentConfig, Policy, SketchAgent
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.sketch import Sketch
from sketcher_jax.text import Tokenizer, format_reasoning

B, S, P = 2, 64, 13
GOOD = Sketch(boxes=((10, 10, 30, 30),), points=((20, 20),))
EDITED = Sketch(boxes=((10, 10, 40, 44),), points=((20, 20),))


class Scripted(Policy):
    """Gate per decide call from `gates` (True = <BOR>), reasoning texts from `texts[row]`."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.gates, self.texts, self.decide_calls = [[False] * B], {}, 0
        real_decide = self.decide

        def decide(params, batch, force):
            cache, logits, _, state = real_decide(params, batch, force)
            want = self.gates[min(self.decide_calls, len(self.gates) - 1)]
            self.decide_calls += 1
            c = self.model.config
            gate = np.where(np.asarray(force), c.boa_id, np.where(want, c.bor_id, c.boa_id))
            return cache, logits, gate, state

        def reason(params, cache, logits, rng, active, temperature):
            R = self.max_reasoning_tokens
            tokens, lengths = np.full((B, R), self.tokenizer.pad_id, np.int32), np.zeros(B, np.int32)
            for i in np.flatnonzero(np.asarray(active)):
                ids = [*self.tokenizer.encode(self.texts[i].pop(0)), self.tokenizer.eor_id][:R]
                tokens[i, : len(ids)], lengths[i] = ids, len(ids)
            return tokens, lengths

        self.decide, self.reason = decide, reason


@pytest.fixture(scope="module")
def policy():
    model = SketcherModel(get_model_config("tiny"))
    return Scripted(model, model.init(jax.random.key(0)), Tokenizer(), max_len=448, max_reasoning_tokens=120)


def obs(seed=0):
    base = np.random.default_rng(seed).integers(0, 255, (B, S, S, 3), dtype=np.uint8)
    return base, base[:, ::-1].copy(), np.zeros((B, P), np.float32)


def agent_for(policy, gates, texts, config=None, **kw):
    policy.gates, policy.texts, policy.decide_calls = gates, {i: list(t) for i, t in texts.items()}, 0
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
