"""The See-Think-Sketch-Act agent: a batched policy over an exported model, the reasoning/acting
loop with sketch fallback, human-in-the-loop correction, and open-loop diagnostics."""

from sketcher_jax.agent.diagnostics import (
    agreement_report,
    format_grounding,
    format_report,
    grounding_report,
    open_loop_report,
)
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
    "agreement_report",
    "format_grounding",
    "format_report",
    "grounding_report",
    "open_loop_report",
]
