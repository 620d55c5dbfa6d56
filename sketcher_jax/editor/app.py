"""The editor page and its JSON websocket, served by the policy server (`--editor`) or on its own
(`EditorServer`, `python -m sketcher_jax.editor`).

Routes: GET /editor is the page (editor.html, plain HTML/JS, no build step); /editor/ws the websocket;
GET / redirects to /editor; GET /healthz answers 200. With an API key every editor request needs
`?api_key=KEY` (the page passes its own query string on to the websocket).

Websocket messages are JSON objects with an "op":
  page -> server: hello | approve {id, sketch, subtask} | dataset | episode {episode} |
                  frame {episode, step} | save {episode, annotation}
  server -> page: hello {modes, dataset?, pending: [proposal..]} | proposal {...} | resolved {id, by} |
                  approved {id, sketch} | dataset {...} | episode {...} | frame {episode, step, image} |
                  saved {episode, annotation} | error {message, request}
Images travel as PNG data URLs. Sketches travel as canonical dicts (`Sketch.to_dict`).
"""

from __future__ import annotations

import asyncio
import base64
import hmac
import http
import json
import logging
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

import cv2
import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from sketcher_jax.editor.annotate import AnnotationError, AnnotationStore
from sketcher_jax.editor.live import LiveEditor, Proposal
from sketcher_jax.serve.background import BackgroundServer, http_response
from sketcher_jax.sketch import SketchError

log = logging.getLogger(__name__)

MAX_MESSAGE_BYTES = 4 * 2**20


def png_data_url(rgb: np.ndarray) -> str:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise ValueError("cannot encode the image as PNG")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode()


def page_html() -> str:
    return resources.files("sketcher_jax.editor").joinpath("editor.html").read_text(encoding="utf-8")


class EditorApp:
    """The editor's server side: `live` (a `LiveEditor`, the agent's `on_sketch`) and/or `dataset`
    (a folder to annotate). Call `attach(loop)` from the event loop that runs `handle`."""

    def __init__(self, live: LiveEditor | None = None, dataset: str | None = None):
        if live is None and dataset is None:
            raise ValueError("the editor needs a live agent (LiveEditor) or a dataset to annotate")
        self.live = live
        self.store = AnnotationStore(dataset) if dataset is not None else None
        self._clients: set[ServerConnection] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        if live is not None:
            live.subscribe(self._on_live)

    @property
    def modes(self) -> list[str]:
        return [m for m, on in (("live", self.live), ("annotate", self.store)) if on is not None]

    # the policy server calls the app as its on_sketch callback
    def __call__(self, env_index, observation, proposed):
        return self.live(env_index, observation, proposed)

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def http(self, path: str) -> tuple[str, str] | None:
        """(body, content type) for a GET under /editor, or None (404)."""
        if path in ("", "/"):
            return page_html(), "text/html; charset=utf-8"
        return None

    # -- live events (any thread) -> every page ------------------------------------------------------

    def _proposal_message(self, p: Proposal) -> dict[str, Any]:
        return {
            "op": "proposal",
            "id": p.id,
            "env": p.env,
            "session": p.session,
            "step": p.step,
            "instruction": p.instruction,
            "subtask": p.subtask,
            "sketch": p.sketch.to_dict(),
            "width": p.width,
            "height": p.height,
            "image": png_data_url(p.image),
            "deadline_s": None if p.deadline is None else max(0.0, p.deadline - p.created),
        }

    def _on_live(self, event: str, p: Proposal) -> None:
        if event == "proposal":
            msg = self._proposal_message(p)
        else:
            sketch = p.result[0].to_dict() if p.result else None
            msg = {"op": "resolved", "id": p.id, "by": p.resolved_by, "sketch": sketch}
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._broadcast, json.dumps(msg))

    def _broadcast(self, text: str) -> None:
        for ws in list(self._clients):
            asyncio.ensure_future(self._send(ws, text))

    @staticmethod
    async def _send(ws: ServerConnection, text: str) -> None:
        try:
            await ws.send(text)
        except ConnectionClosed:
            pass

    # -- one page's websocket ------------------------------------------------------------------------

    async def handle(self, ws: ServerConnection) -> None:
        self._clients.add(ws)
        try:
            async for message in ws:
                reply = await self._reply(message)
                await ws.send(json.dumps(reply))
        except ConnectionClosed:
            pass
        finally:
            self._clients.discard(ws)

    async def _reply(self, message: str | bytes) -> dict[str, Any]:
        op = None
        try:
            if isinstance(message, bytes) or len(message) > MAX_MESSAGE_BYTES:
                raise ValueError("expected a JSON text message (at most 4 MiB)")
            try:
                msg = json.loads(message)
            except json.JSONDecodeError as e:
                raise ValueError(f"malformed JSON: {e}") from None
            if not isinstance(msg, dict):
                raise ValueError("a message must be a JSON object with an 'op'")
            op = msg.get("op")
            return await asyncio.to_thread(self._dispatch, op, msg)
        except (ValueError, KeyError, TypeError, SketchError, AnnotationError) as e:
            text = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
            return {"op": "error", "request": op, "message": text}

    def _dispatch(self, op: str, msg: dict[str, Any]) -> dict[str, Any]:
        if op == "hello":
            out: dict[str, Any] = {"op": "hello", "modes": self.modes}
            if self.live is not None:
                out["pending"] = [self._proposal_message(p) for p in self.live.pending()]
                out["approve_after"] = self.live.approve_after
            if self.store is not None:
                out["dataset"] = self.store.summary()
            return out
        if op == "approve":
            live = self._need(self.live, "live")
            sketch = live.approve(_int(msg, "id"), msg.get("sketch"), msg.get("subtask"))
            return {"op": "approved", "id": msg["id"], "sketch": sketch.to_dict()}
        store = self._need(self.store, "annotate")
        if op == "dataset":
            return {"op": "dataset", **store.summary()}
        if op == "episode":
            return {"op": "episode", **store.episode(_int(msg, "episode"))}
        if op == "frame":
            i, t = _int(msg, "episode"), _int(msg, "step")
            return {"op": "frame", "episode": i, "step": t, "image": png_data_url(store.frame(i, t))}
        if op == "save":
            i = _int(msg, "episode")
            ann = store.save(i, msg.get("annotation"))
            return {"op": "saved", "episode": i, "annotation": json.loads(ann.to_json())}
        raise ValueError(f"unknown op {op!r}")

    @staticmethod
    def _need(part, mode):
        if part is None:
            raise ValueError(f"this editor has no {mode} mode")
        return part


