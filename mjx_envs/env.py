"""Batched tabletop environment in the MuJoCo Playground style: pure, jittable `reset` / `step`.

Action (f32[5], absolute targets, see `ACTION_LAYOUT`):
  [0:3] x, y, z  tool-centre-point target in the world frame (m), clipped to the workspace
  [3]   yaw      gripper yaw target about world z (rad), clipped to [-3.2, 3.2]
  [4]   gripper  0 = open, 1 = closed (values between interpolate the finger targets)

Control runs at 1 / (timestep * n_substeps) Hz (default 10 Hz: 20 substeps of 5 ms).

`State.info` holds: rng (the episode key; disturbances draw from it), step (int32), subtask (int32:
index of the first incomplete subtask, == S when all are done), subtask_done (bool[S], monotone; a
subtask completes when its relation holds and the fingers are open, a task's "pick" subtasks while
holding; subtasks a task leaves inactive in an episode start done), success_step (int32, first step
at which the task was solved, -1 before), failed (bool, physics blow-up), disturb_step (int32, the step
at which a disturbance is scheduled, -1 for none) and disturbed (bool, it happened), and the task
variables under 'task' (e.g. 'objs': int32[K], the object ids of the task's roles). `State.metrics`
holds float32 success, failed, subtask_done (f32[S]) and penetration (deepest contact, m). Once `done`
(physics failure, or success when `done_on_success`), `step` returns the state unchanged.

Disturbances (`EnvConfig.disturb_prob` > 0; off by default): with that probability per episode, a step
is drawn uniformly from `disturb_window`; the control step that reaches it starts by teleporting the
current subtask's object to a free spot (the one of `DISTURB_CANDIDATES` random spots farthest from
every other object, fixture, the gripper and its old place), upright and at rest, unless the task is
already solved. The expert sees `info['disturbed']` with `info['step'] == info['disturb_step']` and
replans; a dataset marks that step as a scene change. Episodes then get `DISTURB_EXTRA_STEPS` more
steps (`TabletopEnv.max_steps`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mjx_envs import scene
from mjx_envs._mjx import mjx

ACTION_LAYOUT = ("x", "y", "z", "yaw", "gripper")
ACTION_DIM = len(ACTION_LAYOUT)
PROPRIO_DIM = 13  # qpos of x, y, z, yaw, finger_l, finger_r; their qvel; gripper opening command


@struct.dataclass
class State:
    """One environment state (or a batch of them, leading axis per field, under vmap)."""

    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array  # f32[]
    done: jax.Array  # f32[] (1.0 = terminal)
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Env knobs: control rate, image size for ground-truth sketches, failure thresholds, disturbances,
    the ground-truth sketch's reference box."""

    n_substeps: int = 20
    image_width: int = 224
    image_height: int = 224
    max_penetration: float = 0.015  # deeper contact (m) = physics failure
    max_qvel: float = 100.0  # faster joint velocity = physics failure
    done_on_success: bool = False
    layout_jitter: float = 0.01  # cell-centre jitter (m)
    yaw_range: float = 0.4  # initial object yaw in [-yaw_range, yaw_range] (rad)
    disturb_prob: float = 0.0  # probability per episode of one disturbance (object teleported)
    disturb_window: tuple[int, int] = (10, 40)  # control steps [lo, hi] the disturbance step is drawn from
    reference_box: bool = False  # GT sketches also box the object the goal is placed against (Task.reference)

    def __post_init__(self):
        if not 0.0 <= self.disturb_prob <= 1.0:
            raise ValueError(f"disturb_prob must be in [0, 1], got {self.disturb_prob}")
        lo, hi = self.disturb_window
        if not 1 <= lo <= hi:
            raise ValueError(f"disturb_window must be (lo, hi) with 1 <= lo <= hi, got {self.disturb_window}")
        if self.n_substeps < 1 or self.image_width < 1 or self.image_height < 1:
            raise ValueError(
                f"n_substeps and image sizes must be >= 1, got {self.n_substeps}, "
                f"{self.image_width}x{self.image_height}"
            )


