"""How precise must perception be? Behaviour cloning from privileged state, closed loop in MJX.

Why: every trained sketcher so far fails closed loop with action chunks 25-35 mm off the expert's
(issue 14). This script separates the imitation problem from the perception problem. It clones the
scripted expert with a small MLP that is *given* what a perfect Visual Sketch conveys in 3-D: where the
subtask's object is and where it must go (relative to the gripper), plus the pose the policy sees
(`PolicyIO`: x, y, z, yaw, fingers). It predicts the same delta action chunks as the sketcher, executes
`--execute` actions of each in closed loop on the held-out evaluation layouts (`evaluate.eval_keys`),
and repeats the evaluation with a per-episode offset of N(0, sigma^2) per axis added to the object and
goal positions it is given: a grounding error of sigma mm. The success-vs-sigma curve says how well the
vision pathway has to locate things before any policy trained this way can succeed. With `--features
sketch` it is given the sketch's grasp point and goal star in ego-image pixels instead (latched at the
subtask's start, as the agent keeps its sketch; `--integer` rounds them as the reasoning text writes
them), and sigma is in pixels: how well the reasoner has to place them. `--plane` gives those points in
table coordinates through the calibrated camera instead, and `--add` appends exact privileged parts to
them: which part of what the position clone knows the sketch clone lacks.

    python benchmarks/privileged_bc.py --task place_a2b_left --episodes 350 --action-noise 0.03 \
        --sigma 0,5,10,20,40 --out runs/privileged
    python benchmarks/privileged_bc.py --features sketch --integer --sigma 0,1,2,4 --out runs/priv_sketch
    python benchmarks/privileged_bc.py --features sketch --integer --add goal --sigma 0   # + the exact goal

Prints one JSON line per sigma (success, 95 % Wilson interval, grasp funnel, subtasks, placement) and
writes them to `OUT/privileged_bc.json`. No images are rendered, so it runs in minutes on the CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import linen as nn

import mjx_envs
from mjx_envs import camera as cam
from mjx_envs import expert, sketch_gt
from mjx_envs.evaluate import (
    FUNNEL,
    eval_keys,
    funnel_fn,
    placement_fn,
    placement_init,
    placement_summary,
    wilson_interval,
)
from mjx_envs.generate import NOISE_STREAM, _episode_keys
from mjx_envs.tasks.base import wrap_period

POSE_DIMS = 4  # x, y, z, yaw: the dims delta actions are taken from (PolicyIO.delta_action_dims)


def privileged(env, s) -> dict[str, jax.Array]:
    """What the simulator knows of one env that a perfect perception would: the current subtask's object
    `object` f32[3] and goal `goal` f32[3] relative to the gripper (m), and `yaw` f32[2] (the object's yaw
    relative to the gripper's, the goal's yaw change)."""
    d = s.data
    k = env.current_subtask(s.info)
    obj, goal, dyaw = env.task.goal(env, d, s.info["task"], k)
    ee, yaw = env.ee_pos(d), env.ee_yaw(d)
    oyaw = wrap_period(env.obj_yaw(d)[obj] - yaw, jnp.asarray(env.obj_symmetry)[obj])
    return {"object": env.obj_pos(d)[obj] - ee, "goal": goal - ee, "yaw": jnp.stack([oyaw, dyaw])}


def features(env, s, offset: jax.Array) -> jax.Array:
    """`--features state`, f32[F] for one env: pose + fingers, and the current subtask's object and goal
    relative to the gripper, each shifted by the perception error `offset` f32[2, 2] (m, x / y)."""
    shift = jnp.pad(offset, ((0, 0), (0, 1)))  # heights are known from the table
    q = privileged(env, s)
    pose = s.obs["state"][:6]  # x, y, z, yaw, finger_l, finger_r
    return jnp.concatenate([pose, q["object"] + shift[0], q["goal"] + shift[1], q["yaw"]]).astype(jnp.float32)


def latch_sketch(env, s, latch: jax.Array) -> jax.Array:
    """f32[7]: (subtask, grasp point u, v, goal star u, v in ego-image px, their heights in m) of the
    sketch drawn at the current subtask's start, as the agent keeps it until it reasons again."""
    gt = sketch_gt.gt_arrays(env, s)
    q = privileged(env, s)
    z = env.ee_pos(s.data)[2] + jnp.stack([q["object"][2], q["goal"][2]])
    new = jnp.concatenate([s.info["subtask"][None].astype(jnp.float32), gt["point"], gt["star"], z])
    return jnp.where(latch[0] == new[0], latch, new)


