"""The grain input pipeline: mode-balanced sampling, sample construction, batching, workers, device_put.

Sampling (the paper's eq. 1): the reasoning set D_R and the action set D_A are each a grain
`MapDataset` of sample refs (episode, step, is_action), seeded, shuffled (a fresh permutation every
epoch: `EpochShuffle`) and repeated forever, then combined with
`MapDataset.mix([reasoning, action], weights=[w, 1 - w])` (w = 0.5). grain's proportional mix is a
deterministic interleave (R, A, R, A, ... for equal weights), so every reasoning sample is drawn with
frequency w / |D_R| and every action sample with (1 - w) / |D_A| -- exactly 1/(2|D_R|) and
1/(2|D_A|) over whole epochs -- and every even batch holds both modes equally (stratified, with lower
variance than independent coin flips).

The mixed refs are mapped to samples (`samples.SampleBuilder`: decode the episode record, resize the
images, tokenise), batched (as a `MapDataset`, so batch i is a function of i alone), turned into an
`IterDataset` (threads: `ReadOptions`) and optionally prefetched by worker processes (`mp_prefetch`).
Everything is a pure function of (seed, batch index): the stream is the same for any number of
threads or workers, and `iterator.get_state()` / `set_state()` restore it exactly (bitwise-identical
batches).
Multi-host: the modes are sharded before they are mixed -- process p of P mixes the draws p, p + P,
p + 2P, ... of the reasoning stream with those of the action stream (`mode_balanced(shard_index=p,
shard_count=P)`), in the same interleave. Every process's stream is thus itself balanced per eq. 1
(the same mode pattern as a single process: with w = 0.5 each of its batches holds both modes equally),
and over whole mixing periods the processes together draw exactly the samples a single process would:
the union of the processes' batch i (of `batch_size` each) is the single-process batch i of
`P * batch_size` samples (for an even `batch_size` at w = 0.5). Slicing the mixed stream element-wise
(`[p::P]`) instead would give one host only reasoning samples and the other only action samples.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import grain
import numpy as np

from sketcher_jax.data.episodes import EpisodeReader
from sketcher_jax.data.normalize import NormStats
from sketcher_jax.data.samples import SampleBuilder, SampleConfig, sample_refs
from sketcher_jax.data.transforms import policy_norm_stats
from sketcher_jax.text import SequenceBuilder


class EpochShuffle(grain.MapDataset):
    """`parent` repeated forever in a fresh seeded permutation every epoch (numpy's PCG64 permutation of
    (seed, epoch), cached per epoch).

    Stands in for grain's `shuffle().repeat()`, whose per-index Feistel shuffle costs ~1 ms per element
    for small datasets (e.g. 10 reasoning samples) in grain 0.2.19; this is O(1) per element after one
    O(n) permutation per epoch."""

    def __init__(self, parent: grain.MapDataset, seed: int):
        super().__init__(parent)
        self._n = len(parent)
        if self._n == 0:
            raise ValueError("cannot shuffle an empty dataset")
        self._seed = int(seed)
        self._perms: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return sys.maxsize

    def __str__(self) -> str:
        return f"EpochShuffle(n={self._n}, seed={self._seed})"

    def _perm(self, epoch: int) -> np.ndarray:
        perm = self._perms.get(epoch)
        if perm is None:
            perm = np.random.default_rng([self._seed, epoch]).permutation(self._n)
            if len(self._perms) >= 2:
                self._perms.pop(min(self._perms), None)
            self._perms[epoch] = perm
        return perm

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.slice(index)
        epoch, pos = divmod(int(index), self._n)
        return self._parent[int(self._perm(epoch)[pos])]

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_perms"] = {}
        return state


def mode_balanced(
    reasoning: grain.MapDataset | Sequence,
    action: grain.MapDataset | Sequence,
    *,
    seed: int,
    reasoning_weight: float | None = 0.5,
    shard_index: int = 0,
    shard_count: int = 1,
) -> grain.MapDataset:
    """Infinite mix of the two modes: each side repeated and reshuffled every epoch with its own seed
    (derived from `seed`; `EpochShuffle`), then `grain.MapDataset.mix` with weights (w, 1 - w); w = None
    takes the sets' natural proportions (no balancing). An empty reasoning set gives the action set alone.

    `shard_index` / `shard_count` (p / P): process p's share -- each side's shuffled stream is sliced
    `[p::P]` before the mix, so the shard has the same mode pattern as the whole stream, and the P
    shards' first n elements together are the whole stream's first P * n (as a multiset) whenever n is
    a whole number of mixing periods (2 at w = 0.5). The permutations depend on `seed` only, not on p."""
    r, a, w = _mode_streams(
        reasoning,
        action,
        seed=seed,
        reasoning_weight=reasoning_weight,
        shard_index=shard_index,
        shard_count=shard_count,
    )
    return a if r is None else grain.MapDataset.mix([r, a], weights=[w, 1.0 - w])


def _mode_streams(reasoning, action, *, seed, reasoning_weight, shard_index, shard_count):
    """(reasoning stream or None when the set is empty, action stream, reasoning weight): each mode's
    refs repeated in a fresh seeded permutation every epoch and sliced to this process's shard."""
    if reasoning_weight is not None and not 0.0 < reasoning_weight < 1.0:
        raise ValueError(f"reasoning_weight must be in (0, 1), got {reasoning_weight}")
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"need 0 <= shard_index < shard_count, got {shard_index}, {shard_count}")
    as_ds = lambda d: d if isinstance(d, grain.MapDataset) else grain.MapDataset.source(d)  # noqa: E731
    reasoning, action = as_ds(reasoning), as_ds(action)
    seed_r, seed_a = (int(s) for s in np.random.SeedSequence(seed).generate_state(2))
    if len(action) == 0:
        raise ValueError("the action set is empty")
    shard = lambda d: d[shard_index::shard_count] if shard_count > 1 else d  # noqa: E731
    a = shard(EpochShuffle(action, seed_a))
    if len(reasoning) == 0:
        return None, a, 0.0
    r = shard(EpochShuffle(reasoning, seed_r))
    w = len(reasoning) / (len(reasoning) + len(action)) if reasoning_weight is None else reasoning_weight
    return r, a, w


