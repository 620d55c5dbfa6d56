"""The policy server in process (one compiled tiny policy for the module): wire format, observation
keys, and robustness: every bad request gets an error reply naming the problem and the server (and the
connection) keep serving. The real openpi client is exercised in test_openpi_client.py."""

import json
import re
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from sketcher_jax.serve import (
    PRESETS,
    ObservationMap,
    PolicyServer,
    ProtocolError,
    ServerConfig,
    observation_map,
    pack,
    unpack,
)
from sketcher_jax.serve.protocol import image, lookup
from tests.serve._client import MAX_BATCH, S, client, obs, request

LIMIT = 1 << 20


@pytest.fixture(scope="module")
def server(policy):
    cfg = ServerConfig(
        port=0, action_dim=5, max_frame_bytes=LIMIT, hard_frame_bytes=4 * LIMIT, max_batch=MAX_BATCH
    )
    srv = PolicyServer(policy, cfg).start()
    yield srv
    srv.stop()


# -- wire format and keys (no server) -----------------------------------------------------------------


def test_numpy_round_trip_in_openpi_encoding():
    arrays = {
        "u8": np.arange(24, dtype=np.uint8).reshape(2, 3, 4),
        "f32": np.linspace(0, 1, 6, dtype=np.float32).reshape(3, 2),
        "f64be": np.arange(3, dtype=">f8"),
        "empty": np.zeros((0, 5), np.int16),
        "scalar": np.float32(2.5),
        "nested": {"list": [np.int64(7), "text", None, 1.5]},
    }
    back = unpack(pack(arrays))
    for k in ("u8", "f32", "f64be", "empty"):
        np.testing.assert_array_equal(back[k], arrays[k])
        assert back[k].dtype == arrays[k].dtype and back[k].shape == arrays[k].shape
    assert back["scalar"] == np.float32(2.5) and back["scalar"].dtype == np.float32
    assert back["nested"]["list"] == [7, "text", None, 1.5]
    # The map openpi_client.msgpack_numpy writes: bin keys, dtype.str, shape as an array.
    raw = msgpack.unpackb(pack(arrays["u8"]), raw=False)
    assert raw == {
        b"__ndarray__": True,
        b"data": arrays["u8"].tobytes(),
        b"dtype": "|u1",
        b"shape": [2, 3, 4],
    }
    hand = msgpack.packb({b"__ndarray__": True, b"data": b"\x00\x00\x80?", b"dtype": "<f4", b"shape": (1,)})
    assert unpack(hand).tolist() == [1.0]
    with pytest.raises(TypeError, match="dtype object"):
        pack(np.array([None], dtype=object))


@pytest.mark.parametrize(
    "frame, match",
    [
        (b"\xc1\x00", "malformed msgpack"),
        (b"\x92\x01", "malformed msgpack"),  # truncated array
        (
            msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "|O", b"shape": [1]}),
            "not allowed",
        ),
        (
            msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 7, b"dtype": "<f4", b"shape": [2]}),
            "needs 8 bytes",
        ),
        (
            msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}),
            "non-negative",
        ),
        (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "nonsense", b"shape": [0]}), "dtype"),
        (msgpack.packb({b"__ndarray__": True, b"dtype": "<f4", b"shape": [0]}), "without 'data'"),
    ],
)
def test_malformed_frames_raise_protocol_errors(frame, match):
    with pytest.raises(ProtocolError, match=match):
        unpack(frame)


def test_observation_maps():
    assert observation_map(None) == PRESETS["libero"] == ObservationMap()
    m = observation_map("aloha").override(["state=qpos,gripper", "prompt=task"])
    assert m.base == "images/cam_high" and m.state == ("qpos", "gripper") and m.prompt == "task"
    nested = {"images": {"cam_high": 1}, "flat/key": 2}
    assert lookup(nested, "images/cam_high") == 1 and lookup(nested, "flat/key") == 2
    with pytest.raises(KeyError):
        lookup(nested, "images/cam_low")
    chw = np.zeros((3, 8, 10), np.uint8)
    assert image(chw, "x").shape == (8, 10, 3)
    assert image(np.ones((4, 4, 3), np.float32), "x").max() == 255
    with pytest.raises(ProtocolError, match=r"'cam' must be an RGB image .* got shape \[4, 4\]"):
        image(np.zeros((4, 4), np.uint8), "cam")
    with pytest.raises(ValueError, match="bad observation key assignment"):
        m.override(["camera=x"])
    with pytest.raises(ValueError, match="neither a preset"):
        observation_map("no_such_preset")
    with pytest.raises(ValueError, match="unknown observation slots"):
        ObservationMap.from_dict({"cams": "x"})


# -- the running server --------------------------------------------------------------------------------


def test_metadata_and_one_episode(server):
    with client(server) as (ws, meta):
        assert meta["action_dim"] == 5 and meta["chunk_length"] == server.policy.horizon
        assert meta["observation_keys"] == ObservationMap().to_dict() and meta["state_dim"] is None
        outs = [request(ws, obs(t)) for t in range(2)]
        for t, out in enumerate(outs):
            assert out["actions"].shape == (4, 5) and out["actions"].dtype == np.float32
            assert out["mode"] in ("action", "reasoning") and out["episode_step"] == t
            assert set(out["counts"]) >= {"reasoning_calls", "fallbacks"}
            assert out["server_timing"]["infer_ms"] > 0
        assert "prev_total_ms" in outs[1]["server_timing"]
        # A new prompt or the reset key starts a new episode.
        assert request(ws, obs(prompt="put the cup on the plate"))["episode_step"] == 0
        assert request(ws, obs(reset=True, prompt="put the cup on the plate"))["episode_step"] == 0
        # Floats in [0, 1] and CHW images are accepted.
        chw = np.transpose(obs()["observation/image"], (2, 0, 1)).astype(np.float32) / 255
        assert request(ws, obs(**{"observation/image": chw}))["actions"].shape == (4, 5)


