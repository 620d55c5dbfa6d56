"""Editor test helpers: a real `Policy` (tiny config, tokenizer, sketch spec, batch building) whose
model calls are scripted (no compilation), a synthetic scene and dataset."""

import numpy as np

from sketcher_jax.agent import Policy
from sketcher_jax.data.episodes import Episode, write_dataset
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.text import Tokenizer

S = 64


class ScriptedPolicy(Policy):
    """decide / reason / act follow a script and record the batches they get: `gates[call]` per row
    (True = <BOR>), `texts[row]` the reasoning texts; actions are zeros."""

    def __init__(self):
        super().__init__(SketcherModel(get_model_config("tiny")), None, Tokenizer(), max_len=448)
        self.gates, self.texts, self.batches = [[False]], {}, []
        c = self.model.config

        def decide(params, batch, force):
            want = self.gates[min(len(self.batches), len(self.gates) - 1)]
            self.batches.append(batch)
            gate = np.where(np.asarray(force), c.boa_id, np.where(want, c.bor_id, c.boa_id))
            return None, None, gate, None

        def reason(params, cache, logits, rng, active, temperature):
            B, R = len(active), self.max_reasoning_tokens
            tokens, lengths = np.full((B, R), self.tokenizer.pad_id, np.int32), np.zeros(B, np.int32)
            for i in np.flatnonzero(np.asarray(active)):
                ids = [*self.tokenizer.encode(self.texts[i].pop(0)), self.tokenizer.eor_id][:R]
                tokens[i, : len(ids)], lengths[i] = ids, len(ids)
            return tokens, lengths

        def act(params, cache, state, rng):
            return np.zeros((len(self.batches[-1]["state"]), self.horizon, c.action_dim), np.float32)

        self.decide, self.reason, self.act = decide, reason, act


def scene(seed=0):
    """A 64x64 'table' with three coloured blocks (something to look at in the screenshots)."""
    img = np.full((S, S, 3), (205, 170, 125), np.uint8)
    img[: S // 4] = (80, 90, 110)
    rng = np.random.default_rng(seed)
    for color, (x, y) in zip(((220, 40, 40), (40, 80, 220), (230, 200, 30)), ((14, 30), (36, 34), (48, 20))):
        x, y = x + int(rng.integers(-2, 3)), y + int(rng.integers(-2, 3))
        img[y : y + 8, x : x + 8] = color
    return img


def make_dataset(path, episodes=2, steps=12):
    eps = []
    for e in range(episodes):
        frames = np.stack([np.roll(scene(e), t, axis=1) for t in range(steps)])
        eps.append(
            Episode(
                base_rgb=frames,
                wrist_rgb=frames[:, ::2, ::2],
                state=np.zeros((steps, 13), np.float32),
                action=np.zeros((steps, 5), np.float32),
                language_instruction=f"stack the blocks ({e})",
            )
        )
    write_dataset(path, eps, name="editor-test", episodes_per_shard=1)
    return path
