"""An openpi-compatible websocket policy server around `SketchAgent`.

Protocol (what `openpi_client.WebsocketClientPolicy` expects):
  * on connect the server sends one binary msgpack frame: the metadata map (`PolicyServer.metadata`);
  * each binary frame from the client is one observation map; the server answers with one binary frame
    holding the action chunk and our extras:
        actions   f32[n, action_dim]  the whole chunk (n = AgentConfig.replan_every or the horizon)
        mode      "reasoning" when this request reasoned (and then acted), else "action"
        subtask   the current subtask (None before the first reasoning)
        sketch    the current Visual Sketch as canonical JSON (None before the first reasoning)
        reasoning the last accepted reasoning text ("" before the first)
        history   finished subtasks, oldest first
        episode_step  requests served in this episode (0-based)
        counts    what this request's decision did: reasoning_calls, parse_failures, retries, fallbacks,
                  forced_actions, hitl_corrections
        server_timing {"infer_ms" (the model call this request was served in), "queue_ms" (from the
                  parsed request to the start of that call, the batch wait included), "batch_size"
                  (requests served by that call), "prev_total_ms" (the previous request, send included)}
  * a request that cannot be served gets a *text* frame "error: ..." naming the problem; the connection
    and the server stay up (openpi_client raises RuntimeError with that text).

Sessions: each connection is one environment with its own agent memory (subtask, sketch, history),
counters and sampling key. A new episode starts on connect, when the prompt changes, when the request's
reset key is true, and after a failed model call.

Batching: parsed requests of all connections go into one queue. One inference thread takes the first,
waits up to `batch_wait_ms` (counted from when that request was queued, and no longer once every
connection has a request in the batch) for up to `max_batch - 1` more, and serves them with one
batched `SketchAgent.act_chunk` over those sessions' memories. A batch holds one request per session,
all with base images, wrist images and states of one shape (others wait for a later batch). Model calls
are padded with dummy rows up to a power of two (or `max_batch`): `warmup` compiles each of these sizes.
A failed call fails every request in its batch (each session starts a new episode); a bad request fails
alone (a malformed one before it is queued, an image-size change within an episode when its batch is
served).

Reproducibility: session k's episode e samples from key fold_in(fold_in(key(seed), k), e), and its key
stream advances only on the model calls that sample for it, so a session draws the same keys whether its
requests are served alone or batched with others. A request alone in its call (always, with
`max_batch=1`) gets bitwise the reply of the one-at-a-time server; in a batch, the same row computed
among others (at another padded size) may differ in the last float bits, so actions agree to float
tolerance and a decoded token can only change at a near-tie of its logits. Session ids count
connections, so a rerun must connect in the same order.

HTTP: GET /healthz answers 200 with a JSON status; with an editor, /editor serves the sketch editor page
(`sketcher_jax.editor`) and /editor/ws its websocket. With an API key, policy connections need the header
`Authorization: Api-Key <key>` and editor requests `?api_key=<key>`; others get 401. /healthz stays open.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import hmac
import http
import itertools
import json
import logging
import math
import queue
import threading
import time
import traceback
from collections.abc import Sequence
from typing import Any
from urllib.parse import parse_qs, urlsplit

import jax
import jax.numpy as jnp
import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from sketcher_jax.agent import COUNTERS, AgentConfig, EnvMemory, Policy, SketchAgent
from sketcher_jax.serve.background import BackgroundServer, http_response
from sketcher_jax.serve.protocol import (
    ObservationMap,
    ProtocolError,
    image,
    lookup,
    pack,
    unpack,
    vector,
)

log = logging.getLogger(__name__)

MAX_IMAGE_SIDE = 4096
# Agent counters reported per request (what this request's decision did).
REQUEST_COUNTERS = (
    "reasoning_calls",
    "parse_failures",
    "retries",
    "fallbacks",
    "forced_actions",
    "hitl_corrections",
)


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    """Server knobs.

    Attributes:
      host, port: where to listen (port 0 picks a free one; `PolicyServer.port` tells which).
      api_key: when set, connections must authenticate (module docstring).
      obs_map: where the inputs sit in a request (`protocol.ObservationMap`; LIBERO-style keys).
      max_frame_bytes: larger request frames get an error reply (the connection stays up).
      hard_frame_bytes: larger frames make the websocket library close the connection (code 1009).
      default_prompt: instruction used when a request has no prompt (None: the prompt is required).
      action_dim: env action dims returned (None: the norm stats' action dims, else the model's).
      agent: the agent's inference knobs.
      seed: sampling seed; session k's episode e uses fold_in(fold_in(key(seed), k), e).
      warmup: compile the model calls (every padded batch size) before listening.
      max_batch: most requests (of different connections) served by one model call; 1: one at a time.
      batch_wait_ms: how long a queued request waits for others to join its batch.
    """

    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = None
    obs_map: ObservationMap = ObservationMap()
    max_frame_bytes: int = 16 * 2**20
    hard_frame_bytes: int = 64 * 2**20
    default_prompt: str | None = None
    action_dim: int | None = None
    agent: AgentConfig = AgentConfig()
    seed: int = 0
    warmup: bool = True
    max_batch: int = 8
    batch_wait_ms: float = 5.0

    def __post_init__(self):
        if isinstance(self.max_batch, bool) or not isinstance(self.max_batch, int) or self.max_batch < 1:
            raise ValueError(f"max_batch must be an integer >= 1 (1: no batching), got {self.max_batch!r}")
        wait = self.batch_wait_ms
        if isinstance(wait, bool) or not isinstance(wait, int | float) or not 0 <= wait < math.inf:
            raise ValueError(f"batch_wait_ms must be a finite number >= 0, got {self.batch_wait_ms!r}")
        if not 0 < self.max_frame_bytes <= self.hard_frame_bytes:
            raise ValueError(
                "need 0 < max_frame_bytes <= hard_frame_bytes, got "
                f"{self.max_frame_bytes}, {self.hard_frame_bytes}"
            )
        if self.api_key is not None and not self.api_key.strip():
            raise ValueError("api_key must not be empty")

    @property
    def batch_sizes(self) -> tuple[int, ...]:
        """The sizes model calls are padded to (and compiled for): powers of two below `max_batch`, and
        `max_batch`."""
        return (*(2**i for i in range(self.max_batch.bit_length()) if 2**i < self.max_batch), self.max_batch)


class InferenceError(RuntimeError):
    """A batched model call failed; the message (with the traceback) is each request's error reply."""


