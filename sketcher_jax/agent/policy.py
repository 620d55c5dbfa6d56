"""A trained Action-Sketcher as a batched policy: model + params + the assets that map observations to
model inputs and model outputs to env actions.

`Policy` owns three jitted functions, each compiled once per batch size:
  decide(params, batch, force_action) -> KV cache after the gate, next-token logits, gate token i32[B]
  reason(params, cache, logits, rng, active, temperature) -> reasoning tokens i32[B, R], lengths i32[B]
  act(params, cache, state, rng) -> action chunk f32[B, H, A] (normalised model space)
Rows that do not need a call still ride along (static shapes, no per-env model call); `reason` stops
as soon as every *active* row emitted <EOR>. `rng` is one key for the batch or one key per row
(`models.model.keys_per_row`; each shape compiles once), drawn from per-row streams with the jitted
`draw(streams, rows)` -> (streams advanced where rows, keys). The sketch image is built exactly as in
training (`model_inputs.model_batch` renders the sketch onto the reference view inside `decide`).

Inference runs the layers unrolled (`unroll_layers`, on by default): a model trained under `nn.scan`
gets its stacked layer parameters split once, when `params` is set, and the decode loop then reads each
layer's weights in place instead of slicing them out of the stack at every token (`small` on 2 CPU
cores: 42 -> 7.7 ms per reasoning token; benchmarks/RESULTS.md, issue 15). Always pass `policy.params`.
`quantize="int8"` stores the Gemma trunk's matrices as int8 with per-channel scales
(`models.quantize`): half the bytes of bf16 weights (pi0 on an H100: 2.00 against 2.66 ms per reasoning
token at batch 1); an option, since some greedy reasonings of a trained model change under it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sketcher_jax import checkpoints
from sketcher_jax.checkpoints import flatten, unflatten
from sketcher_jax.data.normalize import Mode, NormStats, load_norm_stats, normalize, unnormalize
from sketcher_jax.data.samples import (
    NUM_IMAGES,
    SKETCH_FIELDS,
    SKETCH_PREFIX,
    Ablation,
    pad_dims,
    resize,
)
from sketcher_jax.data.transforms import PolicyIO
from sketcher_jax.model_inputs import model_batch
from sketcher_jax.models import ModelConfig, SketcherModel
from sketcher_jax.models.quantize import check_mode, quantize_params
from sketcher_jax.sketch import Sketch, SketchSpec, to_arrays
from sketcher_jax.text import SequenceBuilder, Tokenizer
from sketcher_jax.text.tokenizer import PALIGEMMA_SPECIAL
from sketcher_jax.weights.mapping import unstack_layers


class PolicyError(ValueError):
    """An export or its assets cannot be used as a policy (names the file and the problem)."""


def load_tokenizer(assets: Path, preset: str, mcfg: ModelConfig, numbers: int = 0) -> Tokenizer:
    """The run's tokenizer from assets/tokenizer.model (+ its `tokenizer_numbers`), checked against the
    model's special ids and vocabulary."""
    path = assets / "tokenizer.model"
    if not path.is_file():
        raise PolicyError(f"{path} is missing: export the run with `python -m train.export`")
    special = PALIGEMMA_SPECIAL if preset == "paligemma" else None
    tok = Tokenizer.from_serialized(path.read_bytes(), special, numbers=numbers)
    if tok.vocab_size > mcfg.vocab_size:
        raise PolicyError(
            f"{path}: the tokenizer has {tok.vocab_size} ids ({tok.numbers} number tokens), more than the "
            f"model's vocab_size {mcfg.vocab_size}"
        )
    got = (tok.bor_id, tok.eor_id, tok.boa_id, tok.pad_id)
    want = (mcfg.bor_id, mcfg.eor_id, mcfg.boa_id, mcfg.pad_id)
    if got != want:
        raise PolicyError(f"{path}: special ids (bor, eor, boa, pad) {got} differ from the model's {want}")
    return tok


