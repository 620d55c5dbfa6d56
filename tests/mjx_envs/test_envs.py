"""MJX tabletop suite on CPU: API, determinism, expert success, GT sketches, MuJoCo C vs MJX, blow-ups.

MJX compiles slowly on CPU, so each task compiles its batched expert step (`batched_expert_fns`: the
expert's action, then `batched_step`, whose physics is compiled once per scene) and its batched reset,
cached per process and used by a single test per task (so pytest-xdist workers never compile a task twice).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import mjx_envs
from mjx_envs import expert, scene, sketch_gt
from mjx_envs.env import ACTION_DIM, PROPRIO_DIM
from mjx_envs.evaluate import batched_expert_fns, wilson_interval
from sketcher_jax.sketch import box_iou

B = 4
TASK_NAMES = ("stack_blocks", "place_a2b_left", "place_a2b_right", "rotate_object")
NEW_TASKS = ("place_cups_on_plates", "pick_place_referring", "tidy_table")  # tests/mjx_envs/test_tasks.py


def test_make_unknown_task_lists_tasks():
    with pytest.raises(ValueError, match="unknown task 'no_such_task'.*tidy_table"):
        mjx_envs.make("no_such_task")
    assert set(TASK_NAMES + NEW_TASKS) <= set(mjx_envs.TASKS)


def test_scene_cameras_materials_and_pruned_pairs():
    m = scene.build_model()
    assert [m.camera(i).name for i in range(m.ncam)] == ["ego", "wrist"]
    assert m.cam_fovy[m.camera("ego").id] == pytest.approx(scene.SceneConfig().ego_fovy)
    assert m.nmat >= len(scene.COLORS) and m.nlight >= 1
    assert not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # Static geoms never pair with static geoms or with the fingers.
    table, finger = m.geom("table").id, m.geom("finger_l").id

    def pairs(a, b):
        return bool(m.geom_contype[a] & m.geom_conaffinity[b]) or bool(
            m.geom_contype[b] & m.geom_conaffinity[a]
        )

    assert not pairs(table, table) and not pairs(table, finger) and not pairs(finger, m.geom("finger_r").id)
    assert pairs(table, m.geom("obj0").id) and pairs(finger, m.geom("obj0").id)
    assert pairs(m.geom("obj0").id, m.geom("obj1").id)


_CACHE = {}


def _compiled(name):
    """(env, batched jitted reset, batched jitted expert step) of a task, built once per process."""
    if name not in _CACHE:
        env = mjx_envs.make(name)
        _CACHE[name] = (env, *batched_expert_fns(env))
    return _CACHE[name]


# One test per task holds everything that needs that task's compiled functions, so that pytest-xdist
# never compiles a task twice; stack_blocks also carries the reset/step API and blow-up checks.
@pytest.mark.parametrize("name", TASK_NAMES + NEW_TASKS)
def test_expert_rollout_success_and_gt_sketches(name):
    env, reset, step = _compiled(name)
    if name == "stack_blocks":
        _check_reset_determinism_shapes_and_blowup_detection(env, reset, step)
    if name in NEW_TASKS:
        _check_reset_shapes(env, reset)
    ref_env = mjx_envs.make(name, reference_box=True)  # the same states' GT with the reference box on
    gt_fn = jax.jit(jax.vmap(lambda s: (sketch_gt.gt_arrays(env, s), sketch_gt.gt_arrays(ref_env, s))))
    state, es = reset(jax.random.split(jax.random.PRNGKey(7), B))
    gts = [gt_fn(state)]
    for t in range(env.task.max_steps):
        state, es = step(state, es)
        if t % 10 == 0:
            gts.append(gt_fn(state))
    # Expert success on B seeds, all subtasks done, no physics failure.
    assert not np.any(np.asarray(state.info["failed"]))
    np.testing.assert_array_equal(np.asarray(state.metrics["success"]), 1.0)
    np.testing.assert_array_equal(np.asarray(state.info["subtask"]), env.task.num_subtasks)
    np.testing.assert_array_equal(np.asarray(state.metrics["subtask_done"]), 1.0)
    assert np.all(np.asarray(es.phase) == expert.DONE)
    steps = np.asarray(state.info["success_step"])
    assert np.all((steps > 0) & (steps <= env.task.max_steps))
    # Ground-truth sketches along the way: valid, and plausible (the box holds the projected centre).
    W, H = env.config.image_width, env.config.image_height
    assert not env.config.reference_box  # off by default
    for gt, ref_gt in gts:
        for b in range(B):
            g = jax.tree.map(lambda x, b=b: np.asarray(x[b]), gt)
            assert g["visible"]
            sk = sketch_gt.to_sketch(env, g)
            assert int(g["ref"]) == -1 and sk.counts()["bbox"] == 1 and sk.counts()["arrow"] == 1
            # reference_box: a second box for the object the goal is placed against (blocks), none for
            # bins and turns; everything else as without
            r = jax.tree.map(lambda x, b=b: np.asarray(x[b]), ref_gt)
            for key in g.keys() - {"ref", "ref_bbox"}:
                np.testing.assert_array_equal(r[key], g[key], err_msg=key)
            has_ref = name in ("stack_blocks", "place_a2b_left", "place_a2b_right")
            two = sketch_gt.to_sketch(ref_env, r)
            assert (int(r["ref"]) >= 0) == has_ref and two.counts()["bbox"] == 1 + has_ref
            assert two.boxes[0] == sk.boxes[0]
            if has_ref:
                assert box_iou(two.boxes[0], two.boxes[1]) < 0.5
                rx1, ry1, rx2, ry2 = two.boxes[1]
                assert 3 < rx2 - rx1 < W / 3 and 3 < ry2 - ry1 < H / 3
            x1, y1, x2, y2 = sk.boxes[0]
            px, py = g["point"]  # projected object centre
            assert x1 <= px <= x2 and y1 <= py <= y2
            assert 3 < x2 - x1 < W / 3 and 3 < y2 - y1 < H / 3
            assert sk.arrows[0][:2] == sk.points[0] and sk.arrows[0][2:] == sk.star_points[0]
            assert sk.counts()["rotation"] == int(env.task.rotates)


def _check_reset_shapes(env, reset):
    st, es = reset(jax.random.split(jax.random.PRNGKey(0), B))
    assert st.obs["state"].shape == (B, PROPRIO_DIM) and st.obs["objects"].shape == (B, env.num_objects, 7)
    assert st.info["subtask_done"].shape == (B, env.task.num_subtasks) and st.reward.shape == (B,)
    assert st.info["task"]["objs"].shape == (B, env.task.num_roles)
    np.testing.assert_array_equal(np.asarray(st.info["disturb_step"]), -1)  # off by default
    assert not np.any(np.asarray(st.info["disturbed"]))
    fix = np.asarray(jax.vmap(env.fix_pos)(st.data))
    assert fix.shape == (B, env.num_fixtures, 3) and not np.allclose(fix[0], fix[1])
    objs = np.asarray(st.obs["objects"][:, :, :3])
    np.testing.assert_allclose(objs[..., 2], np.broadcast_to(env.obj_half, objs[..., 2].shape), atol=2e-3)


def _check_reset_determinism_shapes_and_blowup_detection(env, reset, step):
    rngs = jax.random.split(jax.random.PRNGKey(0), B)
    s1, s2 = reset(rngs), reset(rngs)
    st, es = s1
    assert st.obs["state"].shape == (B, PROPRIO_DIM) and st.obs["state"].dtype == jnp.float32
    assert st.obs["objects"].shape == (B, env.num_objects, 7)
    assert st.reward.shape == (B,) and st.done.shape == (B,)
    assert st.info["subtask_done"].shape == (B, env.task.num_subtasks)
    assert st.info["task"]["objs"].shape == (B, env.task.num_roles)
    for a, b in zip(jax.tree.leaves(s1), jax.tree.leaves(s2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Different seeds give different layouts; objects start apart.
    xy = np.asarray(st.obs["objects"][:, :, :2])
    assert not np.allclose(xy[0], xy[1])
    for b in range(B):
        d = np.linalg.norm(xy[b][:, None] - xy[b][None], axis=-1) + np.eye(env.num_objects)
        assert d.min() > 0.07
    assert env.action_to_ctrl(jnp.zeros(ACTION_DIM)).shape == (env.mj_model.nu,)

    # Blow-ups: env 0 NaN velocities, env 1 a runaway block, env 2 two blocks interpenetrating.
    qvel = st.data.qvel.at[0].set(jnp.nan).at[1, 8].set(1e4)
    a0, a1 = env.obj_qadr[0], env.obj_qadr[1]
    qpos = st.data.qpos.at[2, a1 : a1 + 3].set(st.data.qpos[2, a0 : a0 + 3])
    bad = st.replace(data=st.data.replace(qvel=qvel, qpos=qpos))
    b1, es1 = step(bad, es)
    np.testing.assert_array_equal(np.asarray(b1.info["failed"]), [True, True, True, False])
    np.testing.assert_array_equal(np.asarray(b1.metrics["failed"]), [1, 1, 1, 0])
    np.testing.assert_array_equal(np.asarray(b1.done), [1, 1, 1, 0])
    assert np.all(np.isfinite(np.asarray(b1.data.qpos))) and np.all(np.isfinite(np.asarray(b1.data.qvel)))
    b2, _ = step(b1, es1)  # done envs are frozen, the healthy one runs on
    np.testing.assert_array_equal(np.asarray(b2.data.qpos[:3]), np.asarray(b1.data.qpos[:3]))
    np.testing.assert_array_equal(np.asarray(b2.info["step"]), [1, 1, 1, 2])


@pytest.mark.parametrize("name", TASK_NAMES)
def test_instructions_and_subtask_texts(name):
    env = mjx_envs.make(name)
    tv = jax.tree.map(np.asarray, env.task.sample_vars(jax.random.PRNGKey(3), env.num_objects))
    colours = [env.obj_colors[i] for i in tv["objs"]]
    texts = {env.instruction(tv, seed) for seed in range(8)}
    assert len(texts) >= 3
    for t in texts:
        assert all(c in t for c in colours)
    for k in range(env.task.num_subtasks + 1):
        assert any(c in env.subtask_text(tv, k) for c in colours)


def test_mujoco_c_and_mjx_agree():
    """Same model and start state stepped by mj_step and mjx.step for 0.3 s: the gripper moves and
    closes in free space, one block falls 1 cm onto the table, the others rest on it."""
    m = scene.build_model()
    d = mujoco.MjData(m)
    d.qpos[:3] = (-0.1, 0.1, 0.15)
    d.qpos[4:6] = scene.FINGER_OPEN
    a0 = m.jnt_qposadr[m.joint("obj0").id]
    d.qpos[a0 + 2] += 0.01
    d.ctrl[:] = (-0.05, 0.15, 0.12, 0.3, 0.01, 0.01)
    mujoco.mj_forward(m, d)
    mx = mjx.put_model(m)
    dx = mjx.put_data(m, d)
    n = 60
    step = jax.jit(lambda dx: jax.lax.fori_loop(0, n, lambda _, x: mjx.step(mx, x), dx))
    dx = step(dx)
    for _ in range(n):
        mujoco.mj_step(m, d)
    assert d.ncon >= 4  # blocks rest on the table
    assert d.qpos[a0 + 2] == pytest.approx(scene.DEFAULT_BLOCKS[0].half, abs=1e-3)  # obj0 has landed
    np.testing.assert_allclose(np.asarray(dx.qpos), d.qpos, atol=1e-3)
    np.testing.assert_allclose(np.asarray(dx.qvel), d.qvel, atol=2e-2)


def test_wilson_interval():
    lo, hi = wilson_interval(95, 100)
    assert 0.88 < lo < 0.95 < hi < 0.99
    assert wilson_interval(0, 0) == (0.0, 1.0)