def _int(msg: dict, key: str) -> int:
    v = msg.get(key)
    if not isinstance(v, int) or isinstance(v, bool):
        raise ValueError(f"{key!r} must be an integer, got {v!r:.40}")
    return v


class EditorServer(BackgroundServer):
    """The editor on its own port (no policy server): `start()` serves on a daemon thread."""

    def __init__(self, app: EditorApp, host: str = "127.0.0.1", port: int = 8001, api_key: str | None = None):
        self.app, self.host, self.port, self.api_key = app, host, port, api_key
        self._init_background()
        self._announce = False

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/editor"

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        url = urlsplit(request.path)
        if url.path == "/healthz":
            return http_response(http.HTTPStatus.OK, '{"status": "ok"}\n', "application/json")
        if url.path == "/":
            return http_response(
                http.HTTPStatus.FOUND,
                "see /editor\n",
                Location="/editor" + (f"?{url.query}" * bool(url.query)),
            )
        if self.api_key is not None:
            got = (parse_qs(url.query).get("api_key") or [""])[0]
            if not hmac.compare_digest(got.encode(), self.api_key.encode()):
                return http_response(http.HTTPStatus.UNAUTHORIZED, "editor: missing or wrong ?api_key=\n")
        if url.path == "/editor/ws" and "websocket" in request.headers.get("Upgrade", "").lower():
            return None
        page = self.app.http(url.path.removeprefix("/editor")) if url.path.startswith("/editor") else None
        if page is None:
            return http_response(http.HTTPStatus.NOT_FOUND, f"no such page: {url.path}\n")
        return http_response(http.HTTPStatus.OK, *page)

    async def serve_async(self) -> None:
        self.app.attach(self._listening())
        async with serve(
            self.app.handle,
            self.host,
            self.port,
            process_request=self._process_request,
            max_size=MAX_MESSAGE_BYTES,
            compression=None,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            if self._announce:
                print(f"sketch editor at {self.url}", flush=True)
            self._ready.set()
            await self._stop.wait()

    def run(self) -> None:
        self._announce = True
        asyncio.run(self.serve_async())
