"""The training input: which dataset, checked against the model, as a grain iterator of batches.

`make_input(cfg, mcfg, tokenizer)` is the trainer's input step (see `train.main`): it resolves the dataset
(`data.path` or the built-in MJX suite), checks its state / action dims against the policy I/O and the
model, builds the sequence format and the stage's mode-balanced pipeline, and says how many updates an
epoch is. `write_assets` stores what `agent.Policy.load` needs besides the params.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import grain
import jax
import ml_collections

from sketcher_jax.data import (
    Ablation,
    EpisodeReader,
    PipelineConfig,
    PolicyIO,
    SampleConfig,
    ensure_corpus,
    mode_split,
    policy_norm_stats,
    read_info,
    stage_dataset,
)
from sketcher_jax.models import ModelConfig
from sketcher_jax.text import SequenceBuilder, Tokenizer
from train.optimizer import mode_parts


class ConfigError(ValueError):
    """A configuration value or combination that cannot run; raised before anything compiles."""


@dataclasses.dataclass(frozen=True)
class Input:
    """The run's data: `dataset` yields host-local micro-batches (numpy dicts) of `micro_batch` samples
    over all processes, each as `mode_parts` consecutive one-mode batches when `data.action_text_len`
    splits it; `text_len` is the mean text tokens per sequence (for the FLOP count)."""

    dataset: grain.IterDataset
    path: Path
    samples: SampleConfig
    epoch_size: int
    micro_batch: int
    text_len: int
    mode_parts: int = 1


def ensure_dataset(cfg: ml_collections.ConfigDict, image_size: int) -> Path:
    """The dataset to train on: `data.path`, or the built-in MJX suite generated on first use
    (rendered at the model's `image_size`, cached under `data.cache_dir`)."""
    if cfg.data.path:
        return Path(cfg.data.path).expanduser()
    from mjx_envs.generate import builtin_dataset  # MJX only when the built-in suite is asked for

    return builtin_dataset(
        tasks=tuple(cfg.data.tasks),
        episodes_per_task=cfg.data.episodes_per_task,
        cache_dir=Path(cfg.data.cache_dir).expanduser(),
        seed=cfg.seed,
        image_size=image_size,
    )


def corpus_cache(cfg: ml_collections.ConfigDict) -> Path:
    """Where stage 1 (and stage 3's replay) cache the stage-1 corpus of an episode dataset."""
    return Path(cfg.data.cache_dir).expanduser() / "corpora"


def stage1_corpus(cfg: ml_collections.ConfigDict, image_size: int) -> Path:
    """The stage-1 corpus `make_input` reads for `cfg` at the model's `image_size`, built on first use
    (decoding every episode: 125 s for 2,187 episodes on the GPU host). Build it ahead, beside stage 0,
    and stage 1 starts at once."""
    return ensure_corpus(ensure_dataset(cfg, image_size), corpus_cache(cfg), image_size=image_size)


def check_dims(info: dict, io: PolicyIO, mcfg: ModelConfig, variant: str) -> None:
    """The dataset's state / action dims fit the policy I/O and the model's `action_dim`."""
    dims = {name: info["features"][name]["shape"][-1] for name in ("state", "action")}
    if io.state_dims is not None and io.state_dims > dims["state"]:
        raise ConfigError(f"data.state_dims={io.state_dims} but the dataset's state has {dims['state']} dims")
    if io.delta_action_dims > min(dims.values()):
        raise ConfigError(
            f"data.delta_action_dims={io.delta_action_dims} needs that many state and action dims; "
            f"the dataset has state {dims['state']}, action {dims['action']}"
        )
    used = dims["state"] if io.state_dims is None else io.state_dims
    if io.sketch_state and used > io.state_room(mcfg.action_dim):
        raise ConfigError(
            f"data.sketch_state needs the state's last {mcfg.action_dim - io.state_room(mcfg.action_dim)} "
            f"dims, but the policy state has {used} of action_dim={mcfg.action_dim} (variant {variant})"
        )
    for name, dim in dims.items():
        if dim > mcfg.action_dim:
            raise ConfigError(
                f"the dataset's {name} has {dim} dims, more than the model's action_dim "
                f"{mcfg.action_dim} (variant {variant})"
            )


def make_input(
    cfg: ml_collections.ConfigDict, mcfg: ModelConfig, tokenizer: Tokenizer, data_parallel: int = 1
) -> Input:
    """The stage's batched dataset for this process (see the module docstring); `data_parallel`: the
    devices a micro-batch is split over (each one-mode part of it is a multiple of their share here)."""
    path = ensure_dataset(cfg, mcfg.vision.image_size)
    io = PolicyIO.from_config(cfg.data)
    check_dims(read_info(path), io, mcfg, cfg.model.variant)
    seq = SequenceBuilder(
        tokenizer,
        max_len=cfg.data.max_len,
        tokens_per_image=mcfg.vision.num_patches,
        action_tokens=1 + mcfg.action_horizon,
    )
    text_len = seq.text_len(mcfg.num_images)
    if text_len < 16:
        raise ConfigError(f"data.max_len={cfg.data.max_len} leaves only {text_len} text tokens")
    if not 0 <= cfg.data.action_text_len <= text_len:
        raise ConfigError(
            f"data.action_text_len={cfg.data.action_text_len} must be in [0, {text_len}] "
            f"(the text length data.max_len={cfg.data.max_len} leaves)"
        )
    micro = cfg.batch_size // cfg.grad_accumulation
    local, multiple = micro // jax.process_count(), max(1, data_parallel // jax.process_count())
    parts = mode_parts(cfg)
    if parts > 1:  # the FLOP count: the action part is shorter
        try:
            n_r, n_a = mode_split(local, cfg.data.reasoning_share, multiple)
        except ValueError as e:
            raise ConfigError(f"data.action_text_len={cfg.data.action_text_len}: {e}") from None
        text_len = round((n_r * text_len + n_a * cfg.data.action_text_len) / local)
    samples = SampleConfig(
        mcfg.action_horizon,
        image_size=mcfg.vision.image_size,
        action_dim=mcfg.action_dim,
        io=io,
        ablation=Ablation.from_config(cfg.data),
    )
    replay = float(cfg.data.get("replay_share", 0.0)) if cfg.stage == 3 else 0.0
    try:
        pcfg = PipelineConfig(
            batch_size=local,
            samples=samples,
            seed=cfg.seed,
            num_workers=cfg.data.num_workers,
            episode_cache=cfg.data.episode_cache,
            reasoning_weight=cfg.data.reasoning_share if cfg.data.mode_balanced else None,
            action_text_len=cfg.data.action_text_len,
            batch_multiple=multiple,
            replay_share=replay,
        )
    except ValueError as e:
        raise ConfigError(f"data.{e}") from None
    dataset, epoch_size = stage_dataset(
        cfg.stage,
        path,
        seq,
        pcfg,
        corpora=tuple(cfg.data.corpora),
        cache_dir=corpus_cache(cfg),
    )
    return Input(dataset, path, samples, epoch_size, micro, text_len, parts)


def write_assets(workdir: Path, cfg, mcfg: ModelConfig, tokenizer: Tokenizer, data: Input) -> None:
    """config.json, model_config.json, tokenizer.model and the model-space norm_stats.json (the ones
    the samples were normalised with) of a run: everything `agent.Policy.load` needs besides params."""
    assets = workdir / "assets"
    assets.mkdir(parents=True, exist_ok=True)
    (assets / "config.json").write_text(cfg.to_json_best_effort(indent=1))
    (assets / "model_config.json").write_text(json.dumps(mcfg.to_dict(), indent=1))
    (assets / "tokenizer.model").write_bytes(tokenizer.serialized_model)
    reader = EpisodeReader(data.path)
    io = data.samples.io
    if io.identity and reader.norm_stats() is None:
        return
    stats = policy_norm_stats(reader, io, data.samples.action_horizon)
    (assets / "norm_stats.json").write_text(json.dumps(stats.to_dict(), indent=1))
