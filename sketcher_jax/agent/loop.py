"""The See-Think-Sketch-Act agent over a batch of environments.

At every control step every env reads the gate, all together in one batched model call
(`Policy.decide`: prefill + gate), and then pops the next action of its chunk:
  * gate <BOA>: an env whose chunk is used up (or that has just reasoned) samples a new action chunk
    from the cached prefix and executes its first `replan_every` actions (receding horizon); the
    others keep executing theirs;
  * gate <BOR>: decode the reasoning (temporal reasoning, next subtask, spatial reasoning, Visual
    Sketch) with the KV cache, parse and validate it; a malformed or invalid generation is retried
    with sampling up to `retries` times, then the previous sketch is kept (both counted). The human /
    oracle callback `on_sketch` may replace the sketch, also one that did not parse (it is asked with
    the proposal None: a human corrects a failed sketch too). With `ground_sketch`, the model first
    answers stage 1's box and point questions for the new subtask and its answers replace the sketch's
    (`agent.grounding`: self-correction, no ground truth). The sketch is then drawn on the current ego
    view, the finished subtask goes to the history, and the env decides again (now with the new
    sketch image and subtask) until it acts; after `max_reasoning_per_step` reasonings in a row the
    action gate is forced (counted). After a fallback the env acts through one executed chunk
    (`fallback_hold` steps) before its gate is read again: the same frame would fail the same way, and
    a reasoner that cannot write a valid sketch would otherwise decode at every step.
The gate is read at every step, not only when a chunk runs out, because training labels <BOR> exactly
on the frames where a subtask starts or the scene changes (`data.samples`): an agent that looked only
every chunk would reason a few frames late, with a memory and a frame training never paired with a
gate label, and would store a reference view the following action samples never used.
What the export was trained with (`Policy.ablation`) shapes the agent as well: removed primitive kinds
are dropped from every sketch, the sketch image stays masked without it, a task-level sketch keeps the
first one, and a policy trained without reasoning always acts.
Envs in different modes share every call: rows that do not need a call are masked, so the model is
compiled once per batch size and never called per env (with `batch_sizes`, once per listed size: each
call is padded with dummy rows up to the next size, and their outputs are dropped).
Sampling keys: with one key for the batch (`reset(..., key)`) every call draws the batch's next key;
with one typed key per env (key[B], e.g. `jax.random.split(key, B)`) each env's stream advances only
on the calls that sample for it (its reasoning attempts and its action chunks), so an env draws the
same noise whether it runs alone or batched with any others (what the policy server relies on).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sketcher_jax.agent.grounding import ground_sketches
from sketcher_jax.agent.policy import Policy
from sketcher_jax.models.model import keys_per_row
from sketcher_jax.sketch import Sketch, SketchError, validate
from sketcher_jax.text import Reasoning, decode_generation

log = logging.getLogger(__name__)

ABLATIONS = ("no_sketch", "task_level")

# on_sketch(env_index, observation, proposed_sketch) -> the sketch to render and act on (None keeps it),
# or a (sketch, subtask) pair that also replaces the proposed subtask text (subtask None keeps it). The
# proposal is None where the model's reasoning did not parse; then None keeps the previous sketch.
SketchCallback = Callable[
    [int, Mapping[str, Any], "Sketch | None"], "Sketch | tuple[Sketch | None, str | None] | None"
]


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Inference-time knobs.

    Attributes:
      replan_every: actions executed from each chunk before a new one is sampled (None: the whole chunk);
        the gate is read at every step regardless, and a reasoning starts a new chunk at once.
      temperature: reasoning decode temperature of the first attempt (0 = greedy).
      retries: extra attempts, sampled at `retry_temperature`, for a malformed / invalid generation.
      max_reasoning_per_step: reasonings in a row before the action gate is forced.
      fallback_hold: control steps after a fallback (no usable sketch after the retries) during which
        the env acts without reading the gate; None: one executed chunk (`replan_every` or H); 0: none.
      clip_sketch: clamp sketch coordinates that overshoot the image by a little (`validate(clip=)`).
      ablate: None, "no_sketch" (the sketch image shows the view with nothing drawn) or "task_level"
        (only the first sketch of an episode is kept; later reasoning updates the text only).
      ground_sketch: after each accepted reasoning, ask the model stage 1's box and point questions for
        its subtask on the current view and put the answers into the sketch (`agent.grounding`).
    """

    replan_every: int | None = None
    temperature: float = 0.0
    retries: int = 2
    retry_temperature: float = 0.7
    max_reasoning_per_step: int = 2
    fallback_hold: int | None = None
    clip_sketch: bool = True
    ablate: str | None = None
    ground_sketch: bool = False

    def __post_init__(self):
        if self.replan_every is not None and self.replan_every < 1:
            raise ValueError(f"replan_every must be >= 1 or None, got {self.replan_every}")
        if self.retries < 0 or self.max_reasoning_per_step < 1 or (self.fallback_hold or 0) < 0:
            raise ValueError(
                f"retries must be >= 0, max_reasoning_per_step >= 1 and fallback_hold >= 0 or None, got "
                f"{self.retries}, {self.max_reasoning_per_step}, {self.fallback_hold}"
            )
        if self.ablate not in (None, *ABLATIONS):
            raise ValueError(f"ablate must be one of {ABLATIONS} or None, got {self.ablate!r}")