@jax.jit
def _draw(streams: jax.Array, rows: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per row of key[B] `streams`: its next key; streams advance only where bool[B] `rows`."""
    pairs = jax.vmap(jax.random.split)(streams)
    return jnp.where(rows, pairs[:, 0], streams), pairs[:, 1]


class Policy:
    """See the module docstring. Build with `Policy.load(export_dir)` or directly from params (the
    in-training evaluation does that with the live, possibly sharded, parameters)."""

    draw = staticmethod(_draw)  # jitted once for every policy (it holds no parameters)

    def __init__(
        self,
        model: SketcherModel,
        params,
        tokenizer: Tokenizer,
        *,
        max_len: int,
        norm_stats: NormStats | None = None,
        norm_mode: Mode = "quantile",
        sketch_spec: SketchSpec | None = None,
        max_reasoning_tokens: int | None = None,
        num_flow_steps: int = 10,
        io: PolicyIO | None = None,
        ablation: Ablation | None = None,
        unroll_layers: bool = True,
        quantize: str | None = None,
    ):
        c = model.config
        if c.num_images != NUM_IMAGES:
            raise PolicyError(
                f"the agent feeds {NUM_IMAGES} images (base, wrist, sketch); the model takes {c.num_images}"
            )
        self._unroll = unroll_layers and c.scan
        try:
            self.quantize = check_mode(quantize)
        except ValueError as e:
            raise PolicyError(str(e)) from None
        self.model = SketcherModel(c.replace(scan=False)) if self._unroll else model
        self.params, self.tokenizer = params, tokenizer
        self.sequences = SequenceBuilder(
            tokenizer,
            max_len=max_len,
            tokens_per_image=c.vision.num_patches,
            action_tokens=1 + c.action_horizon,
        )
        self.text_len = self.sequences.text_len(NUM_IMAGES)
        self.max_reasoning_tokens = int(max_reasoning_tokens or self.text_len)
        if self.max_reasoning_tokens < 1:
            raise PolicyError(f"max_reasoning_tokens must be >= 1, got {max_reasoning_tokens}")
        self.norm_stats, self.norm_mode, self.io = norm_stats, norm_mode, io or PolicyIO()
        self.sketch_spec = sketch_spec or SketchSpec()
        self.ablation = ablation or Ablation()  # what the run trained with (the agent follows it)
        self.num_flow_steps = int(num_flow_steps)
        self.image_size = c.vision.image_size
        self.horizon = c.action_horizon
        self._prompts: dict[tuple, dict[str, np.ndarray]] = {}
        self.decide = jax.jit(self._decide)
        self.reason = jax.jit(self._reason)
        self.act = jax.jit(self._act)

    @classmethod
    def load(cls, path: str | os.PathLike, *, shardings=None, max_len: int | None = None, **kwargs) -> Policy:
        """A policy from a `train.export` directory (params + model_config.json + assets/); what the run
        trained with (`PolicyIO`, `Ablation`) comes from assets/config.json's `data` section."""
        path = Path(path).expanduser()
        params, mcfg, _ = checkpoints.load_export(path, shardings=shardings)
        assets = path / "assets"
        cfg_file = assets / "config.json"
        cfg = {}
        if cfg_file.is_file():
            try:
                cfg = json.loads(cfg_file.read_text())
            except json.JSONDecodeError as e:
                raise PolicyError(f"{cfg_file} is not valid JSON: {e}") from None
        if max_len is None:
            max_len = cfg.get("data", {}).get("max_len")
            if max_len is None:
                raise PolicyError(f"{cfg_file} gives no data.max_len; pass max_len= explicitly")
        tokenizer = load_tokenizer(
            assets, cfg.get("tokenizer_preset", "auto"), mcfg, cfg.get("tokenizer_numbers", 0)
        )
        stats_file = assets / "norm_stats.json"
        stats = load_norm_stats(stats_file) if stats_file.is_file() else None
        kwargs.setdefault("io", PolicyIO.from_config(cfg.get("data", {})))
        if "ablation" not in kwargs:
            try:
                kwargs["ablation"] = Ablation.from_config(cfg.get("data", {}))
            except ValueError as e:
                raise PolicyError(f"{cfg_file}: data: {e}") from None
        return cls(SketcherModel(mcfg), params, tokenizer, max_len=int(max_len), norm_stats=stats, **kwargs)

    @property
    def params(self):
        """The parameters the jitted calls take, in `self.model`'s layout."""
        return self._params

    @params.setter
    def params(self, params) -> None:
        """Accepts the trained (scanned) layout; splits the stacked layers when unrolling and quantises
        the trunk's matrices under `quantize`."""
        if self._unroll and params is not None:
            params = unflatten(unstack_layers(flatten(params), self.model.config))
        if self.quantize and params is not None:
            params = quantize_params(params, self.quantize)
        self._params = params

    # -- host-side conversions -------------------------------------------------------------------

    def model_state(self, state: np.ndarray) -> np.ndarray:
        """Env proprio f32[B, P] -> normalised, padded model state f32[B, action_dim] (the dims
        `io` keeps)."""
        state = self.io.state(state)
        if self.norm_stats is not None:
            state = normalize(state, self.norm_stats.state, self.norm_mode)
        width = self.model.config.action_dim
        if self.io.sketch_state and state.shape[-1] > self.io.state_room(width):
            raise ValueError(
                f"state has {state.shape[-1]} dims; with the sketch in the state only "
                f"{self.io.state_room(width)} of action_dim={width} are free"
            )
        return pad_dims(state.astype(np.float32), width, what="state")

    def env_actions(self, chunk: np.ndarray, action_dim: int, state: np.ndarray) -> np.ndarray:
        """Model chunk f32[B, H, action_dim_model] -> env actions f32[B, H, action_dim] (unnormalised,
        deltas added to the env proprio `state` f32[B, P] the chunk was predicted from)."""
        a = np.asarray(chunk, np.float32)[..., :action_dim]
        if self.norm_stats is not None:
            if self.norm_stats.action.dim != action_dim:
                raise ValueError(
                    f"norm stats describe {self.norm_stats.action.dim} action dims, the env has {action_dim}"
                )
            a = unnormalize(a, self.norm_stats.action, self.norm_mode)
        return self.io.to_env(a, state)

    def prompt(self, instruction: str, history, subtask: str | None) -> dict[str, np.ndarray]:
        """Prefix-only text (the model picks the gate): tokens i32[L], input_mask / ar_mask bool[L].
        Memoised: an env's prompt changes only when it reasons, but it is asked for at every decision."""
        key = (instruction, tuple(history), subtask)
        if key not in self._prompts:
            if len(self._prompts) >= 4096:
                self._prompts.clear()
            seq = self.sequences.build(
                num_images=NUM_IMAGES, instruction=instruction, history=key[1], subtask=subtask, mode="prefix"
            )
            self._prompts[key] = {"tokens": seq.tokens, "input_mask": seq.input_mask, "ar_mask": seq.ar_mask}
        return self._prompts[key]

    def sketch_fields(self, sketch: Sketch | None, width: int, height: int) -> dict[str, np.ndarray]:
        """sketch/* arrays of one sketch in a (width x height) frame (an empty sketch for None)."""
        arrays = to_arrays(sketch or Sketch(), self.sketch_spec, width=width, height=height)
        return {SKETCH_PREFIX + f: np.asarray(getattr(arrays, f)) for f in SKETCH_FIELDS}

    def batch(
        self,
        base: np.ndarray,
        wrist: np.ndarray,
        reference: np.ndarray,
        sketch_valid: np.ndarray,
        sketches: list[dict[str, np.ndarray]],
        prompts: list[dict[str, np.ndarray]],
        state: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """The sample-dict batch `decide` takes (same keys as training samples). Images u8[B, S, S, 3]
        at any size (resized to the model's); reference = the view each sketch was drawn on."""
        S = self.image_size
        imgs = np.stack(
            [np.stack([resize(b, S), resize(w, S), resize(r, S)]) for b, w, r in zip(base, wrist, reference)]
        )
        B, L, (H, A) = len(imgs), self.text_len, (self.horizon, self.model.config.action_dim)
        out = {
            "images": imgs,
            "image_mask": np.stack([np.ones(B, bool), np.ones(B, bool), np.asarray(sketch_valid, bool)], 1),
            "sketch_valid": np.asarray(sketch_valid, bool),
            "state": self.model_state(state),
            "loss_mask": np.zeros((B, L), bool),
            "actions": np.zeros((B, H, A), np.float32),
            "action_mask": np.zeros((B, H, A), bool),
        }
        for key in ("tokens", "input_mask", "ar_mask"):
            out[key] = np.stack([p[key] for p in prompts])
        for key in sketches[0]:
            out[key] = np.stack([s[key] for s in sketches])
        return out

    def answer(self, images: np.ndarray, questions: list[str], active: np.ndarray) -> list[str | None]:
        """Greedy answers to text questions about images u8[B, H, W, 3], asked as stage 1 trains them (the
        image in slot 0, the other slots masked, no sketch, no history): one `decide` and one `reason`
        call of B rows; the decoded text per row, None where `active` is False or the gate did not
        choose to reason."""
        S, B = self.image_size, len(images)
        blank, none = np.zeros((B, S, S, 3), np.uint8), np.zeros(B, bool)
        stats = self.norm_stats.state.dim if self.norm_stats is not None else 1
        P = self.io.state_dims or stats  # the state is zero (stage 1 has none); any width `io` accepts
        prompts = [self.prompt(q, (), None) for q in questions]
        batch = self.batch(
            images,
            blank,
            blank,
            none,
            [self.sketch_fields(None, S, S)] * B,
            prompts,
            np.zeros((B, P), np.float32),
        )
        batch["image_mask"] = np.stack([~none, none, none], 1)  # stage 1: slot 0 only
        cache, logits, gate, _ = self.decide(self.params, batch, none)
        active = np.asarray(active, bool) & (np.asarray(gate) == self.model.config.bor_id)
        keys = jax.random.split(jax.random.key(0), B)  # one per row, as the agent's: no extra compile
        tokens, lengths = self.reason(self.params, cache, logits, keys, active, np.zeros(B, np.float32))
        tokens, lengths = np.asarray(tokens), np.asarray(lengths)
        decode = lambda i: self.tokenizer.decode(tokens[i, : max(lengths[i] - 1, 0)].tolist())  # noqa: E731
        return [decode(i) if active[i] else None for i in range(B)]

    # -- jitted model calls ------------------------------------------------------------------------

    def _decide(self, params, batch, force_action):
        model, c = self.model, self.model.config
        obs = model_batch(batch, sketch_in_state=self.io.sketch_state).obs
        cache, gate_logits = model.prefill(params, obs, max_decode_len=1 + self.max_reasoning_tokens)
        choice = jnp.where(gate_logits[:, 0] > gate_logits[:, 1], c.bor_id, c.boa_id)
        gate = jnp.where(force_action, c.boa_id, choice).astype(jnp.int32)
        logits, cache = model.decode_step(params, cache, gate)
        return cache, logits, gate, obs.state

    def _reason(self, params, cache, logits, rng, active, temperature):
        tokens, lengths, _ = self.model.generate(
            params,
            cache,
            logits,
            rng,
            max_len=self.max_reasoning_tokens,
            temperature=temperature,
            active=active,
        )
        return tokens, lengths

    def _act(self, params, cache, state, rng):
        return self.model.sample_actions(params, cache, state, rng, num_steps=self.num_flow_steps)
