"""Training entry point: `python -m train.main --config configs/stage3.py:tiny --workdir DIR`.

Overrides: `--config.num_train_steps=200 --config.optimizer.lr.llm=3e-5`. Resumes from the latest
readable checkpoint in DIR. SIGTERM/SIGINT save a final checkpoint and exit cleanly. With no
`--config.data.path`, the built-in MJX suite is generated into `--config.data.cache_dir` on first
use. `num_train_steps` counts optimiser updates; with `grad_accumulation=k` each update consumes k
micro-batches of `batch_size / k` samples (and with `data.action_text_len` each micro-batch comes as two
one-mode parts, one micro-step each: `train.optimizer.micro_steps`).

`train` reads as the trainer's steps, each a function here or in `train.input`: mesh and checks
(`validate`), tokenizer and model (`train.model.make_model`), input (`train.input.make_input`), optimiser and
sharded state, restored from the latest checkpoint (`make_state`), the jitted update
(`make_update`), evals (`train.closed_loop`), and the loop (`loop`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import optax
from absl import flags
from ml_collections import config_flags

from sketcher_jax import checkpoints, cli, sharding
from sketcher_jax.checkpoints import ExportError
from sketcher_jax.cli import stop_on_signals
from sketcher_jax.data import DatasetError
from sketcher_jax.data.pipeline import device_put
from sketcher_jax.models import LossWeights, SketcherModel
from sketcher_jax.models.flops import train_flops_per_sample
from train.checkpointing import Checkpointer, CheckpointMismatchError
from train.input import ConfigError, make_input, write_assets
from train.metrics_log import MetricsLog
from train.model import make_model
from train.optimizer import make_optimizer, micro_steps, mode_parts
from train.step import StepConfig, TrainState, make_train_step

__all__ = ["ConfigError", "train", "validate"]

log = logging.getLogger("train")


# -- checks ---------------------------------------------------------------------------------------------


def validate(cfg: ml_collections.ConfigDict, mesh: jax.sharding.Mesh) -> None:
    """Clear errors for values and combinations that cannot run."""
    if cfg.num_train_steps < 1 and cfg.num_epochs < 1:
        raise ConfigError("set num_train_steps >= 1 or num_epochs >= 1")
    for key in ("batch_size", "checkpoint_every", "log_every", "keep_checkpoints"):
        if cfg[key] < 1:
            raise ConfigError(f"{key} must be >= 1, got {cfg[key]}")
    if not 0.0 < cfg.data.reasoning_share < 1.0:
        raise ConfigError(
            f"data.reasoning_share must be in (0, 1), got {cfg.data.reasoning_share} "
            "(data.mode_balanced=False mixes the two modes in their natural proportions)"
        )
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
    if min(mesh.shape["data"], mesh.shape["fsdp"], mesh.shape["tensor"]) > 1:
        # XLA partitions the action head's time MLP wrongly on such meshes (wrong action loss and grads;
        # reproduced in tests/models/test_model.py::test_xla_concat_then_two_tensor_sharded_matmuls...)
        raise ConfigError(
            f"mesh {dict(mesh.shape)}: data, fsdp and tensor all > 1 miscompiles in XLA; "
            "fold data into fsdp (e.g. mesh.data=1) or use tensor=1"
        )
    if cfg.tokenizer_preset not in ("auto", "paligemma"):
        raise ConfigError(f"tokenizer_preset must be 'auto' or 'paligemma', got {cfg.tokenizer_preset!r}")
    numbers = cfg.get("tokenizer_numbers", 0)
    if isinstance(numbers, bool) or not isinstance(numbers, int) or numbers < 0:
        raise ConfigError(f"tokenizer_numbers must be an int >= 0 (0: digits as pieces), got {numbers!r}")
    if cfg.model.num_images != 3:
        raise ConfigError("model.num_images must be 3 (base, wrist, sketch image) for the built-in data")
    if cfg.stage not in (1, 2, 3):
        raise ConfigError(f"stage must be 1, 2 or 3, got {cfg.stage}")
    if cfg.eval_every < 0 or cfg.eval_num_envs < 1 or cfg.eval_max_steps < 0:
        raise ConfigError(
            f"eval_every >= 0, eval_num_envs >= 1 and eval_max_steps >= 0 required, got "
            f"{cfg.eval_every}, {cfg.eval_num_envs}, {cfg.eval_max_steps}"
        )
    if cfg.eval_every:
        import mjx_envs  # MJX only for in-training evaluation

        unknown = sorted(set(cfg.eval_tasks or cfg.data.tasks) - set(mjx_envs.TASKS))
        if unknown:
            raise ConfigError(f"eval tasks {unknown} are not MJX tasks; tasks: {sorted(mjx_envs.TASKS)}")


# -- state and update -------------------------------------------------------------------------------------


EMBEDDING = "llm/input_embedding"


def load_init(cfg: ml_collections.ConfigDict, model: SketcherModel, param_sh) -> dict:
    """`init_from`'s params for this run's model. An export with fewer embedding rows (this run adds
    number tokens, `tokenizer_numbers`) gets the missing rows drawn like its own (normal, their std);
    any other difference in sizes is a ConfigError naming the leaves."""
    params, _, _ = checkpoints.load_export(cfg.init_from, shardings=param_sh)
    got = checkpoints.flatten(params)
    want = checkpoints.expected_params(model.config)
    old, new = got[EMBEDDING].shape, want[EMBEDDING].shape
    if old != new and old[0] < new[0] and old[1:] == new[1:]:
        rows = jax.random.normal(jax.random.key(cfg.seed), (new[0] - old[0], *old[1:]), got[EMBEDDING].dtype)
        grown = jnp.concatenate([got[EMBEDDING], rows * jnp.std(got[EMBEDDING])])
        got[EMBEDDING] = jax.device_put(grown, checkpoints.flatten(param_sh)[EMBEDDING])
        log.info("init_from: %d new embedding rows (vocabulary %d -> %d)", new[0] - old[0], old[0], new[0])
    bad = [
        f"{p} {tuple(got[p].shape) if p in got else 'missing'} vs {tuple(w.shape)}"
        for p, w in want.items()
        if p not in got or got[p].shape != w.shape
    ]
    if bad:
        raise ConfigError(
            f"init_from {cfg.init_from}: the export's sizes differ from this run's model (export vs run): "
            + "; ".join(bad[:4])
            + (f" and {len(bad) - 4} more" if len(bad) > 4 else "")
        )
    return checkpoints.unflatten(got)


def make_state(
    cfg: ml_collections.ConfigDict,
    model: SketcherModel,
    tx: optax.GradientTransformation,
    mesh: jax.sharding.Mesh,
) -> TrainState:
    """A fresh TrainState placed on the mesh: params from `init_from` (an export) or `model.init`,
    logically sharded, Adam moments following them, scalars replicated."""
    param_sh = sharding.logical_sharding(model.abstract_params(), mesh)
    if cfg.init_from:
        params = load_init(cfg, model, param_sh)
    else:
        params = jax.jit(model.init, out_shardings=param_sh)(jax.random.key(cfg.seed))
    opt_sh = sharding.optimizer_sharding(tx, jax.eval_shape(tx.init, params), param_sh, mesh)
    state = TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=jax.jit(tx.init, out_shardings=opt_sh)(params),
        ema_params=jax.tree.map(jnp.copy, params) if cfg.optimizer.ema_decay > 0 else None,
    )
    replicated = sharding.replicated(mesh)
    return jax.device_put(
        state,
        jax.tree.map(
            lambda x: x.sharding if isinstance(x.sharding, jax.sharding.NamedSharding) else replicated, state
        ),
    )


def prepare(cfg: ml_collections.ConfigDict, model: SketcherModel, tokenizer, mesh: jax.sharding.Mesh):
    """(input, updates, (optimizer, schedules), fresh state). On the built-in dataset with a fresh init
    (the quickstart), the state (param init and Adam moments: compiled programs, nothing imported or
    read) is built in a second thread while the input is prepared, which on a first run is the MJX
    generation, compiling on one core. Otherwise one after the other: loading `init_from` beside the
    input's imports once failed in a lazily imported module (TypeError: 'LazyModule' object is not
    callable), and a given `data.path` is quick to prepare."""
    data_parallel = mesh.shape["data"] * mesh.shape["fsdp"]
    if cfg.num_epochs > 0 or cfg.init_from or cfg.data.path:
        data = make_input(cfg, model.config, tokenizer, data_parallel=data_parallel)
        steps = cfg.num_train_steps
        if cfg.num_epochs > 0:
            steps = max(1, cfg.num_epochs * data.epoch_size // cfg.batch_size)
        opt = make_optimizer(cfg, total_steps=steps)
        return data, steps, opt, make_state(cfg, model, opt[0], mesh)
    steps = cfg.num_train_steps
    opt = make_optimizer(cfg, total_steps=steps)
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="init") as pool:
        state = pool.submit(make_state, cfg, model, opt[0], mesh)
        data = make_input(cfg, model.config, tokenizer, data_parallel=data_parallel)
        return data, steps, opt, state.result()


def make_update(
    cfg: ml_collections.ConfigDict,
    model: SketcherModel,
    tx: optax.GradientTransformation,
    state: TrainState,
    mesh: jax.sharding.Mesh,
) -> Callable:
    """The jitted micro-step `(state, batch, rng) -> (state, metrics)`; the state is donated and keeps
    its shardings, the batch is split over the data axes."""
    step_cfg = StepConfig(
        perturb=cfg.augment.perturb,
        min_iou=cfg.augment.min_iou,
        point_radius=cfg.augment.point_radius,
        loss=LossWeights(cfg.loss.text, cfg.loss.action),
        ema_decay=cfg.optimizer.ema_decay,
        frozen=tuple(cfg.optimizer.frozen),
        sketch_in_state=bool(cfg.data.sketch_state),
        mode_parts=mode_parts(cfg),
    )
    state_sh = jax.tree.map(lambda x: x.sharding, state)
    return jax.jit(
        make_train_step(model, tx, step_cfg),
        in_shardings=(state_sh, sharding.batch_sharding(mesh), None),
        out_shardings=(state_sh, None),
        donate_argnums=0,
    )


def compile_parts(update: Callable, state: TrainState, data_iter, mesh, rng, parts: int) -> None:
    """Compile the micro-step of every one-mode part (the reasoning part at full length, the action part
    cut to `data.action_text_len`: different shapes, so two programs) in parallel threads before the
    loop, instead of one after the other at the loop's first two steps. The batches are peeked and the
    iterator rewound (`get_state` / `set_state`), so the loop sees the same sequence."""
    saved = data_iter.get_state()
    batches = [device_put(next(data_iter), mesh) for _ in range(parts)]
    data_iter.set_state(saved)
    with concurrent.futures.ThreadPoolExecutor(parts) as pool:
        list(pool.map(lambda b: update.lower(state, b, rng).compile(), batches))


# -- the loop ------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Rates:
    """Steady-state throughput between two log points (compile time and evals excluded)."""

    micro_batch: float  # samples per micro-step (the mean over one-mode parts)
    flops_per_sample: float
    suffix_tokens: int
    t: float = dataclasses.field(default_factory=time.perf_counter)
    n: int = 0

    def reset(self) -> None:
        self.t, self.n = time.perf_counter(), 0

    def record(self, text_tokens: float) -> dict[str, float]:
        dt = (time.perf_counter() - self.t) / max(self.n, 1)
        self.reset()
        return {
            "step_time": dt,
            "samples_per_s": self.micro_batch / dt,
            "tokens_per_s": (text_tokens + self.micro_batch * self.suffix_tokens) / dt,
            "mfu": self.flops_per_sample * self.micro_batch / dt / _peak_flops(),
        }


# Logged metrics are means over the micro-steps since the last log point, not the last step's, kept per
# one-mode part: with `data.action_text_len` the micro-steps alternate between a reasoning and an action
# part, and `_combine_parts` reports each loss from the part that has it.
_add_metrics = jax.jit(lambda a, b: jax.tree.map(jnp.add, a, b))
TEXT_METRICS = ("text_loss", "token_accuracy", "text_tokens")
ACTION_METRICS = ("action_loss", "action_elements")


def _combine_parts(parts: list[dict[str, float]]) -> dict[str, float]:
    """One part: its means. A reasoning and an action part: the text metrics of the first, the action
    metrics of the second, `loss` their sum (what the update minimises), the rest (gate, norms) averaged."""
    if len(parts) == 1:
        return parts[0]
    reasoning, action = parts
    out = {k: (reasoning[k] + action[k]) / 2 for k in reasoning}
    out.update({k: reasoning[k] for k in TEXT_METRICS} | {k: action[k] for k in ACTION_METRICS})
    out["loss"] = reasoning["loss"] + action["loss"]
    return out


def loop(
    cfg: ml_collections.ConfigDict,
    state: TrainState,
    update: Callable,
    data_iter,
    mesh: jax.sharding.Mesh,
    *,
    schedules: dict[str, Callable],
    ckpt: Checkpointer,
    metrics_log: MetricsLog,
    evaluator: Callable | None,
    rates: _Rates,
    total_micro: int,
    stop: threading.Event,
) -> dict:
    """Micro-steps from the state's step to `total_micro`: log every `log_every` (means over the steps
    since the last log point), evaluate every `eval_every`, checkpoint every `checkpoint_every` and at
    the end or on `stop`; returns the last logged metrics."""
    accum, rng = micro_steps(cfg), jax.random.key(cfg.seed + 1)
    parts = mode_parts(cfg)  # micro-step i is one-mode part i % parts (reasoning first)
    start = int(state.step)
    last: dict = {}
    windows, counts = [None] * parts, [0] * parts  # metrics summed on the device since the last log point
    bar = None  # starts after the first step, so that compilation is not counted as a step
    if parts > 1 and total_micro - start >= parts:
        compile_parts(update, state, data_iter, mesh, rng, parts)
    try:
        for i in range(start, total_micro):
            state, m = update(state, device_put(next(data_iter), mesh), rng)
            p = i % parts
            windows[p], counts[p] = m if windows[p] is None else _add_metrics(windows[p], m), counts[p] + 1
            rates.n += 1
            done = i + 1
            if bar is None:
                jax.block_until_ready(m)
                if done % cfg.log_every and done != total_micro:
                    rates.reset()  # rates from the next log on are steady-state (compile excluded)
                bar = cli.progress_bar(total_micro, "train", "step", initial=done, dynamic_ncols=True)
            else:
                bar.update(1)
            if done % cfg.log_every == 0 or done == total_micro:
                sums = [(jax.device_get(w), n) for w, n in zip(windows, counts) if n]
                text_tokens = sum(float(w["text_tokens"]) for w, _ in sums) / sum(n for _, n in sums)
                last = {
                    "step": done,
                    **_combine_parts([{k: float(v) / n for k, v in w.items()} for w, n in sums]),
                    **rates.record(text_tokens),
                    **{f"lr/{g}": float(s(done // accum)) for g, s in schedules.items()},
                }
                metrics_log.write(done, last)
                windows, counts = [None] * parts, [0] * parts
                bar.set_postfix(loss=f"{last['loss']:.4f}", refresh=False)
            if evaluator is not None and (done % cfg.eval_every == 0 or done == total_micro):
                scores = evaluator(state.params)
                metrics_log.write(done, scores)
                last.update(scores)
                rates.reset()
            if stop.is_set():
                ckpt.save(done, state, data_iter, force=True)
                break
            ckpt.save(done, state, data_iter, force=done == total_micro)
    finally:
        if bar is not None:
            bar.close()
    return last


def train(cfg: ml_collections.ConfigDict, workdir: str | Path, stop: threading.Event | None = None) -> dict:
    """Runs (or resumes) training; returns the last logged metrics. Setting `stop` (or SIGTERM /
    SIGINT) saves a checkpoint and returns at the next step boundary."""
    workdir = Path(workdir).expanduser().absolute()
    try:
        mesh = sharding.make_mesh(**dict(cfg.mesh))
    except ValueError as e:
        raise ConfigError(f"mesh: {e}") from None
    validate(cfg, mesh)
    tokenizer, model = make_model(cfg)
    mcfg = model.config
    data, steps, (tx, schedules), state = prepare(cfg, model, tokenizer, mesh)
    data_iter = iter(data.dataset)
    ckpt = Checkpointer(workdir, every=cfg.checkpoint_every, keep=cfg.keep_checkpoints)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state)
    restored = ckpt.restore_latest(abstract, data_iter)
    if restored is not None:
        state, at = restored
        log.info("resumed from step %d in %s", at, ckpt.directory)
    write_assets(workdir, cfg, mcfg, tokenizer, data)
    update = make_update(cfg, model, tx, state, mesh)
    total, at = steps * micro_steps(cfg), int(state.step)
    if at >= total:
        log.info("%s already holds step %d of %d: nothing to train", workdir, at, total)
    else:
        log.info(
            "training %s stage %d: micro-steps %d-%d (%d updates of batch %d; the first step compiles, %s)",
            cfg.variant,
            cfg.stage,
            at + 1,
            total,
            steps,
            cfg.batch_size,
            "about 20 s on 2 CPU cores" if jax.default_backend() == "cpu" else "about a minute",
        )

    evaluator = None
    if cfg.eval_every:
        from train.closed_loop import ClosedLoopEval  # agent + MJX only when evaluating

        evaluator = ClosedLoopEval(cfg, model, tokenizer, data.path)
    metrics_log = MetricsLog(workdir, tensorboard=cfg.tensorboard, enabled=jax.process_index() == 0)
    flops = train_flops_per_sample(mcfg, data.text_len)
    rates = _Rates(data.micro_batch / data.mode_parts, flops, 1 + mcfg.action_horizon)
    try:
        signals = stop_on_signals(stop or threading.Event(), log, "saving a checkpoint and stopping")
        with signals as stop_event:
            return loop(
                cfg,
                state,
                update,
                data_iter,
                mesh,
                schedules=schedules,
                ckpt=ckpt,
                metrics_log=metrics_log,
                evaluator=evaluator,
                rates=rates,
                total_micro=total,
                stop=stop_event,
            )
    finally:
        metrics_log.close()
        ckpt.wait()
        ckpt.close()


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
    if _WORKDIR.value is None:
        raise ConfigError("--workdir is required")
    if _DISTRIBUTED.value:
        jax.distributed.initialize(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
    last = train(_CONFIG.value, _WORKDIR.value)
    keys = ("step", "loss", "text_loss", "action_loss", "token_accuracy", "gate_accuracy", "step_time")
    if last:
        print("final:", json.dumps({k: round(last[k], 5) for k in keys if k in last}))


if __name__ == "__main__":
    flags.mark_flags_as_required(["config"])
    cli.run_absl(main, (ConfigError, DatasetError, ExportError, CheckpointMismatchError))
