"""The wire format of openpi's websocket policy protocol, and the observation-key table.

Frames are msgpack. NumPy values travel as maps, exactly as `openpi_client.msgpack_numpy` writes them
(the keys are msgpack *bin* strings):

    ndarray  -> {b"__ndarray__": True, b"data": raw bytes (C order), b"dtype": dtype.str, b"shape": [..]}
    np.generic -> {b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}

Object, void and complex dtypes are refused both ways. Decoding checks that the buffer holds exactly
shape x itemsize bytes, so a malformed frame raises `ProtocolError` (never reads out of bounds).

`ObservationMap` says where the agent finds its inputs in a request: the ego (base) image, the wrist
image, the proprio state and the instruction. A key is looked up as a flat key first (openpi's
LIBERO/DROID clients send flat keys such as "observation/image"), then as a "/"-separated path into
nested maps (ALOHA's "images/cam_high"). The state may be the concatenation of several keys.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import msgpack
import numpy as np


class ProtocolError(ValueError):
    """A request that cannot be decoded or does not hold a usable observation (the message says why)."""


_REFUSED_KINDS = ("O", "V", "c")


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in _REFUSED_KINDS:
        raise TypeError(f"cannot send arrays of dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot msgpack a {type(obj).__name__}")


def _field(obj: Mapping, name: str) -> Any:
    for key in (name.encode(), name):
        if key in obj:
            return obj[key]
    raise ProtocolError(f"numpy value without {name!r}")


def _dtype(obj: Mapping) -> np.dtype:
    text = _field(obj, "dtype")
    if isinstance(text, bytes):
        text = text.decode("ascii", "replace")
    try:
        dtype = np.dtype(str(text))
    except TypeError:
        raise ProtocolError(f"unknown dtype {text!r:.40}") from None
    if dtype.kind in _REFUSED_KINDS:
        raise ProtocolError(f"dtype {dtype} is not allowed")
    return dtype


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        dtype, data, shape = _dtype(obj), _field(obj, "data"), _field(obj, "shape")
        if not isinstance(data, bytes):
            raise ProtocolError(f"ndarray data must be bytes, got {type(data).__name__}")
        if not isinstance(shape, list | tuple) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
        ):
            raise ProtocolError(f"ndarray shape must be a list of non-negative ints, got {shape!r:.60}")
        want = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if want != len(data):
            raise ProtocolError(f"ndarray of shape {list(shape)} {dtype} needs {want} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        dtype = _dtype(obj)
        try:
            return dtype.type(_field(obj, "data"))
        except (TypeError, ValueError, OverflowError) as e:
            raise ProtocolError(f"bad numpy scalar: {e}") from None
    return obj


def pack(obj: Any) -> bytes:
    """msgpack bytes of `obj` with numpy values in openpi's encoding."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Inverse of `pack`; raises `ProtocolError` on malformed msgpack or numpy values."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"expected a binary frame, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except ProtocolError:
        raise
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as e:
        detail = f": {e}" if str(e) else ""
        raise ProtocolError(f"malformed msgpack frame ({type(e).__name__}{detail})") from None


# -- observation keys --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ObservationMap:
    """Where the agent's inputs sit in a request (see the module docstring for the key lookup).

    Attributes:
      base: the ego / base camera image (the frame sketches are drawn in), u8 [H, W, 3] or [3, H, W]
        (floats in [0, 1] are accepted too).
      wrist: the wrist camera image (same formats; any size).
      state: proprio key(s); several keys are concatenated in order.
      prompt: the language instruction; a new prompt starts a new episode.
      reset: optional flag key; a true value starts a new episode before this request is served.
    """

    base: str = "observation/image"
    wrist: str = "observation/wrist_image"
    state: tuple[str, ...] = ("observation/state",)
    prompt: str = "prompt"
    reset: str = "reset"

    def __post_init__(self):
        state = (self.state,) if isinstance(self.state, str) else tuple(self.state)
        object.__setattr__(self, "state", state)
        for name in ("base", "wrist", "prompt", "reset"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"observation key {name!r} must be a non-empty string")
        if not state or not all(isinstance(k, str) and k for k in state):
            raise ValueError(f"observation key 'state' must be one or more non-empty strings, got {state}")

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "state": list(self.state)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ObservationMap:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(
                f"unknown observation slots {sorted(unknown)}; known: base, wrist, state, prompt, reset"
            )
        return cls(**d)

    def override(self, assignments: Sequence[str]) -> ObservationMap:
        """Applies "slot=key" strings (state: "state=a,b" concatenates keys a and b)."""
        d = self.to_dict()
        for a in assignments:
            slot, sep, key = a.partition("=")
            if not sep or slot not in d:
                raise ValueError(
                    f"bad observation key assignment {a!r}: expected SLOT=KEY, SLOT in {list(d)}"
                )
            d[slot] = key.split(",") if slot == "state" else key
        return ObservationMap.from_dict(d)