@pytest.mark.parametrize(
    "frame, match",
    [
        (b"\xc1not msgpack", "malformed msgpack"),
        ("a text frame", "expected a binary msgpack frame"),
        ([1, 2, 3], "must be a map of observation keys, got list"),
        (obs(**{"observation/image": None}), "missing observation key 'observation/image'"),
        (obs(prompt=None), "missing observation key 'prompt'"),
        (obs(prompt=3), "'prompt' must be a non-empty string"),
        (obs(**{"observation/image": np.zeros((S, S, 4), np.uint8)}), r"'observation/image' must be an RGB"),
        (obs(**{"observation/wrist_image": np.zeros((S, S, 3), np.int32)}), "must be uint8"),
        (obs(**{"observation/wrist_image": "pixels"}), "must be an image array, got str"),
        (
            obs(**{"observation/state": np.zeros(40, np.float32)}),
            "state has 40 dims, more than the model's 16",
        ),
        (obs(**{"observation/state": np.zeros((2, 3), np.float32)}), "must be a vector"),
        (obs(**{"observation/state": np.array([np.nan], np.float32)}), "non-finite"),
        (obs(**{"observation/state": "zeros"}), "must be numeric"),
        (pack(obs(**{"observation/state": np.zeros(100_000, np.float32)}))[:-7], "malformed msgpack"),
        (b"\x00" * (LIMIT + 1), f"exceeds the limit of {LIMIT}"),
    ],
    ids=lambda x: None if isinstance(x, str) and len(x) < 30 else "",
)
def test_bad_requests_get_an_error_reply_and_the_connection_keeps_serving(server, frame, match):
    with client(server) as (ws, _):
        reply = request(ws, frame)
        assert isinstance(reply, str) and reply.startswith("error: ")
        assert re.search(match, reply), reply
        assert request(ws, obs())["actions"].shape == (4, 5)


def test_image_size_change_within_an_episode(server):
    with client(server) as (ws, _):
        request(ws, obs())
        big = np.zeros((S, 2 * S, 3), np.uint8)
        reply = request(ws, obs(**{"observation/image": big}))
        assert isinstance(reply, str) and "started with 64x64" in reply
        assert request(ws, obs(reset=True, **{"observation/image": big}))["episode_step"] == 0


def test_frames_over_the_hard_limit_close_only_that_connection(server):
    with client(server) as (ws, _):
        ws.send(b"\x00" * (4 * LIMIT + 1))
        with pytest.raises(ConnectionClosed) as e:
            ws.recv(timeout=30)
        assert e.value.rcvd is not None and e.value.rcvd.code == 1009  # message too big
    with client(server) as (ws, _):
        assert request(ws, obs())["actions"].shape == (4, 5)


def test_health_and_http_endpoints(server):
    base = f"http://127.0.0.1:{server.port}"
    with urllib.request.urlopen(base + "/healthz", timeout=10) as r:
        health = json.loads(r.read())
    assert r.status == 200 and health["status"] == "ok" and health["requests"] >= 1 and health["errors"] >= 1
    for path, code in (("/nowhere", 404), ("/", 426), ("/editor", 404)):
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base + path, timeout=10)
        assert e.value.code == code


def test_api_key(policy):
    srv = PolicyServer(policy, ServerConfig(port=0, action_dim=5, api_key="s3cret", warmup=False)).start()
    try:
        url = f"ws://127.0.0.1:{srv.port}"
        for headers in (None, {"Authorization": "Api-Key wrong"}, {"Authorization": "Bearer s3cret"}):
            with pytest.raises(InvalidStatus) as e:
                connect(url, additional_headers=headers)
            assert e.value.response.status_code == 401
        with connect(url, additional_headers={"Authorization": "Api-Key s3cret"}) as ws:
            assert unpack(ws.recv())["server"] == "sketcher-jax"
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=10) as r:
            assert r.status == 200  # health stays open
    finally:
        srv.stop()
    with pytest.raises(ValueError, match="api_key must not be empty"):
        ServerConfig(api_key=" ")


def test_editor_routes(policy):
    from sketcher_jax.editor import EditorApp, LiveEditor

    app = EditorApp(live=LiveEditor(approve_after=None))
    cfg = ServerConfig(port=0, action_dim=5, api_key="k", warmup=False)
    srv = PolicyServer(policy, cfg, editor=app).start()
    try:
        base = f"http://127.0.0.1:{srv.port}/editor"
        with urllib.request.urlopen(base + "?api_key=k", timeout=10) as r:
            assert (
                r.status == 200
                and r.headers["Content-Type"].startswith("text/html")
                and b"<canvas" in r.read()
            )
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base, timeout=10)
        assert e.value.code == 401
        with connect(f"ws://127.0.0.1:{srv.port}/editor/ws?api_key=k") as ws:
            ws.send(json.dumps({"op": "hello"}))
            assert json.loads(ws.recv(timeout=10))["modes"] == ["live"]
        assert srv.metadata["editor"] is True
    finally:
        srv.stop()