def sketch_features(
    env,
    s,
    latch: jax.Array,
    offset: jax.Array,
    integer: bool,
    subtask: bool = False,
    plane=None,
    add=(),
    relative: bool = False,
) -> jax.Array:
    """`--features sketch`, f32[F]: pose + fingers and the latched sketch's grasp point and goal star
    (px / image width), each shifted by `offset` f32[2, 2] px and, with `integer`, rounded to whole
    pixels as the reasoning text writes them. The policy must map pixels to the table itself; with
    `subtask` it is also told which subtask the sketch is for (the height a pixel lies at can depend on
    it: a stack's second goal is one block higher than its first). With `plane` (a height in m, or
    "true": each point's own height, as a depth camera would give it) the points are given in table
    coordinates instead: x / y where their rays through the calibrated ego camera meet that plane, so
    the policy no longer has to learn the camera's projection; with `relative` as well, relative to the
    gripper (a difference of two positions the MLP need not take itself), as 3-D offsets with "true".
    `add` names `privileged` parts appended exactly (e.g. `object`: where the held block sits in the
    fingers, which a wrist view shows and a sketch latched at the subtask's start does not)."""
    uv = latch[1:5].reshape(2, 2) + offset
    uv = jnp.round(uv) if integer else uv
    pose = s.obs["state"][:6]
    extra = latch[:1] if subtask else latch[:0]
    if plane is None:
        pts = uv.reshape(-1) / env.config.image_width
    else:
        z = latch[5:7, None] if plane == "true" else float(plane)
        p3 = cam.unproject_to_plane(uv, sketch_gt.ego_camera(env, s.data), z)  # [2, 3]
        if relative:  # the gripper's offset to each point; its height too where it is known
            p3 = p3 - env.ee_pos(s.data)
        pts = (p3 if relative and plane == "true" else p3[:, :2]).reshape(-1)
    q = privileged(env, s)
    return jnp.concatenate([pose, pts, extra, *(q[k] for k in add)]).astype(jnp.float32)


def make_features(env, mode: str, integer: bool, subtask=False, plane=None, add=(), relative=False):
    """(first latch f32[7] of a fresh state, f(s, latch, offset) -> (features, next latch)); one env."""
    none = jnp.full((7,), -1.0)
    if mode == "state":
        return none, lambda s, latch, off: (features(env, s, off), latch)

    def f(s, latch, off):
        latch = latch_sketch(env, s, latch)
        return sketch_features(env, s, latch, off, integer, subtask, plane, add, relative), latch

    return none, f


def collect(env, feat, num_episodes: int, action_noise: float, seed: int, chunk: int):
    """Expert rollouts (DART noise on the executed command, clean labels as `generate` records them):
    features f32[N, T, F], absolute actions f32[N, T, 5], pose f32[N, T, 4]. One jitted batched step
    driven from the host over `chunk` envs at a time, as `generate` does (XLA:CPU stalls on larger
    batches of MJX envs)."""
    latch0, features_fn = feat
    zero = jnp.zeros((2, 2))

    def reset(rng):
        s = env.reset(rng)
        return s, expert.init(env, s), latch0

    def step(s, es, latch):
        f, latch = features_fn(s, latch, zero)
        prev = es.cmd
        action, es = expert.act(env, s, es)
        nrng = jax.random.fold_in(s.info["rng"], NOISE_STREAM)
        nxt = env.step(s, expert.noisy(action, prev, nrng, s.info["step"], action_noise))
        return nxt, es, latch, (f, action, s.obs["state"][:POSE_DIMS])

    step, reset = jax.jit(jax.vmap(step)), jax.jit(jax.vmap(reset))
    parts = []
    for start in range(0, num_episodes, chunk):
        s, es, latch = reset(_episode_keys(seed, env.task.name, start, min(chunk, num_episodes - start)))
        out = []
        for _ in range(env.max_steps):
            s, es, latch, rec = step(s, es, latch)
            out.append(rec)
        parts.append([np.stack([np.asarray(r[i]) for r in out], axis=1) for i in range(3)])
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))


def chunk_targets(actions: np.ndarray, pose: np.ndarray, horizon: int) -> np.ndarray:
    """f32[N, T, H, 5]: the next `horizon` actions from each step (the last one repeated past the
    end), the pose dims relative to the pose at that step."""
    t = actions.shape[1]
    idx = np.minimum(np.arange(t)[:, None] + np.arange(horizon)[None], t - 1)  # [T, H]
    chunks = actions[:, idx]  # [N, T, H, A]
    chunks[..., :POSE_DIMS] -= pose[:, :, None, :]
    return chunks