# openpi's example clients: LIBERO (flat keys), ALOHA (nested images), DROID (flat keys, joint + gripper
# state), and our own names (what `mjx_envs` observations are called).
PRESETS: dict[str, ObservationMap] = {
    "libero": ObservationMap(),
    "aloha": ObservationMap(base="images/cam_high", wrist="images/cam_left_wrist", state=("state",)),
    "droid": ObservationMap(
        base="observation/exterior_image_1_left",
        wrist="observation/wrist_image_left",
        state=("observation/joint_position", "observation/gripper_position"),
    ),
    "sketcher": ObservationMap(base="base_rgb", wrist="wrist_rgb", state=("state",), prompt="prompt"),
}


def observation_map(spec: str | None) -> ObservationMap:
    """A preset name (`PRESETS`) or the path of a JSON file {"base": .., "wrist": .., "state": [..], ..}."""
    if spec is None:
        return PRESETS["libero"]
    if spec in PRESETS:
        return PRESETS[spec]
    if not os.path.isfile(spec):
        raise ValueError(f"observation map {spec!r} is neither a preset {sorted(PRESETS)} nor a JSON file")
    try:
        with open(spec) as f:
            return ObservationMap.from_dict(json.load(f))
    except (json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"{spec}: not a valid observation map: {e}") from None


def lookup(obs: Mapping[str, Any], key: str) -> Any:
    """obs[key] if present, else the value at the "/"-separated path; `KeyError` naming the key."""
    if key in obs:
        return obs[key]
    node: Any = obs
    for part in key.split("/"):
        if not isinstance(node, Mapping) or part not in node:
            raise KeyError(key)
        node = node[part]
    return node


def image(value: Any, key: str) -> np.ndarray:
    """An RGB image u8[H, W, 3] from u8/float [H, W, 3] or [3, H, W]; `ProtocolError` otherwise."""
    if not isinstance(value, np.ndarray):
        raise ProtocolError(f"{key!r} must be an image array, got {type(value).__name__}")
    x = value
    if x.ndim == 3 and x.shape[0] == 3 and x.shape[-1] != 3:
        x = np.transpose(x, (1, 2, 0))
    if x.ndim != 3 or x.shape[-1] != 3 or min(x.shape[:2]) < 1:
        raise ProtocolError(
            f"{key!r} must be an RGB image [H, W, 3] or [3, H, W], got shape {list(value.shape)}"
        )
    if x.dtype == np.uint8:
        return np.ascontiguousarray(x)
    if x.dtype.kind == "f":
        if not np.isfinite(x).all():
            raise ProtocolError(f"{key!r} holds non-finite values")
        return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    raise ProtocolError(f"{key!r} must be uint8 (or float in [0, 1]), got {x.dtype}")


def vector(value: Any, key: str) -> np.ndarray:
    """A finite f32 vector from a numeric array / scalar / list; `ProtocolError` otherwise."""
    try:
        x = np.asarray(value)
    except (ValueError, TypeError):
        raise ProtocolError(f"{key!r} is not numeric") from None
    if x.dtype.kind not in "biuf":
        raise ProtocolError(f"{key!r} must be numeric, got dtype {x.dtype}")
    x = x.astype(np.float32).reshape(-1) if x.ndim <= 1 else None
    if x is None:
        raise ProtocolError(f"{key!r} must be a vector, got shape {list(np.shape(value))}")
    if not np.isfinite(x).all():
        raise ProtocolError(f"{key!r} holds non-finite values")
    return x