# Layout grid: objects go to distinct cells, spaced so open fingers clear a neighbour.
GRID_X = (-0.10, 0.0, 0.10)
GRID_Y = (-0.18, -0.06, 0.06, 0.18)
GRID_DY = 0.12
# Disturbance spots are drawn in this region (visible and reachable).
DISTURB_LO, DISTURB_HI = (-0.13, -0.22), (0.13, 0.22)
DISTURB_CANDIDATES = 32
DISTURB_EXTRA_STEPS = 40  # episodes with disturbances get this many more control steps (replanning)


class TabletopEnv:
    """A task on the tabletop scene. `reset(rng) -> State`, `step(State, f32[5]) -> State`, both pure."""

    def __init__(self, task, config: EnvConfig | None = None, scene_config: scene.SceneConfig | None = None):
        self.task = task
        self.config = config or EnvConfig()
        self.scene_config = scene_config or task.scene_config()
        self.mj_model: mujoco.MjModel = scene.build_model(self.scene_config)
        self.mjx_model = mjx.put_model(self.mj_model)
        m = self.mj_model
        self.num_objects = len(self.scene_config.blocks)
        self.obj_size = np.array([b.size for b in self.scene_config.blocks], np.float32)  # f32[N, 3] half
        self.obj_half = self.obj_size[:, 2].copy()  # f32[N] half-height (resting centre height)
        self.obj_symmetry = np.array([b.symmetry for b in self.scene_config.blocks], np.float32)  # f32[N]
        self.obj_colors = tuple(b.color for b in self.scene_config.blocks)
        self.obj_qadr = np.array([m.jnt_qposadr[m.joint(f"obj{i}").id] for i in range(self.num_objects)])
        self.obj_vadr = np.array([m.jnt_dofadr[m.joint(f"obj{i}").id] for i in range(self.num_objects)])
        self.obj_body = np.array([m.body(f"obj{i}").id for i in range(self.num_objects)])
        self.fixtures = tuple(self.scene_config.fixtures)
        self.num_fixtures = len(self.fixtures)
        self.fix_body = np.array([m.body(f"fix{i}").id for i in range(self.num_fixtures)], np.int64)
        self.fix_mocap = np.asarray(m.body_mocapid, np.int64)[self.fix_body]
        self.fix_footprint = np.array([f.footprint for f in self.fixtures], np.float32).reshape(-1, 2)
        self.fix_top = np.array([f.top for f in self.fixtures], np.float32)  # f32[F]
        self.fix_colors = tuple(f.color for f in self.fixtures)
        self._is_pick = np.zeros(task.num_subtasks, bool)
        self._is_pick[list(task.pick_subtasks)] = True
        self.ego_cam = m.camera(scene.EGO_CAMERA).id
        self.ego_fovy = float(m.cam_fovy[self.ego_cam])
        self.dt = float(m.opt.timestep) * self.config.n_substeps
        cells = np.array([(x, y) for x in GRID_X for y in GRID_Y], np.float32)
        self._cells = cells  # f32[C, 2]
        # Neighbour of each cell at +/- one column in y (-1 when off the grid).
        ny = len(GRID_Y)
        col = np.arange(len(cells)) % ny
        self._nbr = {
            s: np.where((col + s >= 0) & (col + s < ny), np.arange(len(cells)) + s, -1) for s in (-1, 1)
        }

    @property
    def max_steps(self) -> int:
        """Control steps an episode gets: the task's, plus `DISTURB_EXTRA_STEPS` with disturbances on."""
        return self.task.max_steps + (DISTURB_EXTRA_STEPS if self.config.disturb_prob > 0 else 0)

    # -- geometry helpers (jittable) ---------------------------------------------------------------

    def ee_pos(self, data: mjx.Data) -> jax.Array:
        """f32[3] tool centre point (the slide joints' values)."""
        return data.qpos[0:3]

    def ee_yaw(self, data: mjx.Data) -> jax.Array:
        return data.qpos[3]

    def finger_opening(self, data: mjx.Data) -> jax.Array:
        """f32[] mean inner-face offset of the two fingers (m)."""
        return 0.5 * (data.qpos[4] + data.qpos[5])

    def obj_pos(self, data: mjx.Data) -> jax.Array:
        """f32[N, 3] object centres."""
        return data.xpos[self.obj_body]

    def obj_mat(self, data: mjx.Data) -> jax.Array:
        """f32[N, 3, 3] object rotation matrices (columns = body axes in world)."""
        return data.xmat[self.obj_body]

    def obj_yaw(self, data: mjx.Data) -> jax.Array:
        """f32[N] yaw of each object's x axis about world z (rad)."""
        mat = self.obj_mat(data)
        return jnp.arctan2(mat[:, 1, 0], mat[:, 0, 0])

    def fix_pos(self, data: mjx.Data) -> jax.Array:
        """f32[F, 3] fixture origins (centre of the footprint, at table height)."""
        return data.xpos[self.fix_body]

    def current_subtask(self, info: dict) -> jax.Array:
        """int32[]: the subtask being worked on, the episode's last one once all are done."""
        last = jnp.sum(self.task.active_subtasks(info["task"]).astype(jnp.int32)) - 1
        return jnp.minimum(info["subtask"], last)

    def is_pick(self) -> np.ndarray:
        """bool[S]: subtasks that complete while the object is held (no release needed)."""
        return self._is_pick

    def penetration(self, data: mjx.Data) -> jax.Array:
        """f32[] deepest active contact penetration (m, >= 0)."""
        con = data._impl.contact
        if con.dist.shape[0] == 0:
            return jnp.zeros(())
        return jnp.maximum(0.0, -jnp.min(con.dist))

    # -- reset / step ------------------------------------------------------------------------------

    @property
    def cells(self) -> np.ndarray:
        """f32[C, 2] layout grid cell centres (row-major: x rows of `GRID_Y` columns)."""
        return self._cells

    def grid_layout(self, rng: jax.Array, reserve: int) -> jax.Array:
        """f32[N, 2] object xy on distinct jittered grid cells; slot 0's +reserve y-neighbour stays free."""
        k0, k1, k2 = jax.random.split(rng, 3)
        ncell = len(self._cells)
        if reserve:
            nbr = jnp.asarray(self._nbr[reserve])
            first = jax.random.choice(k0, ncell, p=jnp.asarray(self._nbr[reserve] >= 0, jnp.float32))
            scores = jax.random.uniform(k1, (ncell,))
            scores = scores.at[first].set(-1.0).at[nbr[first]].set(-1.0)
            _, rest = jax.lax.top_k(scores, self.num_objects - 1)
            idx = jnp.concatenate([first[None], rest])
        else:
            _, idx = jax.lax.top_k(jax.random.uniform(k1, (ncell,)), self.num_objects)
        jit = self.config.layout_jitter
        return jnp.asarray(self._cells)[idx] + jax.random.uniform(
            k2, (self.num_objects, 2), minval=-jit, maxval=jit
        )

    def reset(self, rng: jax.Array) -> State:
        """A fresh episode: random task variables (which colour plays which role) and layout."""
        rng, k_task, k_lay, k_yaw = jax.random.split(rng, 4)
        tvars = self.task.sample_vars(k_task, self.num_objects)
        xy, fix_xy, tvars = self.task.layout(self, k_lay, tvars)
        yaw = jax.random.uniform(k_yaw, (self.num_objects,), minval=-1.0, maxval=1.0) * self.config.yaw_range
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = qpos.at[0:3].set(jnp.asarray(scene.HOME)).at[4:6].set(scene.FINGER_OPEN)
        pos = jnp.concatenate([xy, jnp.asarray(self.obj_half)[:, None] + 1e-4], axis=1)
        quat = jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], axis=1)
        qadr = self.obj_qadr[:, None] + np.arange(7)[None]
        qpos = qpos.at[qadr].set(jnp.concatenate([pos, quat], axis=1))
        ctrl = jnp.concatenate([jnp.asarray(scene.HOME), jnp.zeros(1), jnp.full(2, scene.FINGER_OPEN)])
        data = mjx.make_data(self.mjx_model).replace(qpos=qpos, ctrl=ctrl)
        if self.num_fixtures:
            fix = jnp.concatenate([fix_xy, jnp.zeros((self.num_fixtures, 1))], axis=1)
            data = data.replace(mocap_pos=data.mocap_pos.at[self.fix_mocap].set(fix))
        # Position kinematics only (bodies, geoms, cameras): much cheaper to compile than mjx.forward,
        # and mjx.step recomputes everything from qpos/qvel anyway.
        for fn in (mjx.kinematics, mjx.com_pos, mjx.camlight):
            data = fn(self.mjx_model, data)
        tvars = self.task.after_reset(self, data, tvars)
        inactive = ~self.task.active_subtasks(tvars)  # trailing subtasks this episode does not use
        info = {
            "rng": rng,
            "step": jnp.zeros((), jnp.int32),
            "subtask": jnp.sum(jnp.cumprod(inactive.astype(jnp.int32))).astype(jnp.int32),
            "subtask_done": inactive,
            "success_step": jnp.full((), -1, jnp.int32),
            "failed": jnp.zeros((), bool),
            "disturb_step": self._disturb_step(rng),
            "disturbed": jnp.zeros((), bool),
            "task": tvars,
        }
        metrics = self._metrics(data, info, jnp.zeros((), bool))
        return State(data, self._obs(data, jnp.zeros(())), jnp.zeros(()), jnp.zeros(()), metrics, info)

    def action_to_ctrl(self, action: jax.Array) -> jax.Array:
        """f32[5] absolute action -> f32[6] actuator controls (clipped to the ranges)."""
        lo, hi = self.mj_model.actuator_ctrlrange[:4].T
        target = jnp.clip(action[:4], lo, hi)
        finger = scene.FINGER_OPEN * (1.0 - jnp.clip(action[4], 0.0, 1.0))
        return jnp.concatenate([target, jnp.stack([finger, finger])]).astype(jnp.float32)

    def step(self, state: State, action: jax.Array) -> State:
        """Advance one control step (n_substeps physics steps) with absolute targets f32[5]."""
        data, disturbed = self.prepare_step(state, action)
        data, penetration = self.physics(data)
        return self.finish_step(state, action, data, penetration, disturbed)

    # `step` in three parts: only `physics` is expensive to compile, and it depends on the scene and
    # `n_substeps` alone, so tasks that share a scene can share its compiled program (`batched_physics`).

    def prepare_step(self, state: State, action: jax.Array) -> tuple[mjx.Data, jax.Array]:
        """(data with the action's controls and any due disturbance applied, bool[] disturbed so far)."""
        data = state.data.replace(ctrl=self.action_to_ctrl(action))
        disturbed = state.info["disturbed"]
        if self.config.disturb_prob > 0:
            hit = (
                (state.info["disturb_step"] == state.info["step"] + 1)
                & (state.info["success_step"] < 0)
                & (state.info["subtask"] < self.task.num_subtasks)
            )
            data = self._teleport(state, data, hit)
            disturbed = disturbed | hit
        return data, disturbed

    def physics(self, data: mjx.Data) -> tuple[mjx.Data, jax.Array]:
        """n_substeps MuJoCo steps -> (data, f32[] deepest contact penetration over the substeps)."""

        def substep(d, _):
            d = mjx.step(self.mjx_model, d)
            return d, self.penetration(d)

        data, pen = jax.lax.scan(substep, data, None, length=self.config.n_substeps)
        return data, jnp.max(pen)

    def finish_step(
        self, state: State, action: jax.Array, data: mjx.Data, penetration: jax.Array, disturbed: jax.Array
    ) -> State:
        """The next State from the stepped `data`: subtask progress, success, failure, observation."""
        info = dict(state.info)
        step = state.info["step"] + 1
        failed = self._blew_up(data, penetration)
        cond = self.task.conditions(self, data, info["task"])  # bool[S]
        released = self.finger_opening(data) > 0.6 * scene.FINGER_OPEN
        nsub = self.task.num_subtasks
        current = state.info["subtask"]
        newly = cond & (released | jnp.asarray(self._is_pick)) & (jnp.arange(nsub) <= current)
        done_flags = state.info["subtask_done"] | newly
        subtask = jnp.sum(jnp.cumprod(done_flags.astype(jnp.int32)))
        success = jnp.all(cond) & released & ~failed
        success_step = jnp.where((state.info["success_step"] < 0) & success, step, state.info["success_step"])
        info.update(
            step=step,
            subtask=subtask,
            subtask_done=done_flags,
            success_step=success_step,
            failed=failed,
            disturbed=disturbed,
        )
        metrics = self._metrics(data, info, success)
        done = failed | (success & self.config.done_on_success)
        # Sanitise a blown-up state so that NaNs never propagate into batched reductions.
        data = jax.tree.map(lambda new, old: jnp.where(failed, old, new), data, state.data)
        data = data.replace(
            qpos=jnp.nan_to_num(data.qpos), qvel=jnp.where(failed, 0.0, jnp.nan_to_num(data.qvel))
        )
        new = State(
            data=data,
            obs=self._obs(data, action[4]),
            reward=success.astype(jnp.float32),
            done=done.astype(jnp.float32),
            metrics=metrics,
            info=info,
        )
        # Frozen once done (the failure flag and metrics stay as they were at termination).
        return jax.tree.map(lambda old, nw: jnp.where(state.done > 0, old, nw), state, new)

    # -- disturbances -------------------------------------------------------------------------------

    def _disturb_step(self, rng: jax.Array) -> jax.Array:
        """int32[]: the step of this episode's disturbance, -1 for none (always -1 when they are off)."""
        if self.config.disturb_prob <= 0:
            return jnp.full((), -1, jnp.int32)
        k_on, k_step = jax.random.split(jax.random.fold_in(rng, 1))
        lo, hi = self.config.disturb_window
        on = jax.random.bernoulli(k_on, self.config.disturb_prob)
        return jnp.where(on, jax.random.randint(k_step, (), lo, hi + 1), -1).astype(jnp.int32)

    def free_spot(self, rng: jax.Array, data: mjx.Data, obj: jax.Array) -> jax.Array:
        """f32[2]: of `DISTURB_CANDIDATES` random xy, the one farthest (clearance) from every other object,
        every fixture, the gripper and `obj`'s own place."""
        cand = jax.random.uniform(
            rng, (DISTURB_CANDIDATES, 2), minval=jnp.asarray(DISTURB_LO), maxval=jnp.asarray(DISTURB_HI)
        )
        size = jnp.asarray(self.obj_size)
        radius = jnp.linalg.norm(size[:, :2], axis=1)  # f32[N] footprint circumradius
        pos = self.obj_pos(data)[:, :2]
        d_obj = jnp.linalg.norm(cand[:, None] - pos[None], axis=-1) - radius[None] - radius[obj]
        d_obj = jnp.where(jnp.arange(self.num_objects)[None] == obj, d_obj - 0.05, d_obj)  # move it for real
        clear = jnp.min(d_obj, axis=1)
        if self.num_fixtures:
            rel = jnp.abs(cand[:, None] - self.fix_pos(data)[None, :, :2]) - jnp.asarray(self.fix_footprint)
            d_fix = jnp.max(rel, axis=-1) - radius[obj]  # outside distance of the footprint rectangle
            clear = jnp.minimum(clear, jnp.min(d_fix, axis=1))
        d_ee = jnp.linalg.norm(cand - self.ee_pos(data)[:2], axis=1) - 0.07
        clear = jnp.minimum(clear, d_ee)
        return cand[jnp.argmax(clear)]

    def _teleport(self, state: State, data: mjx.Data, hit: jax.Array) -> mjx.Data:
        """`data` with the current subtask's object moved to a free spot, upright and at rest, where `hit`."""
        k = self.current_subtask(state.info)
        obj, _, _ = self.task.goal(self, state.data, state.info["task"], k)
        xy = self.free_spot(jax.random.fold_in(state.info["rng"], 2), state.data, obj)
        yaw = self.obj_yaw(state.data)[obj]
        z = jnp.asarray(self.obj_half)[obj] + 1e-4
        pose = jnp.concatenate(
            [xy, z[None], jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])]
        )
        qadr = jnp.asarray(self.obj_qadr)[obj] + jnp.arange(7)
        vadr = jnp.asarray(self.obj_vadr)[obj] + jnp.arange(6)
        qpos = data.qpos.at[qadr].set(jnp.where(hit, pose, data.qpos[qadr]))
        qvel = data.qvel.at[vadr].set(jnp.where(hit, 0.0, data.qvel[vadr]))
        return data.replace(qpos=qpos, qvel=qvel)

    # -- internals ---------------------------------------------------------------------------------

    def _blew_up(self, data: mjx.Data, penetration: jax.Array) -> jax.Array:
        """NaN/inf state, runaway velocity, or a contact deeper than `max_penetration` in any substep."""
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        fast = jnp.max(jnp.abs(data.qvel)) > self.config.max_qvel
        deep = penetration > self.config.max_penetration
        return ~finite | fast | deep

    def _metrics(self, data: mjx.Data, info: dict, success: jax.Array) -> dict[str, jax.Array]:
        return {
            "success": success.astype(jnp.float32),
            "failed": info["failed"].astype(jnp.float32),
            "subtask_done": info["subtask_done"].astype(jnp.float32),
            "penetration": jnp.nan_to_num(self.penetration(data), nan=1.0),
        }

    def _obs(self, data: mjx.Data, grip_cmd: jax.Array) -> dict[str, jax.Array]:
        proprio = jnp.concatenate([data.qpos[:6], data.qvel[:6], jnp.reshape(grip_cmd, (1,))])
        objects = jnp.concatenate([self.obj_pos(data), data.xquat[self.obj_body]], axis=1)
        return {"state": proprio.astype(jnp.float32), "objects": objects.astype(jnp.float32)}

    # -- host-side text ----------------------------------------------------------------------------

    def instruction(self, task_vars: dict, seed: int = 0) -> str:
        """Episode instruction for one env's task variables (numpy / host values), phrasing by seed."""
        return self.task.instruction(self, _host(task_vars), seed)

    def subtask_text(self, task_vars: dict, k: int) -> str:
        """Text of subtask `k` (clipped to the episode's last one) for one env."""
        texts = self.task.subtask_texts(self, _host(task_vars))
        return texts[min(int(k), len(texts) - 1)]

    def num_subtasks_of(self, task_vars: dict) -> int:
        """How many subtasks one env's episode uses (<= task.num_subtasks; the rest start done)."""
        return int(np.sum(np.asarray(self.task.active_subtasks(_host(task_vars)))))


