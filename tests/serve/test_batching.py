"""Server-side batching: requests of several connections that arrive together are served by one agent
call (padded to 1, 2 or 4 rows; the session policy's calls are compiled once), while every session keeps
its own memory, counters and sampling keys; a bad request or a failed call stays with its own requests."""

import contextlib
import dataclasses

import numpy as np
import pytest

from sketcher_jax.agent import AgentConfig
from sketcher_jax.serve import PolicyServer, ServerConfig, pack, unpack
from sketcher_jax.sketch import Sketch
from sketcher_jax.text import format_reasoning
from tests.serve._client import MAX_BATCH, S, client, obs, request

WAIT_MS = 500.0  # generous: a burst always lands in one batch (it ends early once every session is in)


@contextlib.contextmanager
def serving(policy, editor=None, **changes):
    """A fresh batching server (session ids count from 0) on the shared, already compiled policy."""
    cfg = ServerConfig(port=0, action_dim=5, max_batch=MAX_BATCH, batch_wait_ms=WAIT_MS, warmup=False)
    srv = PolicyServer(policy, dataclasses.replace(cfg, **changes), editor=editor).start()
    try:
        yield srv
    finally:
        srv.stop()


@contextlib.contextmanager
def clients(server, n):
    """n connections, opened in order (session ids in that order)."""
    with contextlib.ExitStack() as stack:
        yield [stack.enter_context(client(server))[0] for _ in range(n)]


def burst(conns, frames):
    """Sends every frame before reading any reply, so that all are queued together; the replies."""
    for ws, frame in zip(conns, frames, strict=True):
        ws.send(frame if isinstance(frame, bytes) else pack(frame))
    replies = [ws.recv(timeout=120) for ws in conns]
    return [r if isinstance(r, str) else unpack(r) for r in replies]


@pytest.fixture(scope="module")
def server(policy):
    cfg = ServerConfig(port=0, action_dim=5, max_batch=MAX_BATCH, batch_wait_ms=WAIT_MS)
    srv = PolicyServer(policy, cfg).start()  # warmup compiles the padded sizes 1, 2, 4
    yield srv
    srv.stop()


def test_requests_arriving_together_share_one_call(server):
    with clients(server, 3) as conns:
        for step in range(2):
            replies = burst(conns, [obs(step)] * 3)  # the same observation for every session
            for r in replies:
                assert r["actions"].shape == (4, 5) and np.isfinite(r["actions"]).all()
                assert r["episode_step"] == step and r["server_timing"]["batch_size"] == 3
                assert r["server_timing"]["queue_ms"] >= 0 and r["server_timing"]["infer_ms"] > 0
            # Each session samples from its own key: three rows, three different chunks.
            a = [r["actions"] for r in replies]
            assert min(np.abs(a[i] - a[j]).max() for i, j in ((0, 1), (0, 2), (1, 2))) > 1e-3
    assert server.metadata["max_batch"] == MAX_BATCH


def test_max_batch_1_serves_one_request_per_call(policy):
    with serving(policy, max_batch=1) as srv, clients(srv, 2) as conns:
        assert [r["server_timing"]["batch_size"] for r in burst(conns, [obs(0), obs(1)])] == [1, 1]


def test_a_request_gets_the_same_reply_alone_and_batched(policy):
    """Session 0's requests served alone, then each in a call with two other sessions: the same keys
    (its own stream), so the same decisions, counters (sampled retries included) and, to float
    tolerance, actions."""
    frames = [obs(t) for t in range(2)]
    with serving(policy) as srv, client(srv) as (ws, _):
        alone = [request(ws, f) for f in frames]
    with serving(policy) as srv, clients(srv, 3) as conns:
        batched = [burst(conns, [f, obs(7), obs(8)])[0] for f in frames]
    for a, b in zip(alone, batched, strict=True):
        assert (a["server_timing"]["batch_size"], b["server_timing"]["batch_size"]) == (1, 3)
        np.testing.assert_allclose(b["actions"], a["actions"], rtol=1e-4, atol=1e-5)
        for key in ("mode", "subtask", "sketch", "reasoning", "history", "episode_step", "counts"):
            assert b[key] == a[key], key


class RecordingEditor:
    """An editor stand-in: records (env, session, instruction) of every proposal, keeps the sketch."""

    def __init__(self):
        self.calls = []

    def attach(self, loop):
        pass

    def __call__(self, env, observation, proposed):
        self.calls.append((env, observation["session"], observation["instruction"]))


