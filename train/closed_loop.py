"""In-training closed-loop evaluation: the live parameters drive `eval_num_envs` MJX envs per task
through the same agent and metrics as `python -m mjx_envs.evaluate --policy DIR`.

One `Policy` is built once and its `params` swapped at every evaluation, so the agent's jitted
calls compile once per run (the envs' too: `mjx_envs.evaluate` caches them per env object).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import ml_collections
import numpy as np

from sketcher_jax.agent import Policy
from sketcher_jax.data import Ablation, EpisodeReader, PolicyIO, policy_norm_stats
from sketcher_jax.models import SketcherModel
from sketcher_jax.text import Tokenizer

log = logging.getLogger("train.eval")


class ClosedLoopEval:
    """`evaluator(params) -> scalars`; built once per run (see the module docstring)."""

    def __init__(
        self, cfg: ml_collections.ConfigDict, model: SketcherModel, tokenizer: Tokenizer, data: Path
    ):
        import mjx_envs

        io = PolicyIO.from_config(cfg.data)
        reader = EpisodeReader(data)
        stats = None
        if not io.identity or reader.norm_stats() is not None:
            stats = policy_norm_stats(reader, io, model.config.action_horizon)
        self.policy = Policy(
            model,
            None,
            tokenizer,
            max_len=cfg.data.max_len,
            norm_stats=stats,
            io=io,
            ablation=Ablation.from_config(cfg.data),
        )
        S = self.policy.image_size
        tasks = tuple(cfg.eval_tasks) or tuple(cfg.data.tasks)
        self.envs = {t: mjx_envs.make(t, image_width=S, image_height=S) for t in tasks}
        self.num_envs, self.max_steps, self.seed = cfg.eval_num_envs, cfg.eval_max_steps, cfg.seed

    def __call__(self, params) -> dict[str, float]:
        """Scalars per task (`eval/<task>/...`) and their mean over tasks (`eval/...`)."""
        from mjx_envs.evaluate import evaluate_agent

        self.policy.params = params
        out, t0 = {}, time.perf_counter()
        for task, env in self.envs.items():
            m = evaluate_agent(
                env,
                self.policy,
                self.num_envs,
                self.seed,
                self.max_steps or env.max_steps,
                chunk=min(self.num_envs, 32),
                progress=False,
            )
            n = m["num_envs"]
            row = {
                "success_rate": m["success_rate"],
                "subtask_completion": m["subtask_completion_mean"],
                "reasoning_calls_per_episode": m["reasoning_calls_per_episode"],
                "parse_failures_per_episode": m["parse_failures"] / n,
                "fallbacks_per_episode": m["fallbacks"] / n,
            }
            out.update({f"eval/{task}/{k}": v for k, v in row.items()})
            log.info(
                "eval %s: success %.3f, subtasks %.3f", task, row["success_rate"], row["subtask_completion"]
            )
        self.policy.params = None  # the policy's unrolled copy of the layers is not kept between evaluations
        for k in ("success_rate", "subtask_completion"):
            out[f"eval/{k}"] = float(np.mean([out[f"eval/{t}/{k}"] for t in self.envs]))
        out["eval/seconds"] = time.perf_counter() - t0
        return out
