"""Throughput of MJX physics and of the JAX ray-cast renderer vs number of parallel envs.

    python -m mjx_envs.bench [--envs 64,256,1024] [--steps 100] [--scene PATH.xml | --task NAME]

Prints one table row per env count: physics steps/s (vmapped `mjx.step`, `--steps` steps in one `lax.scan`)
and rendered frames/s, a frame being every camera (default ego + wrist) at --width x --height. Without
--scene/--task it uses `FALLBACK_SCENE_XML` below (tabletop, free objects, movable wrist camera), which the
tests also use. To switch to the real task scene, pass --task (it calls `mjx_envs.make(NAME)`).
`--profile DIR` traces the physics and the rendering at the first env count and prints where their time
goes (`sketcher_jax.profiling`).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_envs._mjx import mjx
from mjx_envs.render import Renderer
from sketcher_jax.profiling import format_summary, trace_calls

# Tabletop test scene: floor + table (box) + free box / sphere / capsule and a fixed ellipsoid, all coloured
# by materials; "ego" is fixed, "wrist" rides a 3-slide "hand" body (position actuators) looking down.
FALLBACK_SCENE_XML = """
<mujoco model="render_fallback">
  <option timestep="0.005"/>
  <visual><headlight ambient="0.15 0.15 0.15" diffuse="0.3 0.3 0.3"/></visual>
  <asset>
    <material name="floor" rgba="0.35 0.37 0.40 1"/>
    <material name="table" rgba="0.72 0.55 0.36 1"/>
    <material name="red" rgba="0.85 0.15 0.12 1"/>
    <material name="green" rgba="0.15 0.70 0.25 1"/>
    <material name="blue" rgba="0.15 0.30 0.85 1"/>
    <material name="yellow" rgba="0.90 0.80 0.15 1"/>
    <material name="metal" rgba="0.60 0.62 0.66 1"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0.5 -0.5 2" dir="-0.3 0.3 -1" directional="true" diffuse="0.75 0.75 0.75"
           castshadow="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="floor"/>
    <geom name="table" type="box" pos="0 0 0.2" size="0.45 0.35 0.2" material="table"/>
    <camera name="ego" pos="0 -0.95 0.95" xyaxes="1 0 0 0 0.6 1" fovy="50"/>
    <body name="red_box" pos="-0.15 0.05 0.45">
      <freejoint/><geom name="red_box" type="box" size="0.05 0.04 0.05" material="red" euler="0 0 25"/>
    </body>
    <body name="green_ball" pos="0.12 0.1 0.44">
      <freejoint/><geom name="green_ball" type="sphere" size="0.04" material="green"/>
    </body>
    <body name="blue_capsule" pos="0.05 -0.12 0.43">
      <freejoint/>
      <geom name="blue_capsule" type="capsule" size="0.025 0.08" material="blue" euler="0 90 30"/>
    </body>
    <geom name="yellow_ellipsoid" type="ellipsoid" pos="0.28 -0.08 0.43" size="0.06 0.04 0.03"
          material="yellow" contype="0" conaffinity="0"/>
    <body name="hand" pos="0 0 0.8">
      <joint name="hx" type="slide" axis="1 0 0" range="-0.3 0.3" damping="20"/>
      <joint name="hy" type="slide" axis="0 1 0" range="-0.3 0.3" damping="20"/>
      <joint name="hz" type="slide" axis="0 0 1" range="-0.25 0.1" damping="20"/>
      <geom name="palm" type="box" size="0.05 0.02 0.015" pos="0 0 0.03" material="metal"
            contype="0" conaffinity="0" mass="0.5"/>
      <geom name="finger_l" type="capsule" size="0.008 0.03" pos="-0.04 0 -0.02" material="metal"
            contype="0" conaffinity="0"/>
      <geom name="finger_r" type="capsule" size="0.008 0.03" pos="0.04 0 -0.02" material="metal"
            contype="0" conaffinity="0"/>
      <camera name="wrist" pos="0 -0.03 0" xyaxes="1 0 0 0 1 0" fovy="70"/>
    </body>
  </worldbody>
  <actuator>
    <position joint="hx" kp="200" ctrlrange="-0.3 0.3"/>
    <position joint="hy" kp="200" ctrlrange="-0.3 0.3"/>
    <position joint="hz" kp="200" ctrlrange="-0.25 0.1"/>
  </actuator>