def test_sessions_keep_their_own_memory_in_shared_calls(policy, monkeypatch):
    """Two sessions with different prompts reason in the same calls (the reasoning text is scripted per
    prompt, the network's gate says <BOR>): each gets its own subtask, sketch, history and step; a reset
    of one leaves the other's episode alone; the editor hears each row under its own session id."""
    prompts = ("stack the red block", "put the cup on the plate")
    sketches = dict(
        zip(prompts, (Sketch(boxes=((10, 10, 30, 30),)), Sketch(points=((12, 50),))), strict=True)
    )
    tok, made, rows = policy.tokenizer, dict.fromkeys(prompts, 0), []
    decide = policy.decide

    def recording_decide(params, batch, force):
        rows[:] = [tok.decode(t) for t in np.asarray(batch["tokens"])]
        return decide(params, batch, force)

    def scripted_reason(params, cache, logits, rng, active, temperature):
        texts = {}
        for i in np.flatnonzero(active):
            prompt = next(p for p in prompts if p in rows[i])
            made[prompt] += 1
            text = format_reasoning("I see it.", f"{prompt} part {made[prompt]}", "left", sketches[prompt])
            texts[i] = [*tok.encode(text), tok.eor_id]
        tokens = np.full((len(active), max(map(len, texts.values()))), tok.pad_id, np.int32)
        for i, ids in texts.items():
            tokens[i, : len(ids)] = ids
        return tokens, np.array([len(texts.get(i, ())) for i in range(len(active))], np.int32)

    monkeypatch.setattr(policy, "decide", recording_decide)
    monkeypatch.setattr(policy, "reason", scripted_reason)
    editor = RecordingEditor()
    one_reasoning = AgentConfig(max_reasoning_per_step=1)
    with serving(policy, editor, agent=one_reasoning) as srv, clients(srv, 2) as conns:
        steps = [burst(conns, [obs(0, prompt=p) for p in prompts]) for _ in range(2)]
        steps.append(burst(conns, [obs(0, prompt=prompts[0], reset=True), obs(0, prompt=prompts[1])]))
    for replies in steps:
        assert [r["server_timing"]["batch_size"] for r in replies] == [2, 2]
        for r, p in zip(replies, prompts, strict=True):
            assert r["mode"] == "reasoning" and r["sketch"] == sketches[p].to_json()
    a, b = prompts
    got = [[(r["episode_step"], r["subtask"], r["history"]) for r in replies] for replies in steps]
    assert got == [
        [(0, f"{a} part 1", []), (0, f"{b} part 1", [])],
        [(1, f"{a} part 2", [f"{a} part 1"]), (1, f"{b} part 2", [f"{b} part 1"])],
        [(0, f"{a} part 3", []), (2, f"{b} part 3", [f"{b} part 1", f"{b} part 2"])],  # a was reset
    ]
    assert sorted(set(editor.calls)) == [(0, 0, a), (0, 1, b)] and len(editor.calls) == 6


def test_a_bad_request_in_a_burst_fails_alone(server):
    """Session 1 changes its image size mid-episode (refused when its batch is served), session 2 sends
    a request without a prompt (refused before batching); session 0 is served, and the other two go on
    with their episodes."""
    with clients(server, 3) as conns:
        burst(conns, [obs(0)] * 3)
        wide = obs(1, **{"observation/image": np.zeros((S, 2 * S, 3), np.uint8)})
        good, resized, missing = burst(conns, [obs(1), wide, obs(1, prompt=None)])
        assert good["episode_step"] == 1 and good["actions"].shape == (4, 5)
        assert resized.startswith("error: ") and "started with 64x64" in resized
        assert missing.startswith("error: missing observation key 'prompt'")
        after = burst(conns, [obs(2)] * 3)
        assert [r["episode_step"] for r in after] == [2, 1, 1]
        assert [r["server_timing"]["batch_size"] for r in after] == [3, 3, 3]


def test_a_failed_call_fails_its_batch_and_restarts_those_episodes(server, monkeypatch):
    with clients(server, 2) as conns:
        assert [r["episode_step"] for r in burst(conns, [obs(0)] * 2)] == [0, 0]

        def broken(*args):
            raise RuntimeError("the accelerator fell over")

        with monkeypatch.context() as m:
            m.setattr(server.policy, "act", broken)
            for reply in burst(conns, [obs(1)] * 2):
                assert reply.startswith("error: inference failed: RuntimeError: the accelerator fell over")
        assert [r["episode_step"] for r in burst(conns, [obs(2)] * 2)] == [0, 0]


def test_requests_of_another_shape_wait_for_their_own_batch(server):
    with clients(server, 3) as conns:
        wide = obs(0, **{"observation/image": np.zeros((S, 2 * S, 3), np.uint8)})
        replies = burst(conns, [obs(0), wide, obs(0)])
        assert [r["server_timing"]["batch_size"] for r in replies] == [2, 1, 2]


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"max_batch": 0}, "max_batch must be an integer >= 1"),
        ({"max_batch": 2.0}, "max_batch must be an integer >= 1"),
        ({"batch_wait_ms": -1.0}, "batch_wait_ms must be a finite number >= 0"),
        ({"batch_wait_ms": float("nan")}, "batch_wait_ms must be a finite number >= 0"),
        ({"batch_wait_ms": float("inf")}, "batch_wait_ms must be a finite number >= 0"),
        ({"batch_wait_ms": "5"}, "batch_wait_ms must be a finite number >= 0"),
    ],
)
def test_batching_config_errors(changes, match):
    with pytest.raises(ValueError, match=match):
        ServerConfig(**changes)


def test_padded_batch_sizes():
    assert [ServerConfig(max_batch=n).batch_sizes for n in (1, 6, 8)] == [(1,), (1, 2, 4, 6), (1, 2, 4, 8)]
