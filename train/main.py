"""Training entry point: `python -m train.main --config configs/stage3.py:tiny --workdir DIR`.

Overrides: `--config.num_train_steps=200 --config.optimizer.lr.llm=3e-5`. Resumes from the latest
readable checkpoint in DIR. SIGTERM/SIGINT save a final checkpoint and exit cleanly. With no
`--config.data.path`, the built-in MJX suite is generated into `--config.data.cache_dir` on first
use. `num_train_steps` counts optimiser updates; with `grad_accumulation=k` each update consumes k
micro-batches of `batch_size / k` samples.
"""

from __future__ import annotations

import json
import logging
import signal
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
from absl import app, flags
from ml_collections import config_flags

from sketcher_jax import checkpoints, sharding
from sketcher_jax.data import (
    Ablation,
    EpisodeReader,
    PipelineConfig,
    PolicyIO,
    SampleConfig,
    policy_norm_stats,
    read_info,
    stage_dataset,
)
from sketcher_jax.data.pipeline import device_put
from sketcher_jax.models import LossWeights, ModelConfig, SketcherModel, get_model_config
from sketcher_jax.models.flops import train_flops_per_sample
from sketcher_jax.text import SequenceBuilder, Tokenizer
from train.checkpointing import Checkpointer
from train.metrics_log import MetricsLog
from train.optimizer import make_optimizer
from train.step import StepConfig, TrainState, make_train_step

log = logging.getLogger("train")


class ConfigError(ValueError):
    """A configuration value or combination that cannot run; raised before anything compiles."""


def model_config(cfg: ml_collections.ConfigDict, tokenizer: Tokenizer) -> ModelConfig:
    """The ModelConfig of the run: the variant, the config's numerics, the tokenizer's gate ids."""
    m = cfg.model
    base = get_model_config(m.variant)
    special = tokenizer.special
    vocab = base.vocab_size if tokenizer.vocab_size <= base.vocab_size else tokenizer.vocab_size
    try:
        return base.replace(
            dtype=m.dtype,
            param_dtype=m.param_dtype,
            remat=m.remat,
            attention=m.attention,
            num_images=m.num_images,
            vocab_size=vocab,
            bor_id=special.bor,
            eor_id=special.eor,
            boa_id=special.boa,
            pad_id=special.pad,
        )
    except ValueError as e:
        raise ConfigError(f"model: {e}") from None


def validate(cfg: ml_collections.ConfigDict, mesh: jax.sharding.Mesh) -> None:
    """Clear errors for values and combinations that cannot run."""
    if cfg.num_train_steps < 1 and cfg.num_epochs < 1:
        raise ConfigError("set num_train_steps >= 1 or num_epochs >= 1")
    if cfg.grad_accumulation < 1 or cfg.batch_size % cfg.grad_accumulation:
        raise ConfigError(
            f"batch_size={cfg.batch_size} must be a positive multiple of "
            f"grad_accumulation={cfg.grad_accumulation}"
        )
    micro = cfg.batch_size // cfg.grad_accumulation
    dp = mesh.shape["data"] * mesh.shape["fsdp"]
    if micro % dp:
        raise ConfigError(
            f"micro-batch {micro} must divide over the {dp} data-parallel devices ({dict(mesh.shape)})"
        )
    if cfg.tokenizer_preset not in ("auto", "paligemma"):
        raise ConfigError(f"tokenizer_preset must be 'auto' or 'paligemma', got {cfg.tokenizer_preset!r}")
    if cfg.model.num_images != 3:
        raise ConfigError("model.num_images must be 3 (base, wrist, sketch image) for the built-in data")
    for key in ("checkpoint_every", "log_every", "keep_checkpoints"):
        if cfg[key] < 1:
            raise ConfigError(f"{key} must be >= 1, got {cfg[key]}")
    if cfg.stage not in (1, 2, 3):
        raise ConfigError(f"stage must be 1, 2 or 3, got {cfg.stage}")
    if cfg.eval_every < 0 or cfg.eval_num_envs < 1 or cfg.eval_max_steps < 0:
        raise ConfigError(
            f"eval_every >= 0, eval_num_envs >= 1 and eval_max_steps >= 0 required, got "
            f"{cfg.eval_every}, {cfg.eval_num_envs}, {cfg.eval_max_steps}"
        )
    if cfg.eval_every:
        import mjx_envs

        unknown = sorted(set(cfg.eval_tasks or cfg.data.tasks) - set(mjx_envs.TASKS))
        if unknown:
            raise ConfigError(f"eval tasks {unknown} are not MJX tasks; tasks: {sorted(mjx_envs.TASKS)}")


def ensure_dataset(cfg: ml_collections.ConfigDict, image_size: int) -> Path:
    """The dataset to train on: `data.path`, or the built-in MJX suite generated on first use
    (rendered at the model's `image_size`, cached under `data.cache_dir`)."""
    if cfg.data.path:
        return Path(cfg.data.path).expanduser()
    from mjx_envs.generate import builtin_dataset

    return builtin_dataset(
        tasks=tuple(cfg.data.tasks),
        episodes_per_task=cfg.data.episodes_per_task,
        cache_dir=Path(cfg.data.cache_dir).expanduser(),
        seed=cfg.seed,
        image_size=image_size,
    )


