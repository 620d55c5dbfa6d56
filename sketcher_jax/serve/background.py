"""What the policy server and the editor server share: an asyncio websockets server run on a daemon
thread (`start` returns once it listens, `stop` shuts it down) and plain HTTP responses for routes
that are not websockets (health, pages, errors)."""

from __future__ import annotations

import abc
import asyncio
import http
import sys
import threading

from websockets.datastructures import Headers
from websockets.http11 import Response


class BackgroundServer(abc.ABC):
    """Base of both servers. A subclass's `async serve_async()` calls `self._listening()` first, then,
    once its socket is bound, sets `self._ready` and awaits `self._stop.wait()`."""

    thread_name = "server"

    def _init_background(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._failure: BaseException | None = None

    def _listening(self) -> asyncio.AbstractEventLoop:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        return self._loop

    @abc.abstractmethod
    async def serve_async(self) -> None:
        """Binds, sets `_ready`, serves until `_stop` is set."""

    @abc.abstractmethod
    def run(self) -> None:
        """Serves in the foreground until interrupted."""

    def run_cli(self, host: str, port: int) -> int:
        """`run()` for a command line: Ctrl-C ends it cleanly (0); a port that cannot be bound is a
        one-line error (1)."""
        try:
            self.run()
        except KeyboardInterrupt:
            pass
        except OSError as e:
            print(f"error: cannot listen on {host}:{port}: {e}", file=sys.stderr)
            return 1
        return 0

    def start(self, timeout: float = 30.0):
        """Serves on a daemon thread; returns self once listening (raises what the server failed with)."""

        def target():
            try:
                asyncio.run(self.serve_async())
            except BaseException as e:  # reported to start()
                self._failure = e
                self._ready.set()

        self._thread = threading.Thread(target=target, name=self.thread_name, daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout) or self._failure is not None:
            raise RuntimeError(f"the {self.thread_name} server did not start: {self._failure!r}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10)


def http_response(
    status: http.HTTPStatus, body: str | bytes, content_type: str = "text/plain; charset=utf-8", **extra: str
) -> Response:
    """A complete HTTP response (closes the connection); `extra` headers as keywords (Location=...)."""
    data = body.encode() if isinstance(body, str) else body
    headers = Headers(
        [
            ("Connection", "close"),
            ("Content-Length", str(len(data))),
            ("Content-Type", content_type),
            ("Cache-Control", "no-store"),
        ]
    )
    for key, value in extra.items():
        headers[key.replace("_", "-")] = value
    return Response(status.value, status.phrase, headers, data)
