"""The See-Think-Sketch-Act agent: a batched policy over an exported model, the reasoning/acting
loop with sketch fallback, and human-in-the-loop correction."""

from sketcher_jax.agent.hitl import OracleCorrector
from sketcher_jax.agent.loop import ABLATIONS, COUNTERS, TIMERS, AgentConfig, EnvMemory, SketchAgent
from sketcher_jax.agent.policy import Policy, PolicyError

__all__ = [
    "ABLATIONS",
    "COUNTERS",
    "TIMERS",
    "AgentConfig",
    "EnvMemory",
    "OracleCorrector",
    "Policy",
    "PolicyError",
    "SketchAgent",
]