def write_assets(
    workdir: Path, cfg, mcfg: ModelConfig, tokenizer: Tokenizer, samples: SampleConfig, data: Path
):
    """config.json, model_config.json, tokenizer.model and the model-space norm_stats.json (the ones
    the samples were normalised with) of a run: everything `agent.Policy.load` needs besides params."""
    assets = workdir / "assets"
    assets.mkdir(parents=True, exist_ok=True)
    (assets / "config.json").write_text(cfg.to_json_best_effort(indent=1))
    (assets / "model_config.json").write_text(json.dumps(mcfg.to_dict(), indent=1))
    (assets / "tokenizer.model").write_bytes(tokenizer.serialized_model)
    reader = EpisodeReader(data)
    if samples.io.identity and reader.norm_stats() is None:
        return
    stats = policy_norm_stats(reader, samples.io, samples.action_horizon)
    (assets / "norm_stats.json").write_text(json.dumps(stats.to_dict(), indent=1))


class _Stop:
    """Set by SIGTERM / SIGINT; the loop saves and exits at the next step boundary."""

    requested = False

    @classmethod
    def handler(cls, signum, _frame):
        log.warning("signal %d: saving a checkpoint and stopping", signum)
        cls.requested = True


def train(cfg: ml_collections.ConfigDict, workdir: str | Path) -> dict:
    """Runs (or resumes) training; returns the last logged metrics."""
    workdir = Path(workdir).expanduser().absolute()
    try:
        mesh = sharding.make_mesh(**dict(cfg.mesh))
    except ValueError as e:
        raise ConfigError(f"mesh: {e}") from None
    validate(cfg, mesh)
    if cfg.tokenizer_preset == "paligemma":
        tokenizer = Tokenizer.paligemma(cfg.tokenizer)
    else:
        tokenizer = Tokenizer(cfg.tokenizer or None)
    mcfg = model_config(cfg, tokenizer)
    model = SketcherModel(mcfg)

    data_path = ensure_dataset(cfg, mcfg.vision.image_size)
    info = read_info(data_path)
    io = PolicyIO.from_config(cfg.data)
    dims = {name: info["features"][name]["shape"][-1] for name in ("state", "action")}
    if io.state_dims is not None and io.state_dims > dims["state"]:
        raise ConfigError(f"data.state_dims={io.state_dims} but the dataset's state has {dims['state']} dims")
    if io.delta_action_dims > min(dims.values()):
        raise ConfigError(
            f"data.delta_action_dims={io.delta_action_dims} needs that many state and action dims; "
            f"the dataset has state {dims['state']}, action {dims['action']}"
        )
    for name in ("state", "action"):
        dim = dims[name]
        if dim > mcfg.action_dim:
            raise ConfigError(
                f"the dataset's {name} has {dim} dims, more than the model's action_dim "
                f"{mcfg.action_dim} (variant {cfg.model.variant})"
            )
    seq = SequenceBuilder(
        tokenizer,
        max_len=cfg.data.max_len,
        tokens_per_image=mcfg.vision.num_patches,
        action_tokens=1 + mcfg.action_horizon,
    )
    text_len = seq.text_len(mcfg.num_images)
    if text_len < 16:
        raise ConfigError(f"data.max_len={cfg.data.max_len} leaves only {text_len} text tokens")
    accum = cfg.grad_accumulation
    micro = cfg.batch_size // accum
    pcfg = PipelineConfig(
        batch_size=micro // jax.process_count(),
        samples=SampleConfig(
            mcfg.action_horizon,
            image_size=mcfg.vision.image_size,
            action_dim=mcfg.action_dim,
            io=io,
            ablation=Ablation.from_config(cfg.data),
        ),
        seed=cfg.seed,
        num_workers=cfg.data.num_workers,
        episode_cache=cfg.data.episode_cache,
        reasoning_weight=0.5 if cfg.data.mode_balanced else 1.0,
    )
    dataset, epoch_size = stage_dataset(
        cfg.stage,
        data_path,
        seq,
        pcfg,
        corpora=tuple(cfg.data.corpora),
        cache_dir=Path(cfg.data.cache_dir).expanduser() / "corpora",
    )
    data_iter = iter(dataset)
    steps = cfg.num_train_steps
    if cfg.num_epochs > 0:
        steps = max(1, cfg.num_epochs * epoch_size // cfg.batch_size)
    tx, schedules = make_optimizer(cfg, total_steps=steps)
    step_cfg = StepConfig(
        perturb=cfg.augment.perturb,
        min_iou=cfg.augment.min_iou,
        point_radius=cfg.augment.point_radius,
        loss=LossWeights(cfg.loss.text, cfg.loss.action),
        ema_decay=cfg.optimizer.ema_decay,
        frozen=tuple(cfg.optimizer.frozen),
    )

    param_sh = sharding.logical_sharding(model.abstract_params(), mesh)
    if cfg.init_from:
        params, _, _ = checkpoints.load_export(cfg.init_from, shardings=param_sh)
    else:
        params = jax.jit(model.init, out_shardings=param_sh)(jax.random.key(cfg.seed))
    opt_sh = sharding.optimizer_sharding(tx, jax.eval_shape(tx.init, params), param_sh, mesh)
    state = TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=jax.jit(tx.init, out_shardings=opt_sh)(params),
        ema_params=jax.tree.map(jnp.copy, params) if cfg.optimizer.ema_decay > 0 else None,
    )
    # Params (and the Adam moments that follow them) keep their logical sharding; scalars such as the
    # step and optimiser counts are replicated over the mesh.
    replicated = sharding.replicated(mesh)
    state_sh = jax.tree.map(
        lambda x: x.sharding if isinstance(x.sharding, jax.sharding.NamedSharding) else replicated, state
    )
    state = jax.device_put(state, state_sh)
    ckpt = Checkpointer(workdir, every=cfg.checkpoint_every, keep=cfg.keep_checkpoints)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state)
    restored = ckpt.restore_latest(abstract, data_iter)
    if restored is not None:
        state, at = restored
        log.info("resumed from step %d in %s", at, ckpt.directory)
    write_assets(workdir, cfg, mcfg, tokenizer, pcfg.samples, data_path)

    step_fn = jax.jit(
        make_train_step(model, tx, step_cfg),
        in_shardings=(state_sh, sharding.batch_sharding(mesh), None),
        out_shardings=(state_sh, None),
        donate_argnums=0,
    )
    rng = jax.random.key(cfg.seed + 1)
    total_micro = steps * accum
    flops_per_sample = train_flops_per_sample(mcfg, text_len)
    signal.signal(signal.SIGTERM, _Stop.handler)
    signal.signal(signal.SIGINT, _Stop.handler)

    from tqdm import tqdm

    start = int(state.step)
    bar = tqdm(total=total_micro, initial=start, desc="train", unit="step", dynamic_ncols=True)
    metrics_log = MetricsLog(workdir, tensorboard=cfg.tensorboard, enabled=jax.process_index() == 0)
    evaluator = None
    if cfg.eval_every:
        from train.closed_loop import ClosedLoopEval

        evaluator = ClosedLoopEval(cfg, model, tokenizer, data_path)
    last: dict = {}
    t_log, n_log = time.perf_counter(), 0
    try:
        for i in range(start, total_micro):
            raw = device_put(next(data_iter), mesh)
            state, m = step_fn(state, raw, rng)
            n_log += 1
            bar.update(1)
            done = i + 1
            if done % cfg.log_every == 0 or done == total_micro:
                m = jax.device_get(m)
                dt = (time.perf_counter() - t_log) / n_log
                update = done // accum
                last = {
                    "step": done,
                    **{k: float(v) for k, v in m.items()},
                    "step_time": dt,
                    "samples_per_s": micro / dt,
                    "tokens_per_s": (float(m["text_tokens"]) + micro * (1 + mcfg.action_horizon)) / dt,
                    "mfu": flops_per_sample * micro / dt / _peak_flops(),
                    **{f"lr/{g}": float(s(update)) for g, s in schedules.items()},
                }
                metrics_log.write(done, last)
                bar.set_postfix(loss=f"{last['loss']:.4f}")
                t_log, n_log = time.perf_counter(), 0
            if evaluator is not None and (done % cfg.eval_every == 0 or done == total_micro):
                scores = evaluator(state.params)
                metrics_log.write(done, scores)
                last.update(scores)
                t_log, n_log = time.perf_counter(), 0
            if _Stop.requested:
                ckpt.save(done, state, data_iter, force=True)
                break
            ckpt.save(done, state, data_iter, force=done == total_micro)
    finally:
        bar.close()
        metrics_log.close()
        ckpt.wait()
        ckpt.close()
    return last


