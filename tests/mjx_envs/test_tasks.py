"""The three layout-dependent tasks on CPU, host side and layouts only (no physics compiled here; their
expert rollouts and GT sketches run in test_envs.py): scene, layouts that resolve the roles
geometrically, instruction phrasings, subtask texts, active subtasks, config errors."""

import jax
import mujoco
import numpy as np
import pytest

import mjx_envs
from mjx_envs import scene
from mjx_envs.env import EnvConfig
from mjx_envs.tasks import referring, tidy

N_LAYOUTS = 48


def _layouts(name):
    """(env, tvars, object xy, fixture xy) of N_LAYOUTS resets' layouts (one small jit, no physics)."""
    env = mjx_envs.make(name)

    def one(rng):
        k_task, k_lay = jax.random.split(rng)
        tv = env.task.sample_vars(k_task, env.num_objects)
        return env.task.layout(env, k_lay, tv)

    xy, fix, tv = jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(0), N_LAYOUTS))
    return env, jax.tree.map(np.asarray, tv), np.asarray(xy), np.asarray(fix)


def _tv(tvars, b):
    return {k: v[b] for k, v in tvars.items()}


def test_scene_fixtures_are_static_mocap_bodies_that_only_touch_objects():
    env = mjx_envs.make("place_cups_on_plates")
    m = env.mj_model
    assert env.num_fixtures == 3 and m.nmocap == 3
    assert not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)

    def pairs(a, b):
        a, b = m.geom(a).id, m.geom(b).id
        return bool(m.geom_contype[a] & m.geom_conaffinity[b]) or bool(
            m.geom_contype[b] & m.geom_conaffinity[a]
        )

    assert pairs("fix0", "obj0") and not pairs("fix0", "finger_l") and not pairs("fix0", "table")
    assert not pairs("fix0", "fix1")
    assert m.geom("obj0_opening").contype == 0  # the cup's opening is drawn only
    tray = mjx_envs.make("tidy_table").mj_model
    assert tray.geom("fix0").contype == 0  # visual floor: objects rest on the table inside the walls
    assert all(tray.geom(f"fix0_wall{j}").contype == 1 for j in range(4))
    with pytest.raises(ValueError, match="fixture kind"):
        scene.FixtureSpec("bowl", "white", (0.04, 0.04, 0.01))


def test_bad_env_config_names_the_problem():
    with pytest.raises(ValueError, match="disturb_prob"):
        EnvConfig(disturb_prob=1.5)
    with pytest.raises(ValueError, match="disturb_window"):
        EnvConfig(disturb_window=(30, 10))
    with pytest.raises(TypeError):
        mjx_envs.make("tidy_table", no_such_option=1)


def test_cups_go_to_their_clearly_nearest_distinct_plates():
    env, tv, xy, fix = _layouts("place_cups_on_plates")
    for b in range(N_LAYOUTS):
        objs, plates = tv["objs"][b], tv["plates"][b]
        assert sorted(objs) == [0, 1] and plates[0] != plates[1]
        for cup, plate in zip(objs, plates):
            d = np.linalg.norm(fix[b] - xy[b, cup], axis=1)
            assert np.argmin(d) == plate and np.sort(d)[1] - d.min() > 0.02
        pts = np.concatenate([xy[b], fix[b]])
        dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts))
        assert dist.min() > 0.07  # distinct cells
    texts = env.task.subtask_texts(env, _tv(tv, 0))
    assert texts[0].startswith(f"place the {env.obj_colors[tv['objs'][0][0]]} cup on the ")
    assert env.fixtures[tv["plates"][0][0]].color in texts[0]


def _referred(xy, rel, ref):
    """The block a relation names (numpy re-statement of the task's rule), or None if ambiguous."""
    blocks = [i for i in range(1, len(xy)) if i != ref]
    d = {i: np.linalg.norm(xy[i] - xy[ref]) for i in blocks}
    if rel in (referring.CLOSEST, referring.FARTHEST):
        order = sorted(blocks, key=d.get, reverse=rel == referring.FARTHEST)
        return order[0] if abs(d[order[0]] - d[order[1]]) > 0.02 else None
    side = 1 if rel == referring.LEFT_OF else -1
    fits = [i for i in blocks if abs(xy[i, 0] - xy[ref, 0]) < 0.05 and side * (xy[i, 1] - xy[ref, 1]) > 0.06]
    return fits[0] if len(fits) == 1 else None


def test_referring_expressions_resolve_to_one_block():
    env, tv, xy, fix = _layouts("pick_place_referring")
    assert env.obj_colors[0] == "purple" and env.scene_config.blocks[0].noun == "cup"
    rels = tv["relation"]
    assert set(rels.tolist()) == set(range(len(referring.RELATIONS)))
    for b in range(N_LAYOUTS):
        target, ref = tv["objs"][b]
        assert target != 0 and _referred(xy[b], int(rels[b]), int(ref)) == target
        assert (ref == 0) == (rels[b] <= referring.FARTHEST)
        assert np.min(np.linalg.norm(xy[b] - fix[b, 0], axis=1)) > 0.07  # the bin has its own cell
    seen = {}
    for b in range(N_LAYOUTS):
        t = _tv(tv, b)
        texts = {env.instruction(t, seed) for seed in range(8)}
        assert len(texts) >= 3 and all("bin" in x for x in texts)
        assert not any(x.startswith("the ") for x in texts)  # imperative: "The task is to {instruction}"
        if rels[b] > referring.FARTHEST:  # "left of the red block": names the reference, not the target
            assert all(env.obj_colors[t["objs"][1]] in x for x in texts)
        (sub,) = env.task.subtask_texts(env, t)
        assert sub.startswith(f"put the {env.obj_colors[t['objs'][0]]} block, the block ") and "bin" in sub
        seen[int(rels[b])] = sub
    assert "closest to the purple cup" in seen[referring.CLOSEST]
    assert "left of the" in seen[referring.LEFT_OF]


def test_tidy_table_uses_three_to_five_objects_and_two_subtasks_each():
    env, tv, xy, fix = _layouts("tidy_table")
    assert env.task.num_subtasks == 10 and env.task.pick_subtasks == (0, 2, 4, 6, 8)
    assert set(tv["num"].tolist()) == {3, 4, 5}
    hx, hy = tidy.TRAY.footprint
    for b in range(N_LAYOUTS):
        t = _tv(tv, b)
        n = int(t["num"])
        used, unused = t["objs"][:n], t["objs"][n:]
        assert np.all(xy[b, unused, 0] < -0.5)  # parked off the table
        rel = np.abs(xy[b, used] - fix[b, 0]) - (hx, hy)
        assert np.all(rel.max(axis=1) > 0.02)  # clear of the tray
        assert env.num_subtasks_of(t) == 2 * n
        np.testing.assert_array_equal(np.asarray(env.task.active_subtasks(t)), np.arange(10) < 2 * n)
        texts = [env.subtask_text(t, k) for k in range(2 * n)]
        names = [f"{env.obj_colors[o]} {env.scene_config.blocks[o].noun}" for o in used]
        assert texts == [x for nm in names for x in (f"pick up the {nm}", f"put the {nm} in the tray")]
        assert env.subtask_text(t, 10) == texts[-1]
        assert env.task.scene_objects(env, t) == names + ["tray"]
    t = _tv(tv, 0)
    phrasings = {env.instruction(t, seed) for seed in range(10)}
    assert len(phrasings) >= 4 and all("tray" in x for x in phrasings)
    names = [env.obj_colors[o] for o in t["objs"][: int(t["num"])]]
    assert any(all(c in x for c in names) for x in phrasings)
