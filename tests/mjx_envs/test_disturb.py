"""Disturbance events on CPU: an object is teleported mid-episode, `State.info` records it, the expert
replans (back to RETREAT -> APPROACH) and still succeeds. One task, one compiled batched step."""

import jax
import numpy as np
import pytest

import mjx_envs
from mjx_envs import expert
from mjx_envs.env import DISTURB_EXTRA_STEPS
from mjx_envs.evaluate import batched_expert_fns

TASK, B, SEED = "place_cups_on_plates", 4, 1


@pytest.fixture(scope="module")
def rollout():
    env = mjx_envs.make(TASK, disturb_prob=1.0)
    reset, step = batched_expert_fns(env)
    state, es = reset(jax.random.split(jax.random.PRNGKey(SEED), B))
    trace = [(state, es)]
    for _ in range(env.max_steps):
        state, es = step(state, es)
        trace.append((jax.tree.map(np.asarray, state), jax.tree.map(np.asarray, es)))
    return env, trace


def test_disturbance_is_scheduled_recorded_and_moves_the_current_object(rollout):
    env, trace = rollout
    assert env.max_steps == env.task.max_steps + DISTURB_EXTRA_STEPS
    lo, hi = env.config.disturb_window
    steps = np.asarray(trace[0][0].info["disturb_step"])
    assert np.all((steps >= lo) & (steps <= hi)) and len(set(steps.tolist())) > 1
    assert not np.any(np.asarray(trace[0][0].info["disturbed"]))
    final = trace[-1][0]
    assert np.all(final.info["disturbed"])
    for b, d in enumerate(steps):
        before, after = trace[d - 1][0], trace[d][0]
        assert not before.info["disturbed"][b] and after.info["disturbed"][b]
        k = min(int(before.info["subtask"][b]), env.task.num_subtasks - 1)
        obj = int(before.info["task"]["objs"][b, k])
        p0, p1 = before.obs["objects"][b, :, :3], after.obs["objects"][b, :, :3]
        assert np.linalg.norm(p1[obj, :2] - p0[obj, :2]) > 0.05  # moved for real
        assert abs(p1[obj, 2] - env.obj_half[obj]) < 0.01  # upright on the table
        others = [i for i in range(env.num_objects) if i != obj]
        np.testing.assert_allclose(p1[others], p0[others], atol=0.02)  # only it was moved
        fix = np.asarray(after.data.xpos[b, env.fix_body, :2])
        outside = np.max(np.abs(p1[obj, :2] - fix) - env.fix_footprint, axis=1)
        assert np.all(outside > 0.0)  # not dropped onto a plate


def test_expert_replans_and_succeeds(rollout):
    env, trace = rollout
    steps = np.asarray(trace[0][0].info["disturb_step"])
    replanned = 0
    for b, d in enumerate(steps):
        phase_at_d = int(trace[d][1].phase[b])  # decided from state d - 1, before the expert saw it
        phase_next = int(trace[d + 1][1].phase[b])  # decided from state d
        if expert.DESCEND <= phase_at_d <= expert.LOWER:
            assert phase_next == expert.RETREAT
            replanned += 1
    assert replanned >= 1, "no env was mid-grasp at its disturbance; pick another SEED"
    final_state, final_es = trace[-1]
    assert not np.any(final_state.info["failed"])
    np.testing.assert_array_equal(final_state.metrics["success"], 1.0)
    np.testing.assert_array_equal(final_es.phase, expert.DONE)
    assert np.all(final_state.info["success_step"] > steps)