def _peak_flops() -> float:
    """Dense bf16 peak of the first device (H100 SXM 989 TFLOP/s); CPU gets a nominal 1 TFLOP/s."""
    kind = jax.devices()[0].device_kind.lower()
    table = {"h100": 989e12, "h200": 989e12, "a100": 312e12, "tpu v5": 197e12, "tpu v4": 275e12}
    return next((v for k, v in table.items() if k in kind), 1e12)


_CONFIG = config_flags.DEFINE_config_file("config", None, "configs/stage3.py[:variant]", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "run directory (checkpoints, metrics, assets)")
_DISTRIBUTED = flags.DEFINE_bool(
    "distributed", False, "multi-host: call jax.distributed.initialize() first (TPU pods, SLURM, MPI, K8s)"
)
_COORDINATOR = flags.DEFINE_string(
    "coordinator_address", None, "multi-host elsewhere: host:port of process 0"
)
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "multi-host elsewhere: number of processes")
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "multi-host elsewhere: this process's index")


def main(argv) -> None:
    del argv
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if _WORKDIR.value is None:
        raise app.UsageError("--workdir is required")
    if _DISTRIBUTED.value:
        jax.distributed.initialize(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
    last = train(_CONFIG.value, _WORKDIR.value)
    print(json.dumps(last))


if __name__ == "__main__":
    flags.mark_flags_as_required(["config"])
    app.run(main)
