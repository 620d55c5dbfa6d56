"""Batched closed-loop evaluation in MJX.

    python -m mjx_envs.evaluate --task stack_blocks --policy expert --num-envs 64 --seed 0 --out metrics.json

Runs N envs under jit + vmap (a Python loop over one jitted batched control step, with a progress
bar) and writes metrics.json: success_rate with its 95% Wilson interval, per-subtask completion rates,
physics failure rate, episode lengths (first success step) and throughput. Only `--policy expert` exists
so far (model checkpoints come with the agent); `--video` is not implemented yet.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import mjx_envs
from mjx_envs import expert


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def batched_expert_fns(env):
    """(reset f(rngs[B]) -> (State, ExpertState), step f(State, ExpertState) -> same), both jitted."""

    def reset_one(rng):
        s = env.reset(rng)
        return s, expert.init(env, s)

    def step_one(s, es):
        action, es = expert.act(env, s, es)
        return env.step(s, action), es

    return jax.jit(jax.vmap(reset_one)), jax.jit(jax.vmap(step_one))


def evaluate_expert(
    env, num_envs: int, seed: int, max_steps: int, progress: bool = True, chunk: int = 32
) -> dict:
    """Roll out the expert on `num_envs` seeds derived from `seed`; returns the metrics dict.

    Envs run in chunks of `chunk` through one compiled batched step (the last chunk is padded).
    On CPU, keep chunks small: with jax 0.10.2 we saw a batch of 64 envs hang in XLA's CPU runtime.
    """
    reset, step = batched_expert_fns(env)
    rngs = jax.random.split(jax.random.PRNGKey(seed), num_envs)
    chunk = max(1, min(chunk, num_envs))
    nchunks = -(-num_envs // chunk)
    rngs_pad = jnp.concatenate([rngs, jnp.repeat(rngs[-1:], nchunks * chunk - num_envs, axis=0)])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=nchunks * max_steps, desc=env.task.name, file=sys.stderr)
    finals, compile_s, run_s = [], 0.0, 0.0
    for c in range(nchunks):
        t0 = time.time()
        state, es = reset(rngs_pad[c * chunk : (c + 1) * chunk])
        state, es = step(state, es)  # compile (first chunk) + first step
        jax.block_until_ready(state)
        if c == 0:
            compile_s = time.time() - t0
        t1 = time.time()
        for _ in range(max_steps - 1):
            state, es = step(state, es)
            if bar is not None:
                bar.update(1)
        jax.block_until_ready(state)
        run_s += time.time() - t1
        finals.append(
            {
                "success": np.asarray(state.metrics["success"]) > 0,
                "failed": np.asarray(state.info["failed"]),
                "sub": np.asarray(state.info["subtask_done"], np.float64),
                "len": np.asarray(state.info["success_step"]),
            }
        )
    if bar is not None:
        bar.close()
    cat = {k: np.concatenate([f[k] for f in finals])[:num_envs] for k in finals[0]}
    success, failed, sub, lengths = cat["success"], cat["failed"], cat["sub"], cat["len"]
    n, k = num_envs, int(success.sum())
    lo, hi = wilson_interval(k, n)
    ok_len = lengths[success & (lengths > 0)]
    return {
        "task": env.task.name,
        "policy": "expert",
        "num_envs": n,
        "seed": seed,
        "max_steps": max_steps,
        "success_rate": k / n,
        "success_ci95": [lo, hi],
        "num_success": k,
        "failure_rate": float(failed.mean()),
        "subtask_completion": sub.mean(axis=0).tolist(),
        "episode_length_mean": float(ok_len.mean()) if ok_len.size else None,
        "episode_length_median": float(np.median(ok_len)) if ok_len.size else None,
        "episode_lengths": [int(x) if s else None for x, s in zip(lengths, success)],
        "control_hz": 1.0 / env.dt,
        "compile_s": compile_s,
        "run_s": run_s,
        "chunk": chunk,
        "physics_steps_per_s": nchunks * chunk * (max_steps - 1) * env.config.n_substeps / max(run_s, 1e-9),
        "backend": jax.default_backend(),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, help=f"one of {sorted(mjx_envs.TASKS)}")
    p.add_argument("--policy", default="expert", help="'expert' (checkpoint policies: not yet)")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=None, help="control steps (default: the task's)")
    p.add_argument("--out", default="metrics.json")
    p.add_argument("--chunk", type=int, default=32, help="envs per compiled batch (CPU: keep <= 32)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--video", default=None, help="not implemented yet")
    a = p.parse_args(argv)
    if a.policy != "expert":
        p.error("only --policy expert is implemented so far")
    if a.video:
        p.error("--video is not implemented yet")
    env = mjx_envs.make(a.task)
    steps = a.max_steps or env.task.max_steps
    metrics = evaluate_expert(env, a.num_envs, a.seed, steps, not a.no_progress, a.chunk)
    with open(a.out, "w") as f:
        json.dump(metrics, f, indent=2)
    lo, hi = metrics["success_ci95"]
    print(
        f"{a.task}: success {metrics['success_rate']:.3f} [{lo:.3f}, {hi:.3f}] over {a.num_envs} envs, "
        f"subtasks {np.round(metrics['subtask_completion'], 3).tolist()}, "
        f"{metrics['physics_steps_per_s']:.0f} physics steps/s -> {a.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
