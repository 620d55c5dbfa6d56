"""Per-device memory of the stage-3 training step under FSDP, from the compiled executable alone.

    python benchmarks/fsdp_memory.py [--variant pi0] [--devices 8] [--micro 16]

Runs on fake CPU devices (`--xla_force_host_platform_device_count`) unless `--platform gpu`: nothing is
allocated; the train step of `train/step.py` with the stage-3 optimiser is lowered with abstract,
sharded state (params and Adam moments by the logical rules, FSDP over all devices, the micro-batch
split over them) and compiled. Prints XLA's memory analysis per device (arguments = the state shard +
the batch shard, temporaries, outputs aliased to the donated state) and lists every large leaf that is
replicated, which should be none.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="pi0")
    ap.add_argument("--devices", type=int, default=8)
    ap.add_argument("--micro", type=int, default=16, help="global micro-batch (split over the devices)")
    ap.add_argument("--platform", default="cpu", help="cpu (fake devices) or the real backend")
    a = ap.parse_args()
    if a.platform == "cpu":
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={a.devices}"
        os.environ["JAX_PLATFORMS"] = "cpu"

    import flax.linen as nn
    import jax

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from train_bench import raw_batch

    from configs import stage3
    from sketcher_jax import sharding
    from sketcher_jax.models import SketcherModel, get_model_config
    from train.optimizer import make_optimizer
    from train.step import StepConfig, TrainState, make_train_step

    cfg = stage3.get_config(a.variant)
    mc = cfg.model
    mcfg = get_model_config(a.variant).replace(
        dtype=mc.dtype, param_dtype=mc.param_dtype, remat=mc.remat, attention=mc.attention
    )
    model = SketcherModel(mcfg)
    mesh = sharding.make_mesh(data=1, fsdp=a.devices, devices=jax.devices()[: a.devices])
    boxed = model.abstract_params()
    param_sh = sharding.logical_sharding(boxed, mesh)
    params = jax.tree.map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), nn.unbox(boxed), param_sh
    )
    cfg.grad_accumulation = 1
    tx, _ = make_optimizer(cfg, total_steps=1000)
    rep = sharding.replicated(mesh)
    abstract_opt = jax.eval_shape(tx.init, params)
    opt_sh = sharding.optimizer_sharding(tx, abstract_opt, param_sh, mesh)  # as train.main places it
    opt = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract_opt, opt_sh)
    state = TrainState(step=jax.ShapeDtypeStruct((), "int32", sharding=rep), params=params, opt_state=opt)
    text_len = cfg.data.max_len - mcfg.image_tokens - 1 - mcfg.action_horizon
    batch_sh = sharding.batch_sharding(mesh)
    raw = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=batch_sh),
        raw_batch(model, a.micro, text_len),
    )
    state_sh = jax.tree.map(lambda x: x.sharding, state)
    step = jax.jit(
        make_train_step(model, tx, StepConfig(frozen=tuple(cfg.optimizer.frozen))),
        in_shardings=(state_sh, batch_sh, None),
        out_shardings=(state_sh, None),
        donate_argnums=0,
    )
    t0 = time.perf_counter()
    compiled = step.lower(state, raw, jax.random.key(0)).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    gib = 2**30
    n_params = sum(x.size for x in jax.tree.leaves(params))
    bad = sharding.unsharded_large_leaves(param_sh, params) + sharding.unsharded_large_leaves(opt_sh, opt)
    print(
        f"{a.variant}: {n_params / 1e9:.2f} B params, fsdp={a.devices} on {jax.devices()[0].platform}, "
        f"micro-batch {a.micro} (seq {cfg.data.max_len}), compiled in {compile_s:.0f} s"
    )
    print(f"per device: arguments {mem.argument_size_in_bytes / gib:.2f} GiB (state + batch shard)")
    print(f"            temporaries {mem.temp_size_in_bytes / gib:.2f} GiB")
    print(f"            outputs {mem.output_size_in_bytes / gib:.2f} GiB")
    print(f"            aliased (donated) {mem.alias_size_in_bytes / gib:.2f} GiB")
    total = (
        mem.argument_size_in_bytes
        + mem.temp_size_in_bytes
        + mem.output_size_in_bytes
        - mem.alias_size_in_bytes
    )
    print(f"            peak estimate {total / gib:.2f} GiB")
    print(f"large (>= 1 Mi elements) replicated leaves: {bad if bad else 'none'}")


if __name__ == "__main__":
    main()
