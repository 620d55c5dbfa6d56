"""Robot-side script run in its own virtualenv with the real `openpi-client` 0.1.x (numpy < 2), exactly as a
robot process would use it. argv: HOST PORT API_KEY OBSERVATIONS.npz. Prints one JSON line of results;
the test asserts on it. Imports nothing from sketcher_jax."""

import json
import sys

import numpy as np
from openpi_client import action_chunk_broker, websocket_client_policy


def main():
    host, port, key, path = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
    data = np.load(path)
    ego, wrist, state = data["ego"], data["wrist"], data["state"]
    prompt = str(data["instruction"])
    out = {"numpy": np.__version__}

    def obs(t):
        return {
            "observation/image": ego[t],
            "observation/wrist_image": wrist[t],
            "observation/state": state[t],
            "prompt": prompt,
        }

    policy = websocket_client_policy.WebsocketClientPolicy(host, port, api_key=key)
    out["metadata"] = policy.get_server_metadata()
    out["steps"] = []
    for t in range(len(ego)):
        r = policy.infer(obs(t))
        a = r["actions"]
        out["steps"].append(
            {
                "shape": list(a.shape),
                "dtype": str(a.dtype),
                "finite": bool(np.isfinite(a).all()),
                "mode": r["mode"],
                "subtask": r["subtask"],
                "sketch": r["sketch"],
                "episode_step": r["episode_step"],
                "timing": sorted(r["server_timing"]),
            }
        )
    # An error reply is a RuntimeError on the client; the same connection keeps working.
    bad = obs(0)
    del bad["observation/wrist_image"]
    try:
        policy.infer(bad)
        out["error"] = None
    except RuntimeError as e:
        out["error"] = str(e)
    out["after_error"] = list(policy.infer(obs(0))["actions"].shape)
    # openpi's runtime executes chunks one action at a time through ActionChunkBroker.
    horizon = out["metadata"]["chunk_length"]
    broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=horizon)
    out["broker"] = [list(broker.infer(obs(0))["actions"].shape) for _ in range(horizon + 1)]
    # Without the key, or with a wrong one, the handshake is refused.
    for name, k in (("refused_without_key", None), ("refused_wrong_key", key + "x")):
        try:
            websocket_client_policy.WebsocketClientPolicy(host, port, api_key=k)
            out[name] = None
        except Exception as e:  # websockets' InvalidStatus (HTTP 401)
            out[name] = f"{type(e).__name__}: {e}"
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    main()