# -- batched stepping with a shared physics compilation --------------------------------------------

_PHYSICS: dict = {}  # (scene, n_substeps) -> jitted batched physics


def batched_physics(env: TabletopEnv):
    """jit(vmap(env.physics)), one per (scene, n_substeps): the physics is most of a step's compile time
    and depends on neither the task nor the rest of the config, so the tasks of one scene (the block
    tasks all share theirs) compile it once per process and batch shape."""
    key = (env.scene_config, env.config.n_substeps)
    if key not in _PHYSICS:
        _PHYSICS[key] = jax.jit(jax.vmap(env.physics))
    return _PHYSICS[key]


_VIEWS: dict = {}  # (scene, width, height) -> jitted batched ego + wrist render


def batched_views(env: TabletopEnv):
    """jit(vmap(render)) of the ego and wrist cameras at the env's image size: Data[B] -> {camera: {"rgb":
    u8[B, H, W, 3], "depth", "segmentation"}}. Like the physics it depends only on the scene, so the tasks
    of one scene compile it once per process and batch shape."""
    c = env.config
    key = (env.scene_config, c.image_width, c.image_height)
    if key not in _VIEWS:
        from mjx_envs.render import Renderer  # the ray caster only where images are asked for

        cameras = (scene.EGO_CAMERA, scene.WRIST_CAMERA)
        renderer = Renderer(env.mj_model, cameras=cameras, width=c.image_width, height=c.image_height)
        _VIEWS[key] = jax.jit(jax.vmap(renderer.render))
    return _VIEWS[key]


@functools.cache
def batched_step(env: TabletopEnv):
    """step(State[B], f32[B, 5]) -> State[B], the batched `env.step` as three jitted parts, the physics
    from `batched_physics`; one per env, so the expert's and the agent's rollouts share its compilation."""
    prepare, physics, finish = (
        jax.jit(jax.vmap(env.prepare_step)),
        batched_physics(env),
        jax.jit(jax.vmap(env.finish_step)),
    )

    def step(state: State, action: jax.Array) -> State:
        data, disturbed = prepare(state, action)
        return finish(state, action, *physics(data), disturbed)

    return step


def _host(tree):
    return jax.tree.map(np.asarray, tree)