</mujoco>
"""


def fallback_model() -> mujoco.MjModel:
    """The built-in tabletop test scene."""
    return mujoco.MjModel.from_xml_string(FALLBACK_SCENE_XML)


def load_scene(scene: str | None = None, task: str | None = None) -> mujoco.MjModel:
    """MjModel from a task name (`mjx_envs.make(NAME).mj_model`), an MJCF path, or the fallback scene."""
    if task is not None:
        import mjx_envs

        make = getattr(mjx_envs, "make", None)
        if make is None:
            raise SystemExit("mjx_envs.make does not exist yet; use --scene PATH or the fallback")
        return make(task).mj_model
    if scene is not None:
        return mujoco.MjModel.from_xml_path(scene)
    return fallback_model()


def _time(fn, *args, reps: int = 3) -> float:
    """Best wall time in seconds of fn(*args) over reps calls, after one compile/warm-up call."""
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def batched_data(mj_model: mujoco.MjModel, n: int, seed: int = 0, scale: float = 0.02, host_max: int = 256):
    """n stacked mjx.Data with randomised qpos (so every env renders a different view), kinematics done.

    Up to `host_max` envs, forward kinematics runs in C MuJoCo on the host (no JAX compile) and the n datas
    are stacked; beyond, one jitted `vmap(mjx.forward)` does it on the device (per-env host puts cost about
    14 ms each, minutes at 16k envs).
    """
    rng = np.random.default_rng(seed)
    qpos = mj_model.qpos0 + scale * rng.normal(size=(n, mj_model.nq))
    if n > host_max:
        mx, d0 = mjx.put_model(mj_model), mjx.put_data(mj_model, mujoco.MjData(mj_model))
        forward = jax.jit(jax.vmap(lambda q: mjx.forward(mx, d0.replace(qpos=q))))
        return forward(jnp.asarray(qpos, d0.qpos.dtype))
    datas = []
    for q in qpos:
        d = mujoco.MjData(mj_model)
        d.qpos[:] = q
        mujoco.mj_forward(mj_model, d)
        datas.append(mjx.put_data(mj_model, d))
    return jax.tree.map(lambda *x: jnp.stack(x), *datas)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default="64,256,1024", help="comma-separated env counts")
    p.add_argument("--steps", type=int, default=100, help="physics steps per timed call")
    p.add_argument("--scene", default=None, help="MJCF path (default: built-in fallback scene)")
    p.add_argument("--task", default=None, help="task name for mjx_envs.make (overrides --scene)")
    p.add_argument("--cameras", default="ego,wrist")
    p.add_argument("--width", type=int, default=224)
    p.add_argument("--height", type=int, default=224)
    p.add_argument("--no-shadows", action="store_true")
    p.add_argument("--chunk", type=int, default=0, help="render envs in chunks of this size (0: all)")
    p.add_argument("--skip-physics", action="store_true")
    p.add_argument("--profile", default=None, help="trace the first env count's calls here, print summaries")
    a = p.parse_args(argv)

    m = load_scene(a.scene, a.task)
    mx = mjx.put_model(m)
    cams = tuple(a.cameras.split(","))
    r = Renderer(m, cameras=cams, width=a.width, height=a.height, shadows=not a.no_shadows)
    scene = a.task or a.scene or "fallback"
    print(f"device: {jax.devices()[0].device_kind} x{jax.device_count()}  scene: {scene}")
    print(f"ngeom={m.ngeom} rendered geoms={sum(len(v) for v in r.groups.values())} cameras={cams} "
          f"{a.width}x{a.height} shadows={r.shadows}")  # fmt: skip
    print(f"{'envs':>6} {'physics steps/s':>16} {'frames/s':>10} {'images/s':>10} {'ms/frame':>9}")

    def rollout(d):
        def body(d, _):
            return jax.vmap(mjx.step, in_axes=(None, 0))(mx, d), None

        return jax.lax.scan(body, d, None, length=a.steps)[0]

    rollout = jax.jit(rollout)
    if a.chunk:
        render = jax.jit(lambda d: jax.lax.map(r.render, d, batch_size=a.chunk))
    else:
        render = jax.jit(jax.vmap(r.render))
    counts = [int(x) for x in a.envs.split(",")]
    first = counts[0]
    for n in counts:
        d = batched_data(m, n)
        d = d.replace(ctrl=jnp.asarray(np.random.default_rng(0).uniform(-0.2, 0.1, (n, m.nu)), jnp.float32))
        sps = fps = float("nan")
        try:  # one size running out of memory must not hide the others
            if not a.skip_physics:
                sps = n * a.steps / _time(rollout, d, reps=2)
            fps = n / _time(render, d)
        except Exception as e:
            print(f"{n:>6} failed after physics {sps:.0f} steps/s: {type(e).__name__}: {str(e)[:120]}")
            continue
        print(f"{n:>6} {sps:>16.0f} {fps:>10.1f} {fps * len(cams):>10.1f} {1e3 / fps:>9.2f}", flush=True)
        if a.profile and n == first:  # where the time goes, at the first env count only
            calls = (("render", render),) if a.skip_physics else (("physics", rollout), ("render", render))
            for name, fn in calls:
                title = f"{name}, {n} envs" + (f", {a.steps} steps" if name == "physics" else "")
                print(format_summary(trace_calls(fn, (d,), 2, f"{a.profile}/{name}{n}"), title))


if __name__ == "__main__":
    main()