class ChunkMLP(nn.Module):
    """features f32[B, F] (normalised) -> chunk f32[B, H, A] (normalised)."""

    horizon: int
    action_dim: int
    width: int = 512
    depth: int = 3

    @nn.compact
    def __call__(self, x):
        for _ in range(self.depth):
            x = nn.gelu(nn.Dense(self.width)(x))
        return nn.Dense(self.horizon * self.action_dim)(x).reshape(x.shape[0], self.horizon, self.action_dim)


def train(x: np.ndarray, y: np.ndarray, *, steps: int, batch: int, lr: float, seed: int):
    """MSE regression; returns (apply(features) -> chunk in env units, final loss)."""
    xm, xs = x.mean(0), x.std(0) + 1e-6
    ym, ys = y.mean(0), y.std(0) + 1e-6
    xn, yn = (x - xm) / xs, (y - ym) / ys
    model = ChunkMLP(horizon=y.shape[1], action_dim=y.shape[2])
    params = model.init(jax.random.PRNGKey(seed), xn[:1])
    tx = optax.adamw(optax.warmup_cosine_decay_schedule(0.0, lr, min(500, steps // 10), steps))
    opt = tx.init(params)

    @jax.jit
    def update(params, opt, xb, yb):
        loss, g = jax.value_and_grad(lambda p: jnp.mean((model.apply(p, xb) - yb) ** 2))(params)
        upd, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, upd), opt, loss

    rng = np.random.default_rng(seed)
    loss = float("nan")
    for _ in range(steps):
        i = rng.integers(0, len(xn), batch)
        params, opt, loss = update(params, opt, xn[i], yn[i])
    xm, xs, ym, ys = (jnp.asarray(v) for v in (xm, xs, ym, ys))
    return (lambda f: model.apply(params, (f - xm) / xs) * ys + ym), float(loss)


def evaluate(env, feat, policy, num_envs: int, seed: int, execute: int, sigma: float, chunk: int):
    """Closed loop on the held-out layouts with a per-episode perception offset of N(0, sigma^2) per
    axis (x, y in m, or u, v in px for sketch features), `chunk` envs at a time: (success bool[B],
    funnel bool[B, 4], subtasks done f64[B, S], `evaluate.placement_summary`, solved at some step bool[B])."""
    latch0, features_fn = feat
    keys = eval_keys(seed, num_envs)
    offsets = sigma * jax.random.normal(jax.random.PRNGKey(seed + 1), (num_envs, 2, 2))
    funnel, place = funnel_fn(env), placement_fn(env)
    reset = jax.jit(jax.vmap(lambda k: (env.reset(k), latch0)))
    env_step = jax.jit(jax.vmap(env.step))

    @jax.jit
    def act(s, latch, off):
        """(absolute actions f32[B, H, A] of the chunk the policy emits in state s, next latch)."""
        f, latch = jax.vmap(features_fn)(s, latch, off)
        return policy(f).at[..., :POSE_DIMS].add(s.obs["state"][:, None, :POSE_DIMS]), latch

    ok, seen_all, subs, placed, solved = [], [], [], [], []
    for lo in range(0, num_envs, chunk):
        sl = slice(lo, min(lo + chunk, num_envs))
        s, latch = reset(keys[sl])
        seen, pl = jnp.zeros((s.obs["state"].shape[0], len(FUNNEL)), bool), placement_init(len(keys[sl]))
        for t in range(env.max_steps):
            if t % execute == 0:
                actions, latch = act(s, latch, offsets[sl])
            s = env_step(s, actions[:, t % execute])
            seen, pl = funnel(seen, s), place(pl, s)
        ok.append(np.asarray(s.metrics["success"]) > 0)
        seen_all.append(np.asarray(seen))
        subs.append(np.asarray(s.info["subtask_done"], np.float64))
        solved.append(np.asarray(s.info["success_step"]) >= 0)
        placed.append([np.asarray(pl[k]) for k in ("done", "xy", "dz")])
    placement = placement_summary(*(np.concatenate(v) for v in zip(*placed)))
    return (
        np.concatenate(ok),
        np.concatenate(seen_all),
        np.concatenate(subs),
        placement,
        np.concatenate(solved),
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="place_a2b_left")
    p.add_argument("--episodes", type=int, default=350)
    p.add_argument("--action-noise", type=float, default=0.03)
    p.add_argument("--horizon", type=int, default=10, help="chunk length H (small: 10, mini: 4)")
    p.add_argument("--execute", type=int, default=None, help="actions executed per chunk (default H)")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--num-envs", type=int, default=128)
    p.add_argument("--seed", type=int, default=1000, help="evaluation seed (held-out layouts)")
    p.add_argument(
        "--features",
        choices=("state", "sketch"),
        default="state",
        help="state: object and goal relative to the gripper (m); sketch: the sketch's point and star (px)",
    )
    p.add_argument("--image-size", type=int, default=64, help="ego image the sketch is projected into")
    p.add_argument("--integer", action="store_true", help="sketch coordinates rounded to whole pixels")
    p.add_argument("--subtask", action="store_true", help="sketch features: add the subtask index")
    p.add_argument("--plane", default=None, help='sketch points as table x / y at this z (m) or "true"')
    p.add_argument("--relative", action="store_true", help="--plane points relative to the gripper")
    p.add_argument("--add", default="", help="sketch features: privileged parts to append (object,goal,yaw)")
    p.add_argument("--sigma", default="0,5,10,20,40", help="perception errors: mm (state) or px (sketch)")
    p.add_argument("--chunk", type=int, default=16, help="envs per compiled batch (CPU: keep <= 32)")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    add = tuple(v for v in a.add.split(",") if v)
    if unknown := set(add) - {"object", "goal", "yaw"}:
        p.error(f"--add takes object, goal, yaw; got {sorted(unknown)}")
    if a.plane is not None and a.plane != "true":
        try:
            a.plane = float(a.plane)
        except ValueError:
            p.error(f'--plane takes a height in m or "true", got {a.plane!r}')
    if a.relative and a.plane is None:
        p.error("--relative needs --plane (it makes the plane's points relative to the gripper)")
    env = mjx_envs.make(a.task, image_width=a.image_size, image_height=a.image_size)
    feat = make_features(env, a.features, a.integer, a.subtask, a.plane, add, a.relative)
    scale = 1e-3 if a.features == "state" else 1.0
    t0 = time.time()
    f, act, pose = collect(env, feat, a.episodes, a.action_noise, seed=0, chunk=a.chunk)
    y = chunk_targets(act, pose, a.horizon)
    x, y = f.reshape(-1, f.shape[-1]), y.reshape(-1, *y.shape[2:])
    t1 = time.time()
    policy, loss = train(x, y, steps=a.steps, batch=a.batch, lr=a.lr, seed=0)
    t2 = time.time()
    print(
        json.dumps(
            {"frames": len(x), "collect_s": round(t1 - t0, 1), "train_s": round(t2 - t1, 1), "loss": loss}
        )
    )
    rows = []
    for sigma in (float(v) for v in a.sigma.split(",")):
        t = time.time()
        ok, seen, subs, placement, solved = evaluate(
            env, feat, policy, a.num_envs, a.seed, a.execute or a.horizon, sigma * scale, a.chunk
        )
        lo, hi = wilson_interval(int(ok.sum()), len(ok))
        row = {
            "task": a.task,
            "features": a.features
            + (" (integer px)" if a.integer and a.features == "sketch" else "")
            + (" + subtask" if a.subtask and a.features == "sketch" else "")
            + (f" on table plane z={a.plane}" if a.plane is not None and a.features == "sketch" else "")
            + (" relative to the gripper" if a.relative and a.plane is not None else "")
            + (f" + {a.add}" if add and a.features == "sketch" else ""),
            "sigma": sigma,
            "unit": "mm" if a.features == "state" else "px",
            "success": int(ok.sum()),
            "n": len(ok),
            "ci95": [round(lo, 3), round(hi, 3)],
            "solved": int(solved.sum()),  # the check passed at some step (evaluate's solved_rate)
            "funnel": dict(zip(FUNNEL, seen.sum(0).tolist())),
            "subtask_completion": [round(v, 3) for v in subs.mean(0).tolist()],
            "placement": {k: v if v is None or k == "n" else round(v, 2) for k, v in placement.items()},
            "eval_s": round(time.time() - t, 1),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    if a.out:
        os.makedirs(a.out, exist_ok=True)
        with open(os.path.join(a.out, "privileged_bc.json"), "w") as fh:
            json.dump({"args": vars(a), "loss": loss, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
