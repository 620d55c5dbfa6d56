"""Serving: an openpi-compatible websocket policy server (`python -m sketcher_jax.serve`)."""

from sketcher_jax.serve.protocol import PRESETS, ObservationMap, ProtocolError, observation_map, pack, unpack
from sketcher_jax.serve.server import PolicyServer, ServerConfig, Session

__all__ = [
    "PRESETS",
    "ObservationMap",
    "PolicyServer",
    "ProtocolError",
    "ServerConfig",
    "Session",
    "observation_map",
    "pack",
    "unpack",
]
