"""Train / inference parity: the agent, replayed over episodes with the model's outputs scripted to the
training targets, builds at every decision exactly the model input of the training sample of that step
(prefix tokens and masks, the three images, image mask, sketch arrays, state).

The gate of every decision is the training label of the step (<BOR> on a reasoning step until the
agent has reasoned there, <BOA> after) and the reasoning tokens are the target's. No network runs:
`decide` / `reason` / `act` are replaced, the rest (memory, prompts, sketch parsing and validation,
reference views, state transform) is the agent's own code. Episodes: synthetic ones (two subtasks, with
and without a re-plan at a scene change, 32 px fed to a 64 px model) under every ablation, and MJX
place_cups_on_plates (32 px, disturbed and undisturbed)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from mjx_envs import generate
from sketcher_jax.agent import AgentConfig, Policy, SketchAgent
from sketcher_jax.data import Episode, EpisodeReader, PolicyIO, SampleBuilder, SampleConfig, write_dataset
from sketcher_jax.data.episodes import Replan
from sketcher_jax.data.samples import SKETCH_FIELDS, SKETCH_PREFIX, Ablation, resize
from sketcher_jax.data.transforms import policy_norm_stats
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.sketch import Sketch
from sketcher_jax.text import SequenceBuilder, Tokenizer
from tests.data import _synthetic as S

MAX_LEN = 448
MODEL = get_model_config("tiny")
INPUTS = ("images", "image_mask", "sketch_valid", "state", *(SKETCH_PREFIX + f for f in SKETCH_FIELDS))


class Replay(Policy):
    """A `Policy` whose model calls follow `expect`, the training samples of the current step in the
    order the agent should meet them: each `decide` checks its batch against the next one and answers
    with that sample's gate; `reason` returns the reasoning sample's target tokens."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.expect: list[dict] = []
        self.step, self.decisions, self.current = -1, 0, None
        self.decide, self.reason, self.act = self._replay_decide, self._replay_reason, self._replay_act

    def _replay_decide(self, params, batch, force):
        assert self.expect, f"step {self.step}: a decision more than training has samples for"
        sample = self.expect.pop(0)
        assert_same_input(batch, sample, self.step)
        self.decisions += 1
        self.current = sample
        c = self.model.config
        gate = c.boa_id if sample["is_action"] or bool(np.asarray(force)[0]) else c.bor_id
        return None, None, np.array([gate], np.int32), batch["state"]

    def _replay_reason(self, params, cache, logits, rng, active, temperature):
        target = self.current["tokens"][self.current["loss_mask"]][1:]  # after <BOR>, up to <EOR>
        tokens = np.full((1, self.max_reasoning_tokens), self.tokenizer.pad_id, np.int32)
        tokens[0, : len(target)] = target
        return tokens, np.array([len(target)], np.int32)

    def _replay_act(self, params, cache, state, rng):
        return np.zeros((1, self.horizon, self.model.config.action_dim), np.float32)


def assert_same_input(batch: dict, sample: dict, t: int) -> None:
    """The agent's batch (one row) is the training sample's model input: its prefix (the agent asks
    for the gate, so it has no suffix) and every image, sketch and state array."""
    prefix = sample["input_mask"] & ~sample["ar_mask"]
    kind = "action" if sample["is_action"] else "reasoning"
    np.testing.assert_array_equal(batch["input_mask"][0], prefix, err_msg=f"step {t} ({kind}): input_mask")
    assert not batch["ar_mask"][0].any(), f"step {t}: the agent's prompt has a suffix"
    np.testing.assert_array_equal(
        batch["tokens"][0][prefix], sample["tokens"][prefix], err_msg=f"step {t} ({kind}): prefix tokens"
    )
    for key in INPUTS:
        np.testing.assert_array_equal(batch[key][0], sample[key], err_msg=f"step {t} ({kind}): {key}")


def replay(ep, policy: Replay, builder: SampleBuilder, frame: int) -> SketchAgent:
    """Feeds `ep`'s frames (resized to `frame` px, as an env rendering at the model's size would show
    them) to an agent step by step; every decision is checked by `policy`."""
    agent = SketchAgent(policy, AgentConfig(), action_dim=ep.action.shape[1])
    agent.reset([ep.language_instruction], jax.random.key(0))
    reasoning = set(builder.reasoning_steps(ep))
    for t in range(ep.num_steps):
        policy.step = t
        policy.expect = [builder.action(ep, t)]
        if t in reasoning:
            policy.expect.insert(0, builder.reasoning(ep, t))
        base, wrist = resize(ep.base_rgb[t], frame), resize(ep.wrist_rgb[t], frame)
        agent.act(base[None], wrist[None], ep.state[t][None])
        assert not policy.expect, f"step {t}: the agent skipped a training sample's decision"
    return agent