TEXT_KEYS = ("tokens", "input_mask", "ar_mask", "loss_mask")  # the sample arrays of text length L


class TrimText(grain.transforms.Map):
    """grain transform on a batch: the text arrays (`TEXT_KEYS`) cut to their first `length` tokens.

    Only padding may go: a sample with more valid tokens is an error that names the setting."""

    def __init__(self, length: int):
        self.length = length

    def map(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        used = int(batch["input_mask"].sum(axis=-1).max())
        if used > self.length:
            raise ValueError(
                f"an action sample has {used} text tokens, more than data.action_text_len={self.length}: "
                "raise it (or 0: action batches keep the full text length)"
            )
        return {k: v[:, : self.length] if k in TEXT_KEYS else v for k, v in batch.items()}


class _EpisodeCache:
    """A small per-process LRU cache of decoded episodes (records hold whole episodes)."""

    def __init__(self, reader: EpisodeReader, size: int):
        self.reader, self.size = reader, size
        self._lock = threading.Lock()
        self._items: collections.OrderedDict[int, Any] = collections.OrderedDict()

    def get(self, i: int):
        with self._lock:
            if i in self._items:
                self._items.move_to_end(i)
                return self._items[i]
        ep = self.reader[i]
        with self._lock:
            self._items[i] = ep
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return ep

    def __getstate__(self):
        return {"reader": self.reader, "size": self.size}

    def __setstate__(self, state):
        self.__init__(state["reader"], state["size"])


class MakeSample(grain.transforms.Map):
    """grain transform: ref row (episode, step, is_action) -> sample dict."""

    def __init__(self, reader: EpisodeReader, builder: SampleBuilder, cache_size: int = 8):
        self.cache = _EpisodeCache(reader, cache_size)
        self.builder = builder

    def map(self, ref):
        e, t, is_action = (int(v) for v in ref)
        return self.builder(self.cache.get(e), t, bool(is_action), episode_index=e)


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Pipeline knobs.

    Attributes:
      batch_size: samples per batch (per process).
      seed: the sampling seed.
      samples: shapes of a sample (horizon, image size, action dim, sketch spec, norm mode).
      reasoning_weight: share of reasoning samples (0.5 = eq. 1; None = their natural share).
      num_threads / prefetch_buffer: in-process reading threads and their buffer (`ReadOptions`).
      num_workers: worker processes (`mp_prefetch`); 0 = none.
      worker_buffer: batches buffered per worker.
      episode_cache: decoded episodes kept per process.
      normalize: normalise state/action with the model-space norm stats (`transforms.policy_norm_stats`).
      shard_index / shard_count: this process's share of the stream (None = jax.process_index/count):
        each mode is sharded before the mix (`mode_balanced`), so every process's stream is balanced.
      action_text_len: 0, or every batch split by mode (`mode_split`) into a reasoning part (about w x
        batch_size samples, the full text length) and an action part (the rest, cut to this many text
        tokens by `TrimText`: the prompt and gate of an action sample are ~40 tokens of a text length
        sized for the reasoning, so the rest is padding the step would compute on). The parts come as
        consecutive batches (R, A, R, A, ...), the trainer takes one update over both
        (`train.optimizer.micro_steps`), and the step compiles for the two shapes.
      batch_multiple: each part's size is a multiple of this (the devices a batch is split over).
      replay_share: with `action_text_len`, this share of the reasoning part's samples comes from
        `make_dataset`'s `replay` stream (stage 3: the stage-1 corpus of the same episodes, so that the
        grounding stage 1 taught is still trained while stage 3 teaches the sketch format).
    """

    batch_size: int
    samples: SampleConfig
    seed: int = 0
    reasoning_weight: float | None = 0.5
    num_threads: int = 4
    prefetch_buffer: int = 16
    num_workers: int = 0
    worker_buffer: int = 2
    episode_cache: int = 8
    normalize: bool = True
    shard_index: int | None = None
    shard_count: int | None = None
    action_text_len: int = 0
    batch_multiple: int = 1
    replay_share: float = 0.0

    def __post_init__(self):
        if self.action_text_len < 0:
            raise ValueError(f"action_text_len must be >= 0, got {self.action_text_len}")
        if not 0.0 <= self.replay_share < 1.0:
            raise ValueError(f"replay_share must be in [0, 1), got {self.replay_share}")
        if self.replay_share and not self.action_text_len:
            raise ValueError(
                "replay_share mixes replayed samples into the reasoning part: it needs action_text_len > 0"
            )

    def process_shard(self) -> tuple[int, int]:
        """(index, count) of this process's share of the stream: the configured one, else JAX's."""
        if self.shard_index is None or self.shard_count is None:
            import jax

            return jax.process_index(), jax.process_count()
        return self.shard_index, self.shard_count


def mode_split(batch_size: int, reasoning_weight: float, multiple: int = 1) -> tuple[int, int]:
    """(reasoning, action) sizes of the two one-mode parts of a batch of `batch_size` samples: the
    reasoning part is `reasoning_weight` of it rounded to a multiple of `multiple`, and each part holds
    at least one multiple."""
    if batch_size % multiple or batch_size < 2 * multiple:
        raise ValueError(
            f"a batch of {batch_size} cannot be split into a reasoning and an action part of multiples "
            f"of {multiple} (the devices it is split over): it needs a multiple of {multiple}, at least "
            f"{2 * multiple}"
        )
    n = multiple * round(reasoning_weight * batch_size / multiple)
    n = min(max(n, multiple), batch_size - multiple)
    return n, batch_size - n


def make_dataset(
    data: str | os.PathLike | EpisodeReader,
    sequences: SequenceBuilder,
    config: PipelineConfig,
    *,
    norm_stats: NormStats | None = None,
    replay: grain.MapDataset | None = None,
) -> grain.IterDataset:
    """The batched `IterDataset` of mode-balanced samples of the dataset at `data` (action samples only
    when `config.samples.ablation.reasoning` is off: the pi0-style baseline).

    Norm stats: `norm_stats` if given, else the dataset's (when `config.normalize`). `replay`: an endless
    stream of sample dicts (this process's shard) that `config.replay_share` of the reasoning part is
    drawn from.
    """
    if config.replay_share and replay is None:
        raise ValueError("config.replay_share > 0 needs a replay stream")
    reader = data if isinstance(data, EpisodeReader) else EpisodeReader(data)
    if norm_stats is None and config.normalize:
        norm_stats = policy_norm_stats(reader, config.samples.io, config.samples.action_horizon)
    builder = SampleBuilder(sequences, config.samples, norm_stats if config.normalize else None)
    r_refs, a_refs = sample_refs(reader.info["episodes"], reasoning=config.samples.ablation.reasoning)
    index, count = config.process_shard()
    make = MakeSample(reader, builder, config.episode_cache)
    # Batching the MapDataset (before the iterator) makes each batch a function of its index alone, so
    # the workers of mp_prefetch (which slice the dataset) yield whole batches in order and the stream
    # does not depend on the number of workers or threads.
    batch = lambda d, n=config.batch_size: d.map(make).batch(n, drop_remainder=True)  # noqa: E731
    mix = dict(
        seed=config.seed, reasoning_weight=config.reasoning_weight, shard_index=index, shard_count=count
    )
    if config.action_text_len:  # one-mode parts; the action part without the text padding
        r, a, w = _mode_streams(list(r_refs), list(a_refs), **mix)
        trim = TrimText(config.action_text_len)
        if r is None:
            ds = batch(a).map(trim)
        else:  # equal weights: grain's mix interleaves R, A, R, A, ...
            n_r, n_a = mode_split(config.batch_size, w, config.batch_multiple)
            r = r.map(make)
            if config.replay_share:  # sample by sample, so every reasoning part holds about the share
                share = config.replay_share
                r = grain.MapDataset.mix([r, replay], weights=[1.0 - share, share])
            r = r.batch(n_r, drop_remainder=True)
            ds = grain.MapDataset.mix([r, batch(a, n_a).map(trim)], weights=[1, 1])
    else:
        ds = batch(mode_balanced(list(r_refs), list(a_refs), **mix))
    read = grain.ReadOptions(num_threads=config.num_threads, prefetch_buffer_size=config.prefetch_buffer)
    it = ds.to_iter_dataset(read)
    if config.num_workers > 0:
        it = it.mp_prefetch(
            grain.MultiprocessingOptions(
                num_workers=config.num_workers, per_worker_buffer_size=config.worker_buffer
            )
        )
    return it


def device_put(batch: Any, mesh) -> Any:
    """Places a host batch (pytree of arrays with a leading batch dim) on `mesh` with
    `sharding.batch_sharding` (batch split over data x fsdp). Multi-process: each process passes its
    local batch and gets the global array."""
    import jax

    from sketcher_jax.sharding import batch_sharding

    sharding = batch_sharding(mesh)
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)


def measure_throughput(
    make: Callable[[int], grain.IterDataset],
    workers: Sequence[int] = (0, 1, 2, 4),
    *,
    num_batches: int = 20,
    warmup: int = 2,
) -> dict[int, float]:
    """Samples/s of the dataset `make(num_workers)` for each worker count (after `warmup` batches, which
    include worker start-up).

    E.g. `make = lambda n: make_dataset(path, seqs, dataclasses.replace(cfg, num_workers=n))`."""
    out: dict[int, float] = {}
    for n in workers:
        it = iter(make(n))
        try:
            for _ in range(warmup):
                next(it)
            t0, samples = time.perf_counter(), 0
            for _ in range(num_batches):
                b = next(it)
                samples += int(np.shape(b["is_action"])[0])
            out[n] = samples / (time.perf_counter() - t0)
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()
    return out
