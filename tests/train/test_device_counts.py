"""A training checkpoint saved on 8 (fake CPU) devices under FSDP restores onto 1 device with identical
values, and the reverse: Orbax reshards to whatever shardings the restoring run asks for."""

import grain
import jax
import numpy as np
import optax

from sketcher_jax import sharding
from sketcher_jax.models import SketcherModel, get_model_config
from train.checkpointing import Checkpointer
from train.step import TrainState


def _state(model, tx, mesh, seed):
    """A TrainState placed with the model's logical shardings on `mesh`, after one Adam update."""
    param_sh = sharding.logical_sharding(model.abstract_params(), mesh)
    params = jax.jit(model.init, out_shardings=param_sh)(jax.random.key(seed))
    grads = jax.tree.map(lambda p: jax.random.normal(jax.random.key(seed + 1), p.shape, p.dtype), params)
    opt = jax.jit(tx.init)(params)
    updates, opt = jax.jit(tx.update)(grads, opt, params)
    state = TrainState(step=np.int32(1), params=optax.apply_updates(params, updates), opt_state=opt)
    rep = sharding.replicated(mesh)
    shard = jax.tree.map(lambda x: x.sharding if isinstance(x, jax.Array) and x.ndim else rep, state)
    return jax.device_put(state, shard)


def _abstract(state):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state)


def test_checkpoint_restores_across_device_counts(tmp_path):
    model = SketcherModel(get_model_config("tiny"))
    tx = optax.adamw(1e-3)
    mesh8 = sharding.make_mesh(data=1, fsdp=8)
    mesh1 = sharding.make_mesh(devices=jax.devices()[:1])
    on8, on1 = _state(model, tx, mesh8, 0), _state(model, tx, mesh1, 7)
    split = [x for x in jax.tree.leaves(on8) if len(x.sharding.device_set) == 8 and not x.is_fully_replicated]
    assert len(split) > 10  # FSDP really splits the params and Adam moments
    for name, saved, target in (("8to1", on8, on1), ("1to8", on1, on8)):
        data = iter(grain.MapDataset.range(4).to_iter_dataset())
        ckpt = Checkpointer(tmp_path / name, every=1, keep=1, async_save=False)
        ckpt.save(1, saved, data, force=True)
        ckpt.wait()
        restored, step = ckpt.restore_latest(_abstract(target), data)
        ckpt.close()
        assert step == 1
        for a, b, t in zip(jax.tree.leaves(saved), jax.tree.leaves(restored), jax.tree.leaves(target)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
            assert b.sharding.is_equivalent_to(t.sharding, b.ndim)