def make(ep_list, tmp_path, io: PolicyIO, ablation: Ablation) -> tuple[Replay, SampleBuilder]:
    """A replay policy and a sample builder that share what a run shares: tokenizer, sequence layout,
    io transform, the dataset's model-space norm stats and the ablation."""
    path = tmp_path / "ds"
    if not path.exists():
        write_dataset(path, ep_list)
    stats = policy_norm_stats(EpisodeReader(path), io, MODEL.action_horizon)
    tok = Tokenizer()
    seq = SequenceBuilder(
        tok,
        max_len=MAX_LEN,
        tokens_per_image=MODEL.vision.num_patches,
        action_tokens=1 + MODEL.action_horizon,
    )
    cfg = SampleConfig(
        MODEL.action_horizon,
        image_size=MODEL.vision.image_size,
        action_dim=MODEL.action_dim,
        io=io,
        ablation=ablation,
    )
    policy = Replay(
        SketcherModel(MODEL), None, tok, max_len=MAX_LEN, norm_stats=stats, io=io, ablation=ablation
    )
    return policy, SampleBuilder(seq, cfg, stats)


def replanned() -> Episode:
    """The synthetic episode with a re-plan at its scene change (step 20): the moving bowl where it is
    at that step, and a spatial reasoning of its own."""
    ep = S.episode()
    (x, y), (gx, gy) = S.trajectories()[20, 1], S.PATHS[1][1]
    sketch = Sketch(
        boxes=((x - S.HALF, y - S.HALF, x + S.HALF + 1, y + S.HALF + 1),),
        points=((x + 0.5, y + 0.5),),
        star_points=((gx + 0.5, gy + 0.5),),
        arrows=((x + 0.5, y + 0.5, gx + 0.5, gy + 0.5),),
    )
    replan = Replan(20, sketch.to_json(), temporal="The bowl moved.", spatial="The box marks it now.")
    return ep.replace(annotation=dataclasses.replace(ep.annotation, replans=(replan,)))


SYNTHETIC_IO = PolicyIO(state_dims=4, delta_action_dims=3)
ABLATIONS = {
    "full": Ablation(),
    "box_only": Ablation(sketch_primitives=("box",)),
    "no_box": Ablation(sketch_primitives=("keypoint", "arrow")),
    "no_spatial": Ablation(spatial_reasoning=False),
    "no_sketch_image": Ablation(sketch_image=False),
    "no_reasoning": Ablation(reasoning=False),
    "task_level": Ablation(task_level_sketch=True),
}


@pytest.mark.parametrize("name", ABLATIONS)
def test_synthetic_episodes_under_every_ablation(name, tmp_path):
    episodes = [S.episode(scene_changes=()), replanned(), S.episode(1)]  # undisturbed, re-plan, old data
    policy, builder = make(episodes, tmp_path, SYNTHETIC_IO, ABLATIONS[name])
    agents = [replay(ep, policy, builder, MODEL.vision.image_size) for ep in episodes]
    for ep, agent in zip(episodes, agents, strict=True):
        m, calls = agent.memory[0], agent.counts["reasoning_calls"][0]
        if name == "no_reasoning":
            assert m.subtask is None and m.sketch is None and calls == 0
            assert agent.counts["forced_actions"][0] == 0
        else:
            subs = ep.annotation.subtasks
            assert m.subtask == subs[-1].text and m.history == [subs[0].text]
            assert calls == len(builder.reasoning_steps(ep))
    if name == "full":  # the re-plan happened: the agent's reference view is the scene-change frame
        assert agents[1].counts["reasoning_calls"][0] == 3  # subtask 0, subtask 1, the re-plan
        np.testing.assert_array_equal(agents[1].memory[0].reference, resize(episodes[1].base_rgb[20], 64))


@pytest.fixture(scope="module")
def mjx_episodes():
    """place_cups_on_plates at 32 px, one of three episodes disturbed (seed 1)."""
    eps = generate.generate_episodes(
        "place_cups_on_plates", 3, seed=1, image_size=32, chunk=3, progress=False, disturb=0.5
    )
    assert len(eps) == 3
    return eps


def test_mjx_episodes_disturbed_and_not(mjx_episodes, tmp_path):
    replans = [len(ep.annotation.replans) for ep in mjx_episodes]
    assert 0 in replans and any(replans), "need disturbed and undisturbed episodes"
    io = PolicyIO(state_dims=6, delta_action_dims=4)
    policy, builder = make(mjx_episodes, tmp_path, io, Ablation())
    for ep in mjx_episodes:
        agent = replay(ep, policy, builder, MODEL.vision.image_size)
        subs = ep.annotation.subtasks
        assert agent.memory[0].subtask == subs[-1].text
        assert agent.counts["reasoning_calls"][0] == len(subs) + len(ep.annotation.replans)
        assert agent.counts["decisions"][0] == ep.num_steps + agent.counts["reasoning_calls"][0]