@dataclasses.dataclass
class Session:
    """One connection = one environment: what the batched agent call reads and updates for it."""

    id: int
    memory: EnvMemory | None = None  # None: the next request starts a new episode
    counts: dict[str, int] = dataclasses.field(default_factory=dict)  # agent counters of this episode
    rng: jax.Array | None = None  # this episode's sampling key stream
    instruction: str | None = None
    image_shape: tuple[int, int] | None = None
    episode: int = -1
    step: int = 0
    requests: int = 0


@dataclasses.dataclass
class Pending:
    """A parsed request waiting for its batch."""

    session: Session
    x: dict[str, Any]
    queued: float  # time.perf_counter() when it was queued
    reply: concurrent.futures.Future = dataclasses.field(default_factory=concurrent.futures.Future)

    @property
    def shapes(self) -> tuple:
        """Requests of a batch agree on these (their arrays are stacked)."""
        return tuple(self.x[k].shape for k in ("base", "wrist", "state"))


class PolicyServer(BackgroundServer):
    """See the module docstring. `run()` serves until interrupted; `start()` serves on a background
    thread (tests, benchmarks) and returns once listening; `stop()` shuts it down."""

    def __init__(self, policy: Policy, config: ServerConfig = ServerConfig(), *, editor=None):
        self.policy, self.config, self.editor = policy, config, editor
        stats = policy.norm_stats
        self.state_dim = stats.state.dim if stats is not None else None
        self.action_dim = int(
            config.action_dim or (stats.action.dim if stats is not None else policy.model.config.action_dim)
        )
        if stats is not None and stats.action.dim != self.action_dim:
            raise ValueError(f"action_dim {self.action_dim} differs from the norm stats' {stats.action.dim}")
        self._queue: queue.Queue[Pending | None] = queue.Queue()
        self._closing = False
        self._ids = itertools.count()
        self._sessions: dict[int, Session] = {}
        self.stats = {"connections": 0, "requests": 0, "errors": 0}
        self.port: int | None = None
        self._init_background()
        self._announce = False

    # -- metadata and health ----------------------------------------------------------------------

    @property
    def metadata(self) -> dict[str, Any]:
        p, cfg = self.policy, self.config
        return {
            "server": "sketcher-jax",
            "protocol": "openpi-websocket",
            "action_dim": self.action_dim,
            "action_horizon": int(p.horizon),
            "chunk_length": int(cfg.agent.replan_every or p.horizon),
            "image_size": int(p.image_size),
            "state_dim": self.state_dim,
            "observation_keys": cfg.obs_map.to_dict(),
            "default_prompt": cfg.default_prompt,
            "max_frame_bytes": cfg.max_frame_bytes,
            "max_batch": cfg.max_batch,
            "batch_wait_ms": cfg.batch_wait_ms,
            "editor": self.editor is not None,
            "response_keys": [
                "actions",
                "mode",
                "subtask",
                "sketch",
                "reasoning",
                "history",
                "episode_step",
                "counts",
                "server_timing",
            ],
        }

    def health(self) -> dict[str, Any]:
        return {"status": "ok", "sessions": len(self._sessions), **self.stats}

    # -- request -> observation --------------------------------------------------------------------

    def parse_observation(self, obs: Any) -> dict[str, Any]:
        """The agent inputs of one request; `ProtocolError` naming the missing / malformed key."""
        m = self.config.obs_map
        if not isinstance(obs, dict):
            raise ProtocolError(f"a request must be a map of observation keys, got {type(obs).__name__}")

        def get(key: str, what: str):
            try:
                return lookup(obs, key)
            except KeyError:
                have = sorted(str(k) for k in obs)[:20]
                raise ProtocolError(
                    f"missing observation key {key!r} ({what}); the request has keys {have}. "
                    "Change the key table with --obs-map / --obs-key."
                ) from None

        base, wrist = image(get(m.base, "base image"), m.base), image(get(m.wrist, "wrist image"), m.wrist)
        for key, x in ((m.base, base), (m.wrist, wrist)):
            if max(x.shape[:2]) > MAX_IMAGE_SIDE:
                raise ProtocolError(f"{key!r} is {x.shape[1]}x{x.shape[0]}; images up to {MAX_IMAGE_SIDE} px")
        state = np.concatenate([vector(get(k, "state"), k) for k in m.state])
        limit = self.policy.model.config.action_dim
        kept = self.policy.io.state_dims
        if kept is not None and len(state) < kept:
            raise ProtocolError(f"state has {len(state)} dims, the policy reads the first {kept}")
        if kept is None and self.state_dim is not None and len(state) != self.state_dim:
            raise ProtocolError(f"state has {len(state)} dims, the policy's norm stats {self.state_dim}")
        if len(state) > limit:
            raise ProtocolError(f"state has {len(state)} dims, more than the model's {limit}")
        try:
            prompt = lookup(obs, m.prompt)
        except KeyError:
            prompt = self.config.default_prompt
            if prompt is None:
                raise ProtocolError(f"missing observation key {m.prompt!r} (the instruction)") from None
        if isinstance(prompt, bytes):
            prompt = prompt.decode("utf-8", "replace")
        if isinstance(prompt, np.ndarray) and prompt.dtype.kind in "SU" and prompt.size == 1:
            prompt = str(prompt.item())
        if not isinstance(prompt, str) or not prompt.strip():
            raise ProtocolError(f"{m.prompt!r} must be a non-empty string, got {type(prompt).__name__}")
        try:
            reset = bool(lookup(obs, m.reset))
        except KeyError:
            reset = False
        except (TypeError, ValueError):
            raise ProtocolError(f"{m.reset!r} must be a boolean") from None
        return {
            "base": base,
            "wrist": wrist,
            "state": state,
            "prompt": " ".join(prompt.split()),
            "reset": reset,
        }

    # -- inference (worker thread) -----------------------------------------------------------------

    def _on_sketch(self, sessions: Sequence[Session]):
        """The editor callback of a batch: row i is env 0 of session i (the editor shows its id)."""
        if self.editor is None:
            return None

        def callback(i, observation, proposed):
            s = sessions[i]
            return self.editor(0, {**observation, "session": s.id, "step": s.step}, proposed)

        return callback

    def begin(self, session: Session, x: dict[str, Any]) -> None:
        """Starts a new episode where request `x` asks for one (first request, reset key, new prompt, or
        after a failed call); a base image of another size within an episode is a `ProtocolError`."""
        shape = x["base"].shape[:2]
        if session.memory is None or x["reset"] or x["prompt"] != session.instruction:
            session.episode += 1
            session.memory = EnvMemory(x["prompt"])
            session.counts = dict.fromkeys(COUNTERS, 0)
            session.rng = jax.random.fold_in(
                jax.random.fold_in(jax.random.key(self.config.seed), session.id), session.episode
            )
            session.instruction, session.image_shape, session.step = x["prompt"], shape, 0
        elif shape != session.image_shape:
            h, w = session.image_shape
            raise ProtocolError(
                f"base image is {shape[1]}x{shape[0]} but this episode started with {w}x{h} (sketches live "
                "in its pixels): keep the size, or start a new episode with the reset key"
            )

    def infer(self, requests: Sequence[tuple[Session, dict[str, Any]]]) -> list[dict[str, Any]]:
        """One fresh decision and chunk for each (session, parsed request), all in one batched agent
        call; the sessions are distinct, `begin` has run for each and their arrays have one shape."""
        sessions = [s for s, _ in requests]
        agent = SketchAgent(
            self.policy,
            self.config.agent,
            action_dim=self.action_dim,
            on_sketch=self._on_sketch(sessions),
            batch_sizes=self.config.batch_sizes,
        )
        counts = {k: np.array([s.counts[k] for s in sessions]) for k in COUNTERS}
        agent.resume([s.memory for s in sessions], counts, jnp.stack([s.rng for s in sessions]))
        inputs = {k: np.stack([x[k] for _, x in requests]) for k in ("base", "wrist", "state")}
        try:
            chunk = agent.act_chunk(inputs["base"], inputs["wrist"], inputs["state"])
        except Exception:
            for s in sessions:
                s.memory = None  # may be half updated: the next request starts a new episode
            raise
        outs = []
        for i, s in enumerate(sessions):
            done = {k: int(agent.counts[k][i]) - s.counts[k] for k in REQUEST_COUNTERS}
            s.counts, s.rng, m = {k: int(agent.counts[k][i]) for k in COUNTERS}, agent.rng[i], s.memory
            outs.append(
                {
                    "actions": np.asarray(chunk[i], np.float32),
                    "mode": "reasoning" if done["reasoning_calls"] else "action",
                    "subtask": m.subtask,
                    "sketch": None if m.sketch is None else m.sketch.to_json(),
                    "reasoning": m.reasoning,
                    "history": list(m.history),
                    "episode_step": s.step,
                    "counts": done,
                }
            )
            s.step += 1
        return outs

    def _next_batch(self, held: list[Pending]) -> tuple[list[Pending], list[Pending]] | None:
        """The next batch and the requests held for a later one (`held` first, then the queue); None
        once `stop()` was called."""
        first = held.pop(0) if held else self._queue.get()
        if first is None:
            return None
        cfg, batch, later = self.config, [first], []
        deadline = first.queued + cfg.batch_wait_ms / 1e3

        def add(r: Pending) -> None:
            fits = len(batch) < cfg.max_batch and r.shapes == first.shapes
            (batch if fits and all(r.session is not b.session for b in batch) else later).append(r)

        for r in held:
            add(r)
        # Each session has one request in flight at most: once every session's is here, none can join.
        while len(batch) < cfg.max_batch and len(batch) + len(later) < len(self._sessions):
            try:
                r = self._queue.get(timeout=max(deadline - time.perf_counter(), 0))
            except queue.Empty:
                break
            if r is None:
                self._queue.put(None)  # seen again once this batch is served
                break
            add(r)
        return batch, later

    def _serve(self, batch: list[Pending]) -> None:
        """Serves one batch: every request's future gets its reply or its error."""
        t = time.perf_counter()
        ready = []
        for r in batch:
            if not r.reply.set_running_or_notify_cancel():
                continue  # its handler is gone
            try:
                self.begin(r.session, r.x)
                ready.append(r)
            except ProtocolError as e:
                r.reply.set_exception(e)
        if not ready:
            return
        try:
            outs = self.infer([(r.session, r.x) for r in ready])
        except Exception as e:  # a bug or a model failure: every request of the batch gets the error
            log.exception("sessions %s: inference failed", [r.session.id for r in ready])
            error = InferenceError(f"inference failed: {type(e).__name__}: {e}\n{traceback.format_exc()}")
            for r in ready:
                r.reply.set_exception(error)
            return
        infer_ms = (time.perf_counter() - t) * 1e3
        for r, out in zip(ready, outs, strict=True):
            queue_ms = (t - r.queued) * 1e3
            out["server_timing"] = {"infer_ms": infer_ms, "queue_ms": queue_ms, "batch_size": len(ready)}
            r.reply.set_result(out)

    def _work(self) -> None:
        """The inference thread: serves batches until `stop()` (what was queued before it included)."""
        held: list[Pending] = []
        while (got := self._next_batch(held)) is not None:
            batch, held = got
            self._serve(batch)

    def warmup(self) -> float:
        """Compiles decide / reason / act / draw (one key per row) for every padded batch size, the sizes in
        parallel threads (XLA compiles without the GIL); returns the seconds it took."""
        t = time.perf_counter()
        sizes = self.config.batch_sizes
        with concurrent.futures.ThreadPoolExecutor(len(sizes), thread_name_prefix="warmup") as pool:
            list(pool.map(self._warm, sizes))  # list(): re-raises a compile error here
        return time.perf_counter() - t

    def _warm(self, n: int) -> None:
        """Runs each model call once at batch size n."""
        p, S = self.policy, self.policy.image_size
        img = np.zeros((n, S, S, 3), np.uint8)
        batch = p.batch(
            img,
            img,
            img,
            np.zeros(n, bool),
            [p.sketch_fields(None, S, S)] * n,
            [p.prompt("warm up", [], None)] * n,
            np.zeros((n, self.state_dim or 1), np.float32),
        )
        cache, logits, _, state = p.decide(p.params, batch, np.ones(n, bool))
        _, keys = p.draw(jax.random.split(jax.random.key(0), n), np.ones(n, bool))  # as sessions draw
        jax.block_until_ready(p.act(p.params, cache, state, keys))
        jax.block_until_ready(
            p.reason(p.params, cache, logits, keys, np.zeros(n, bool), np.zeros(n, np.float32))
        )

    # -- websocket handling ------------------------------------------------------------------------

    def _authorized_header(self, request: Request) -> bool:
        key = self.config.api_key
        if key is None:
            return True
        got = request.headers.get("Authorization", "")
        return hmac.compare_digest(got.encode(), f"Api-Key {key}".encode())

    def _authorized_query(self, query: dict[str, list[str]]) -> bool:
        key = self.config.api_key
        if key is None:
            return True
        got = (query.get("api_key") or [""])[0]
        return hmac.compare_digest(got.encode(), key.encode())

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        url = urlsplit(request.path)
        query = parse_qs(url.query)
        upgrade = "websocket" in request.headers.get("Upgrade", "").lower()
        if url.path == "/healthz":
            return http_response(http.HTTPStatus.OK, json.dumps(self.health()) + "\n", "application/json")
        if url.path.startswith("/editor") and self.editor is not None:
            if not self._authorized_query(query):
                return http_response(http.HTTPStatus.UNAUTHORIZED, "editor: missing or wrong ?api_key=\n")
            if url.path == "/editor/ws" and upgrade:
                return None
            page = self.editor.http(url.path.removeprefix("/editor") or "/")
            if page is None:
                return http_response(http.HTTPStatus.NOT_FOUND, f"no such page: {url.path}\n")
            return http_response(http.HTTPStatus.OK, *page)
        if url.path != "/":
            return http_response(http.HTTPStatus.NOT_FOUND, f"no such endpoint: {url.path}\n")
        if not self._authorized_header(request):
            log.info("refused a connection from %s: missing or wrong API key", connection.remote_address)
            return http_response(
                http.HTTPStatus.UNAUTHORIZED, "missing or wrong 'Authorization: Api-Key <key>' header\n"
            )
        if not upgrade:
            return http_response(
                http.HTTPStatus.UPGRADE_REQUIRED,
                "sketcher-jax policy server: connect with a websocket client\n",
            )
        return None

    async def _handler(self, ws: ServerConnection) -> None:
        if urlsplit(ws.request.path).path == "/editor/ws":
            await self.editor.handle(ws)
            return
        session = Session(next(self._ids))
        self._sessions[session.id] = session
        self.stats["connections"] += 1
        prev_total = None
        try:
            await ws.send(pack(self.metadata))
            async for message in ws:
                t0 = time.perf_counter()
                try:
                    if isinstance(message, str):
                        raise ProtocolError("expected a binary msgpack frame, got a text frame")
                    limit = self.config.max_frame_bytes
                    if len(message) > limit:
                        raise ProtocolError(f"frame of {len(message)} bytes exceeds the limit of {limit}")
                    x = self.parse_observation(unpack(message))
                    if self._closing:
                        raise InferenceError("the server is stopping")
                    pending = Pending(session, x, time.perf_counter())
                    self._queue.put(pending)
                    out = await asyncio.wrap_future(pending.reply)
                    if prev_total is not None:
                        out["server_timing"]["prev_total_ms"] = prev_total
                    await ws.send(pack(out))
                    self.stats["requests"] += 1
                except (ProtocolError, InferenceError) as e:
                    self.stats["errors"] += 1
                    await ws.send(f"error: {e}")
                except ConnectionClosed:
                    raise
                except Exception as e:  # a bug: report it, keep serving
                    self.stats["errors"] += 1
                    log.exception("session %d: request failed", session.id)
                    await ws.send(f"error: request failed: {type(e).__name__}: {e}\n{traceback.format_exc()}")
                prev_total = (time.perf_counter() - t0) * 1e3
        except ConnectionClosed:
            pass
        finally:
            self._sessions.pop(session.id, None)

    # -- running -----------------------------------------------------------------------------------

    async def serve_async(self) -> None:
        """Serves until `stop()` (or the task is cancelled)."""
        self._listening()
        if self.editor is not None:
            self.editor.attach(self._loop)
        async with serve(
            self._handler,
            self.config.host,
            self.config.port,
            process_request=self._process_request,
            compression=None,
            max_size=self.config.hard_frame_bytes,
            ping_interval=20,
            ping_timeout=60,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            threading.Thread(target=self._work, name="sketcher-infer", daemon=True).start()
            log.info("serving on ws://%s:%d", self.config.host, self.port)
            if self._announce:
                print(f"sketcher-serve listening on ws://{self.config.host}:{self.port}", flush=True)
            self._ready.set()
            try:
                await self._stop.wait()
            finally:  # queued requests are still served; later ones are refused (same thread)
                self._closing = True
                self._queue.put(None)

    def run(self) -> None:
        """Serves until interrupted, printing "sketcher-serve listening on ws://HOST:PORT" when ready."""
        self._announce = True
        if self.config.warmup:
            log.info("compiled the policy in %.1f s", self.warmup())
        asyncio.run(self.serve_async())

    def start(self, timeout: float = 120.0) -> PolicyServer:
        """Compiles (with `warmup`), then serves on a daemon thread; returns once listening."""
        if self.config.warmup:
            self.warmup()
        return super().start(timeout)
