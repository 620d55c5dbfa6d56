"""Vectorised scripted expert: a JAX state machine over pick-and-place waypoints (jit/vmap-safe).

Each subtask k of the task is "move object `obj` to `goal` (and turn it by `dyaw`)", read from
`task.goal` every step, so the plan follows the scene (e.g. a base block that was nudged). Phases:

  APPROACH above the object -> DESCEND -> GRASP (close, wait) -> LIFT -> MOVE above the goal (turning)
  -> LOWER -> RELEASE (open, wait) -> RETREAT up -> APPROACH of the env's current subtask ... -> DONE

A failed grasp (object not lifted) goes to RETREAT and retries; a failed placement is retried because
the next subtask is taken from the env's `info['subtask']`, which only advances on completion. A "pick"
subtask (`task.pick_subtasks`) is done once the object is lifted: from LIFT on, the expert switches to
the env's next subtask (the same object's placement) and carries on without letting go. After a
disturbance (`info['disturbed']` at `info['disturb_step']`: an object was moved) the expert replans:
anywhere between DESCEND and LOWER it goes to RETREAT (open, up) and then approaches afresh. The
commanded target moves towards the phase's waypoint at a bounded speed; phases end when the measured
tool centre point reaches the waypoint (or on a per-phase timeout). Output: absolute actions f32[5].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mjx_envs.tasks.base import wrap_period

APPROACH, DESCEND, GRASP, LIFT, MOVE, LOWER, RELEASE, RETREAT, DONE = range(9)
PHASE_NAMES = ("approach", "descend", "grasp", "lift", "move", "lower", "release", "retreat", "done")

HOVER = 0.07  # approach height above the object centre (m)
CLEARANCE = 0.075  # carry height above the higher of pick and goal (m)
GRASP_DZ = 0.003  # tool centre point above the object centre when grasping (m)
VMAX = 0.035  # max change of the commanded position per control step (m)
YAW_MAX = 0.2  # max change of the commanded yaw per control step (rad)
TIMEOUT = (40, 20, 0, 20, 40, 20, 0, 20, 0)  # per phase, control steps
WAIT = (0, 0, 4, 0, 0, 0, 3, 0, 0)  # fixed-duration phases
NOISE_HOLD = 5  # control steps between the knots of the injected demonstration noise


@struct.dataclass
class ExpertState:
    phase: jax.Array  # int32[]
    timer: jax.Array  # int32[]
    k: jax.Array  # int32[] subtask being executed
    cmd: jax.Array  # f32[4] commanded x, y, z, yaw
    grip: jax.Array  # f32[] commanded gripper (0 open, 1 closed)
    pick_z: jax.Array  # f32[] object height latched before the grasp (sets the carry height)


def init(env, state) -> ExpertState:
    """Expert state for a fresh env state (unbatched; vmap it for batches)."""
    d = state.data
    cmd = jnp.concatenate([env.ee_pos(d), env.ee_yaw(d)[None]])
    z = jnp.zeros((), jnp.int32)
    return ExpertState(phase=z, timer=z, k=z, cmd=cmd, grip=jnp.zeros(()), pick_z=jnp.zeros(()))


def act(env, state, es: ExpertState) -> tuple[jax.Array, ExpertState]:
    """(action f32[5], next ExpertState) for one env; pure and branch-free."""
    task, d = env.task, state.data
    nsub = task.num_subtasks
    env_k = state.info["subtask"]
    # Latch the env's subtask when approaching; after a completed pick, take its placement subtask.
    picked = jnp.asarray(env.is_pick())[es.k] & (es.phase >= LIFT) & (es.phase <= LOWER) & (env_k > es.k)
    k = jnp.where((es.phase == APPROACH) | picked, env.current_subtask(state.info), es.k)
    obj, goal, dyaw = task.goal(env, d, state.info["task"], k)
    p = env.obj_pos(d)[obj]
    half = jnp.asarray(env.obj_half)[obj]
    ee, ee_yaw = env.ee_pos(d), env.ee_yaw(d)
    grasp_yaw = wrap_period(env.obj_yaw(d)[obj], jnp.asarray(env.obj_symmetry)[obj])
    pick_z = jnp.where(es.phase <= DESCEND, p[2], es.pick_z)
    carry_z = jnp.maximum(goal[2], pick_z) + CLEARANCE
    place_yaw = ee_yaw + dyaw
    # Travel at the current height until above the object, then come down (never sweep over stacks).
    far = jnp.linalg.norm(ee[:2] - p[:2]) > 0.02
    approach_z = jnp.where(far, jnp.maximum(es.cmd[2], p[2] + HOVER), p[2] + HOVER)

    def wp(xy, z, yaw):
        return jnp.concatenate([xy, jnp.reshape(z, (1,)), jnp.reshape(yaw, (1,))])

    waypoints = jnp.stack(
        [
            wp(p[:2], approach_z, grasp_yaw),  # APPROACH
            wp(p[:2], p[2] + GRASP_DZ, grasp_yaw),  # DESCEND
            es.cmd,  # GRASP
            wp(es.cmd[:2], carry_z, es.cmd[3]),  # LIFT
            wp(goal[:2], carry_z, place_yaw),  # MOVE
            wp(goal[:2], goal[2] + GRASP_DZ, place_yaw),  # LOWER
            es.cmd,  # RELEASE
            wp(es.cmd[:2], goal[2] + HOVER, es.cmd[3]),  # RETREAT
            es.cmd,  # DONE
        ]
    )
    target = waypoints[es.phase]
    grip = jnp.asarray([0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0])[es.phase]
    step_lim = jnp.array([VMAX, VMAX, VMAX, YAW_MAX])
    cmd = es.cmd + jnp.clip(target - es.cmd, -step_lim, step_lim)

    err = jnp.abs(jnp.concatenate([ee, ee_yaw[None]]) - target)
    at_cmd = jnp.all(jnp.abs(cmd - target) < 1e-6)
    xy_ok, z_ok, yaw_ok = jnp.max(err[:2]) < 0.006, err[2] < 0.008, err[3] < 0.05
    reached = (
        jnp.stack(
            [
                xy_ok & (err[2] < 0.015) & yaw_ok,  # APPROACH
                xy_ok & z_ok & yaw_ok,  # DESCEND
                False,
                err[2] < 0.012,  # LIFT
                xy_ok & yaw_ok,  # MOVE
                err[2] < 0.006,  # LOWER
                False,
                err[2] < 0.015,  # RETREAT
                False,
            ]
        )[es.phase]
        & at_cmd
    )
    timer = es.timer + 1
    timeout = (timer >= jnp.asarray(TIMEOUT)[es.phase]) & (jnp.asarray(TIMEOUT)[es.phase] > 0)
    waited = (timer >= jnp.asarray(WAIT)[es.phase]) & (jnp.asarray(WAIT)[es.phase] > 0)
    advance = reached | timeout | waited

    nxt = jnp.where(advance, es.phase + 1, es.phase)
    lifted = p[2] > half + 0.03
    nxt = jnp.where(advance & (es.phase == LIFT) & ~lifted, RETREAT, nxt)  # lost the object: retry
    nxt = jnp.where(advance & (es.phase == RETREAT), APPROACH, nxt)
    disturbed = state.info["disturbed"] & (state.info["disturb_step"] == state.info["step"])
    nxt = jnp.where(disturbed & (es.phase >= DESCEND) & (es.phase <= LOWER), RETREAT, nxt)  # replan
    nxt = jnp.where((nxt == APPROACH) & (env_k >= nsub), DONE, nxt)
    nxt = jnp.where(es.phase == DONE, DONE, nxt)
    changed = nxt != es.phase
    new = ExpertState(
        phase=nxt.astype(jnp.int32),
        timer=jnp.where(changed, 0, timer).astype(jnp.int32),
        k=k.astype(jnp.int32),
        cmd=cmd,
        grip=grip,
        pick_z=pick_z,
    )
    action = jnp.concatenate([cmd, grip[None]])
    return action, new


def noisy(action: jax.Array, prev_cmd: jax.Array, rng: jax.Array, step: jax.Array, sigma) -> jax.Array:
    """The action to execute when demonstrating with injected noise (DART), for one env.

    The commanded x, y, z get a smooth random offset (knots of N(0, sigma^2) m every `NOISE_HOLD` steps,
    linearly interpolated; drawn from the episode key `rng` and the step; `sigma` a float or a traced
    f32[], 0 gives the action unchanged), scaled by how fast the expert moves its command
    (|action - prev_cmd| / VMAX, at most 1). So the offset vanishes where the expert holds still or
    closes in on a waypoint, and its phase checks (which read the measured tool centre point) still pass.
    The label to record stays the clean `action`: the visited states leave the clean path and the labels
    lead back to it, which is what a cloned policy needs after its own errors.
    """
    k = step // NOISE_HOLD
    frac = (step % NOISE_HOLD).astype(jnp.float32) / NOISE_HOLD
    z0, z1 = (jax.random.normal(jax.random.fold_in(rng, i), (3,)) for i in (k, k + 1))
    speed = jnp.clip(jnp.linalg.norm(action[:3] - prev_cmd[:3]) / VMAX, 0.0, 1.0)
    offset = sigma * speed * ((1.0 - frac) * z0 + frac * z1)
    return jnp.asarray(action).at[:3].add(offset)
