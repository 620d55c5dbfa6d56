"""What the in-process server tests share: LIBERO-style observations and a websocket client."""

import contextlib

import numpy as np
from websockets.sync.client import connect

from sketcher_jax.serve import pack, unpack

S = 64
MAX_BATCH = 4  # of every in-process server: padded sizes 1, 2, 4, each compiled once per session


def obs(seed=0, **changes):
    """One request (64 px random images, 13-dim zero state); a change of None drops that key."""
    rng = np.random.default_rng(seed)
    o = {
        "observation/image": rng.integers(0, 255, (S, S, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 255, (S, S, 3), dtype=np.uint8),
        "observation/state": np.zeros(13, np.float32),
        "prompt": "stack the red block on the blue block",
    }
    o.update(changes)
    return {k: v for k, v in o.items() if v is not None}


@contextlib.contextmanager
def client(server):
    """A connection to `server`, with the metadata it sent on connect."""
    with connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None) as ws:
        yield ws, unpack(ws.recv())


def request(ws, frame):
    """Sends one frame (a map is packed) and returns the reply: a map, or the error text."""
    ws.send(frame if isinstance(frame, bytes | str) else pack(frame))
    reply = ws.recv(timeout=120)
    return reply if isinstance(reply, str) else unpack(reply)