@dataclasses.dataclass
class EnvMemory:
    """What the agent remembers about one env between steps (host side)."""

    instruction: str
    history: list[str] = dataclasses.field(default_factory=list)
    subtask: str | None = None
    sketch: Sketch | None = None
    reference: np.ndarray | None = None  # u8[H, W, 3] ego view the sketch is drawn on
    reasoning: str = ""  # the last accepted reasoning text
    queue: np.ndarray | None = None  # f32[n, A] actions still to execute
    mode: str = "none"  # last gate: "reasoning" / "action"
    streak: int = 0  # reasonings in a row
    hold: int = 0  # control steps left in which the gate is not read (after a fallback)


COUNTERS = (
    "decisions",
    "reasoning_calls",
    "action_chunks",
    "parse_failures",
    "retries",
    "fallbacks",
    "forced_actions",
    "mode_switches",
    "hitl_corrections",
    "hitl_rejected",
    "reasoning_tokens",
    "grounded_primitives",
)
TIMERS = ("prefill_s", "reasoning_s", "action_s", "agent_host_s")


class SketchAgent:
    """Batched See-Think-Sketch-Act loop around a `Policy` (see the module docstring).

    Use: `agent.reset(instructions, rng)` once per batch of episodes, then `agent.act(base, wrist,
    state)` every control step. `agent.memory[i]` holds env i's subtask, sketch and history;
    `agent.counts` per-env counters (`COUNTERS`), `agent.timers` wall seconds (`TIMERS`), `agent.rng`
    the key(s) still to draw from. `batch_sizes` (sorted): pad every model call up to the smallest of
    these sizes that holds the batch, so that a caller whose batch size varies (the policy server)
    compiles only those sizes."""

    def __init__(
        self,
        policy: Policy,
        config: AgentConfig = AgentConfig(),
        *,
        action_dim: int,
        on_sketch: SketchCallback | None = None,
        batch_sizes: Sequence[int] | None = None,
    ):
        self.policy, self.config, self.action_dim, self.on_sketch = policy, config, int(action_dim), on_sketch
        self.batch_sizes = tuple(batch_sizes or ())
        if any(b < 1 for b in self.batch_sizes) or list(self.batch_sizes) != sorted(self.batch_sizes):
            raise ValueError(f"batch_sizes must be positive and sorted, got {self.batch_sizes}")
        self.memory: list[EnvMemory] = []
        self.counts: dict[str, np.ndarray] = {}
        self.timers = dict.fromkeys(TIMERS, 0.0)

    def reset(self, instructions: Sequence[str], rng: jax.Array) -> None:
        """New episodes; `rng` is one key for the batch or one key per env (module docstring)."""
        memory = [EnvMemory(str(text)) for text in instructions]
        self.resume(memory, {k: np.zeros(len(memory), np.int64) for k in COUNTERS}, rng)

    def resume(self, memory: Sequence[EnvMemory], counts: Mapping[str, np.ndarray], rng: jax.Array) -> None:
        """Continues envs whose state is kept elsewhere (the policy server batches its sessions this
        way): the `memory` objects are updated in place, `counts` i64[B] per counter of `COUNTERS` and
        `rng` as in `reset`; read `counts` and `rng` back afterwards."""
        if keys_per_row(rng) and len(rng) != len(memory):
            raise ValueError(f"got {len(rng)} keys for {len(memory)} envs: pass one key or one per env")
        self.memory = list(memory)
        self.counts = {k: np.array(counts[k], np.int64) for k in COUNTERS}
        self.timers = dict.fromkeys(TIMERS, 0.0)
        self.rng = rng

    def _next_key(self, rows: np.ndarray) -> jax.Array:
        """The key of a call that samples for `rows`: the batch's next key, or with one key per env
        each row's next key (only `rows` advance), padded like the call."""
        if not keys_per_row(self.rng):
            self.rng, key = jax.random.split(self.rng)
            return key
        size = self._call_size
        streams, keys = self.policy.draw(_pad(self.rng, size), _pad(rows, size, False))
        self.rng = streams[: len(rows)]
        return keys

    @property
    def _call_size(self) -> int:
        """Rows of every model call: the batch, padded up to the next of `batch_sizes`."""
        n = len(self.memory)
        if not self.batch_sizes:
            return n
        if n > self.batch_sizes[-1]:
            raise ValueError(f"{n} envs are more than the largest of batch_sizes {self.batch_sizes}")
        return next(b for b in self.batch_sizes if b >= n)

    # -- one control step ----------------------------------------------------------------------------

    def act(
        self,
        base: np.ndarray,
        wrist: np.ndarray,
        state: np.ndarray,
        extras: Sequence[Mapping[str, Any]] | None = None,
    ) -> np.ndarray:
        """Next env action f32[B, action_dim] for ego images u8[B, H, W, 3], wrist images and proprio
        f32[B, P] (every env reads the gate first). `extras[i]` is passed to `on_sketch` with env i's
        observation (e.g. 'gt_sketch' for the oracle corrector)."""
        base, wrist, state = self._fill(base, wrist, state, extras, fresh=False)
        out = np.stack([m.queue[0] for m in self.memory])
        for m in self.memory:
            m.queue = m.queue[1:]
        return out

    def act_chunk(
        self,
        base: np.ndarray,
        wrist: np.ndarray,
        state: np.ndarray,
        extras: Sequence[Mapping[str, Any]] | None = None,
    ) -> np.ndarray:
        """A fresh decision for every env (reasoning first where the gate says so), returning the whole
        chunk f32[B, n, action_dim] (n = `replan_every` or the horizon) for clients that execute
        chunks themselves (the openpi protocol). Actions left over from `act` are dropped; the queues
        are empty afterwards."""
        self._fill(base, wrist, state, extras, fresh=True, steps=self._chunk_len)
        out = np.stack([m.queue for m in self.memory])
        for m in self.memory:
            m.queue = m.queue[:0]
        return out

    @property
    def _chunk_len(self) -> int:
        return self.config.replan_every or self.policy.horizon

    def _fill(self, base, wrist, state, extras, *, fresh: bool, steps: int = 1):
        """Every env decides (batched) until it acts; then each has queued actions. `fresh` drops the
        queues first; `steps` control steps are covered (a fallback's hold counts down by them)."""
        if len(base) != len(self.memory):
            raise ValueError(f"got {len(base)} observations for {len(self.memory)} envs; call reset first")
        base, wrist, state = np.asarray(base), np.asarray(wrist), np.asarray(state, np.float32)
        need = np.ones(len(self.memory), bool)
        for m in self.memory:
            m.streak = 0
            if fresh:
                m.queue = None
        while need.any():
            need &= ~self._decide(base, wrist, state, need, extras)
        for m in self.memory:
            m.hold = max(m.hold - steps, 0)
        return base, wrist, state

    def _batch(self, base, wrist, state):
        p, H, W = self.policy, base.shape[1], base.shape[2]
        refs, valid, sketches, prompts = [], [], [], []
        for i, m in enumerate(self.memory):
            has = m.sketch is not None and p.ablation.sketch_image  # trained without: always masked
            refs.append(m.reference if has else np.zeros_like(base[i]))
            valid.append(has)
            drawn = m.sketch if has and self.config.ablate != "no_sketch" else None
            sketches.append(p.sketch_fields(drawn, W, H))
            prompts.append(p.prompt(m.instruction, m.history, m.subtask))
        return p.batch(base, wrist, np.stack(refs), np.array(valid), sketches, prompts, state)

    def _decide(self, base, wrist, state, need, extras) -> np.ndarray:
        """One batched decision for the rows in `need`; returns the rows that act (and have actions: a
        new chunk where the old one is used up or the env has just reasoned)."""
        p, cfg, cnt = self.policy, self.config, self.counts
        t0 = time.perf_counter()
        size = self._call_size
        batch = {k: _pad(v, size) for k, v in self._batch(base, wrist, state).items()}
        stuck = np.array([m.streak >= cfg.max_reasoning_per_step or m.hold > 0 for m in self.memory])
        force = _pad(need & (stuck | (not p.ablation.reasoning)), size, True)  # dummy rows never reason
        t1 = time.perf_counter()
        cache, logits, gate, mstate = jax.block_until_ready(p.decide(p.params, batch, force))
        t2 = time.perf_counter()
        self.timers["agent_host_s"] += t1 - t0
        self.timers["prefill_s"] += t2 - t1
        gate = np.asarray(gate)[: len(need)]
        acting = need & (gate == p.model.config.boa_id)
        reasoning = need & ~acting
        cnt["decisions"] += need
        cnt["forced_actions"] += need & stuck  # a policy without reasoning is not "forced"
        for i in np.flatnonzero(need):
            mode = "action" if acting[i] else "reasoning"
            m = self.memory[i]
            cnt["mode_switches"][i] += m.mode != "none" and m.mode != mode
            m.mode = mode
        renew = acting & np.array([m.queue is None or len(m.queue) == 0 or m.streak > 0 for m in self.memory])
        if renew.any():
            t = time.perf_counter()
            chunk = np.asarray(p.act(p.params, cache, mstate, self._next_key(renew)))[: len(renew)]
            self.timers["action_s"] += time.perf_counter() - t
            actions = p.env_actions(chunk, self.action_dim, state)
            n = self._chunk_len
            for i in np.flatnonzero(renew):
                self.memory[i].queue = actions[i, :n]
            cnt["action_chunks"] += renew
        if reasoning.any():
            self._reason(cache, logits, reasoning, base, wrist, state, extras)
        return acting

    def _reason(self, cache, logits, rows, base, wrist, state, extras) -> None:
        p, cfg, cnt = self.policy, self.config, self.counts
        H, W = base.shape[1:3]
        pending, results = rows.copy(), {}
        for attempt in range(1 + cfg.retries):
            temp = np.where(pending, cfg.temperature if attempt == 0 else cfg.retry_temperature, 0.0)
            t = time.perf_counter()
            key, size = self._next_key(pending), self._call_size
            tokens, lengths = p.reason(
                p.params,
                cache,
                logits,
                key,
                _pad(pending, size, False),
                _pad(temp.astype(np.float32), size, 0.0),
            )
            tokens, lengths = np.asarray(tokens)[: len(rows)], np.asarray(lengths)[: len(rows)]
            self.timers["reasoning_s"] += time.perf_counter() - t
            cnt["reasoning_tokens"] += np.where(pending, lengths, 0)
            if attempt:
                cnt["retries"] += pending
            for i in np.flatnonzero(pending):
                try:
                    r = decode_generation(p.tokenizer, tokens[i, : lengths[i]])
                    sketch = validate(r.sketch, W, H, spec=p.sketch_spec, clip=cfg.clip_sketch)
                except SketchError as e:
                    cnt["parse_failures"][i] += 1
                    log.debug("env %d: unusable reasoning (%s)", i, e)
                    continue
                results[i] = (r, sketch)
                pending[i] = False
            if not pending.any():
                break
        if cfg.ground_sketch and results:
            self._ground(results, base)
        cnt["reasoning_calls"] += rows
        for i in np.flatnonzero(rows):
            m = self.memory[i]
            m.streak += 1
            r, sketch = results.get(i, (None, None))
            proposed = r.subtask if r is not None else m.subtask or ""
            sketch, subtask = self._human(i, sketch, proposed, base[i], wrist[i], state[i], extras, W, H)
            if sketch is None:  # nothing usable: keep the previous sketch and subtask; act on them a while
                cnt["fallbacks"][i] += 1
                m.streak = cfg.max_reasoning_per_step
                m.hold = self._chunk_len if cfg.fallback_hold is None else cfg.fallback_hold
                continue
            if r is None:  # the callback wrote the sketch the model could not
                r = Reasoning(temporal="", subtask=subtask, spatial="", sketch=sketch)
            sketch = p.ablation.keep(sketch)
            if subtask != m.subtask:
                if m.subtask is not None:
                    m.history.append(m.subtask)
                m.subtask = subtask
            m.reasoning = dataclasses.replace(r, sketch=sketch, subtask=subtask).to_text()
            if (cfg.ablate == "task_level" or p.ablation.task_level_sketch) and m.sketch is not None:
                continue  # one sketch for the whole task
            m.sketch, m.reference = sketch, base[i].copy()

    def _ground(self, results: dict[int, tuple[Reasoning, Sketch]], base: np.ndarray) -> None:
        """`AgentConfig.ground_sketch`: each accepted sketch in `results` (env -> (reasoning, sketch),
        updated in place) with the model's answers to the stage-1 questions for its subtask on the
        current view (`grounding.ground_sketches`). A grounded sketch that does not validate keeps the
        reasoning's."""
        p, t, H, W = self.policy, time.perf_counter(), base.shape[1], base.shape[2]
        items = {i: (r.subtask, sketch) for i, (r, sketch) in results.items()}
        for i, (new, replaced) in ground_sketches(p, _pad(base, self._call_size), items).items():
            try:
                results[i] = (
                    results[i][0],
                    validate(new, W, H, spec=p.sketch_spec, clip=self.config.clip_sketch),
                )
                self.counts["grounded_primitives"][i] += replaced
            except SketchError as e:
                log.debug("env %d: grounded sketch unusable (%s); keeping the reasoning's", i, e)
        self.timers["reasoning_s"] += time.perf_counter() - t

    def _human(self, i, sketch, subtask, base, wrist, state, extras, W, H) -> tuple[Sketch | None, str]:
        """Runs `on_sketch` for env i: the (sketch, subtask) to use (the proposal where the callback's
        answer is invalid; sketch None: the model's did not parse and the callback gave none).
        observation['proposed_subtask'] is the subtask the model proposed (the current one if none)."""
        if self.on_sketch is None:
            return sketch, subtask
        m = self.memory[i]
        obs = {
            "base_rgb": base,
            "wrist_rgb": wrist,
            "state": state,
            "instruction": m.instruction,
            "subtask": m.subtask,
            "proposed_subtask": subtask,
            **(dict(extras[i]) if extras is not None else {}),
        }
        new = self.on_sketch(i, obs, sketch)
        new_subtask = None
        if isinstance(new, tuple):
            new, new_subtask = new
        text = " ".join(str(new_subtask).split()) if new_subtask is not None else ""  # one line
        edited = bool(text) and text != subtask
        subtask = text if edited else subtask
        if new is not None and new != sketch:
            try:
                sketch = validate(new, W, H, spec=self.policy.sketch_spec, clip=self.config.clip_sketch)
                edited = True
            except (SketchError, TypeError) as e:
                log.warning("env %d: on_sketch returned an unusable sketch (%s); keeping the proposal", i, e)
                self.counts["hitl_rejected"][i] += 1
        self.counts["hitl_corrections"][i] += edited and sketch is not None
        return sketch, subtask


def _pad(x, rows: int, fill=None):
    """`x` (numpy, or a key array) with its leading axis padded to `rows`: copies of the last row, or
    `fill`."""
    if rows == len(x):
        return x
    xp = np if isinstance(x, np.ndarray) else jnp
    tail = xp.repeat(x[-1:], rows - len(x), 0)
    return xp.concatenate([x, tail if fill is None else np.full_like(tail, fill)])
