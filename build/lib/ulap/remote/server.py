"""Serve any Policy over the openpi websocket protocol (asyncio `websockets`).

Protocol (as openpi's WebsocketPolicyServer, written from its documented behaviour):
- `GET /healthz` on the same port answers 200 "OK".
- On connect the server sends one binary msgpack frame: the policy metadata
  (`PolicyMetadata.to_dict()` plus `ulap_reset: true`, `ulap_protocol`, `max_request_bytes`).
- Each binary request frame (an observation dict in wire keys, see wire.py) gets one binary reply
  frame {"actions": float32 [H, Da], "server_timing": {"infer_ms", "prev_total_ms" (from the
  2nd request on: receive-to-sent time of the previous request)}}.
- On an error the server sends one text frame with a one-line message and closes the
  connection: 1011 (internal error) when the policy fails, 1007 for an undecodable request,
  1003 for a text request, 1009 (set by websockets) for a frame over `max_request_bytes`,
  1013 when `max_connections` are busy. Other connections are unaffected.

Our extension: a request {"__reset__": {"task": str, "seed": int}} calls `policy.reset` and gets
{"reset": True}. Only clients that see `ulap_reset: true` in the metadata send it. A connection
whose first request is an observation (a plain openpi client never resets) is reset with
(observation `task`, else `prompt`, `default_seed`) first.

Concurrency: every connection gets its own policy instance from `policy_factory` (so per-episode
state never mixes between clients), and `reset`/`act` run in a thread pool of `max_workers`, so
a slow inference never stalls the event loop or the other connections. For a big model, let
the factory return light per-connection wrappers around one shared model (and pass
`max_workers=1` if its inference must not run concurrently).
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import http
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import websockets
from websockets.asyncio.server import serve

from ulap.io.observation import PROMPT, TASK
from ulap.policies.base import Policy, PolicyMetadata, check_chunk
from ulap.remote import wire

log = logging.getLogger("ulap.remote.server")

PROTOCOL_VERSION = 1
DEFAULT_MAX_REQUEST_BYTES = 8 * 1024 * 1024   # 2x224^2 uint8 images are ~0.3 MB


class _BadRequest(Exception):
    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


@dataclass
class _Conn:
    policy: Policy
    meta: PolicyMetadata
    reset_done: bool = False
    prev_total_ms: float | None = None


def one_line(exc: BaseException, limit: int = 400) -> str:
    """`Type: first line of message`, at most `limit` characters."""
    text = str(exc).strip().splitlines()
    msg = f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
    return msg[:limit]


class PolicyServer:
    """Websocket policy server on a background thread; `start()`, `url`, `stop()` (or `with`)."""

    def __init__(self, policy_factory: Callable[[], Policy], host: str = "127.0.0.1",
                 port: int = 0, *, max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
                 max_workers: int = 4, max_connections: int = 32, default_seed: int = 0,
                 metadata_extra: dict | None = None):
        if not callable(policy_factory):
            raise ValueError("PolicyServer: policy_factory must be a callable returning a Policy")
        if int(max_request_bytes) < 1024:
            raise ValueError(f"PolicyServer: max_request_bytes={max_request_bytes}, expected >= 1024")
        self.policy_factory = policy_factory
        self.host = host
        self._requested_port = int(port)
        self.max_request_bytes = int(max_request_bytes)
        self.max_workers = int(max_workers)
        self.max_connections = int(max_connections)
        self.default_seed = int(default_seed)
        self.metadata_extra = dict(metadata_extra or {})
        self.port: int | None = None
        self.counts = {"connections": 0, "active": 0, "requests": 0, "resets": 0,
                       "bad_requests": 0, "policy_errors": 0, "refused": 0}
        self._spare: Policy | None = None
        self._spare_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._tasks: dict[asyncio.Task, object] = {}   # handler task -> connection
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None

    # ---- lifecycle -------------------------------------------------------------------------
    @property
    def url(self) -> str:
        if self.port is None:
            raise RuntimeError("PolicyServer: not started")
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def start(self, timeout: float = 30.0) -> "PolicyServer":
        """Build one policy (fails fast on a bad factory), bind, serve in a background thread."""
        if self._thread is not None:
            raise RuntimeError("PolicyServer: already started")
        self._spare = self._new_policy()
        try:
            wire.encode(self.metadata_for(self._spare.metadata))
        except wire.WireError as exc:
            raise ValueError(f"PolicyServer: policy metadata cannot travel on the wire: {exc}") \
                from None
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=self.max_workers, thread_name_prefix="ulap-policy")
        self._thread = threading.Thread(target=self._run, name="ulap-policy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError(f"PolicyServer: did not start within {timeout} s")
        if self._start_error is not None:
            self._thread.join(1.0)
            raise RuntimeError(f"PolicyServer: cannot serve on {self.host}:{self._requested_port}: "
                               f"{one_line(self._start_error)}") from None
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Close all connections and the listening socket; idempotent."""
        if self._thread is None:
            return
        if self._loop is not None and self._stop_event is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop_event.set)
        self._thread.join(timeout)
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
        self._thread = None

    def __enter__(self) -> "PolicyServer":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:   # reported to start(); logged if it happens later
            if not self._ready.is_set():
                self._start_error = exc
                self._ready.set()
            else:
                log.error("policy server stopped: %s", one_line(exc))

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        async with serve(self._handler, self.host, self._requested_port, compression=None,
                         max_size=self.max_request_bytes, process_request=self._process_request,
                         close_timeout=2) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop_event.wait()
            open_conns = list(self._tasks.values())
            if open_conns:                   # clients see 1001 (going away)
                await asyncio.wait([asyncio.ensure_future(ws.close(1001, "server stopping"))
                                    for ws in open_conns], timeout=2.0)
            for task in list(self._tasks):   # do not wait for inferences still running
                task.cancel()

    def _process_request(self, connection, request):
        """Plain HTTP on the policy port (`GET /healthz`); subclasses may answer more paths."""
        return _health_check(connection, request)

    # ---- per connection --------------------------------------------------------------------
    def _new_policy(self) -> Policy:
        policy = self.policy_factory()
        meta = getattr(policy, "metadata", None)
        if not isinstance(meta, PolicyMetadata) or not callable(getattr(policy, "act", None)) \
                or not callable(getattr(policy, "reset", None)):
            raise ValueError("PolicyServer: policy_factory must return a Policy "
                             "(metadata: PolicyMetadata, reset(task, seed), act(observation))")
        return policy

    def _take_policy(self) -> Policy:
        with self._spare_lock:
            policy, self._spare = self._spare, None
        return policy if policy is not None else self._new_policy()

    def metadata_for(self, meta: PolicyMetadata) -> dict:
        return {**meta.to_dict(), "ulap_reset": True, "ulap_protocol": PROTOCOL_VERSION,
                "max_request_bytes": self.max_request_bytes, **self.metadata_extra}

    async def _call(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)

    async def _handler(self, ws) -> None:
        task = asyncio.current_task()
        self._tasks[task] = ws
        conn = None
        self.counts["connections"] += 1
        self.counts["active"] += 1
        try:
            if self.counts["active"] > self.max_connections:
                self.counts["refused"] += 1
                await _fail_at_connect(ws, f"server busy: {self.max_connections} connections open", 1013)
                return
            try:
                policy = await self._call(self._take_policy)
            except Exception as exc:
                log.error("policy factory failed: %s", one_line(exc))
                self.counts["policy_errors"] += 1
                await _fail_at_connect(ws, f"policy factory failed: {one_line(exc)}", _close_code(exc))
                return
            conn = _Conn(policy, policy.metadata)
            await ws.send(wire.encode(self.metadata_for(conn.meta)))
            while True:
                frame = await ws.recv()
                start = time.monotonic()
                try:
                    reply = await self._serve_frame(conn, frame)
                except _BadRequest as exc:
                    self.counts["bad_requests"] += 1
                    await _fail(ws, f"bad request: {exc}", exc.code)
                    return
                except Exception as exc:
                    log.warning("policy %s failed: %s", conn.meta.name, one_line(exc))
                    self.counts["policy_errors"] += 1
                    await _fail(ws, f"policy error: {one_line(exc)}", _close_code(exc))
                    return
                await ws.send(wire.encode(reply))
                conn.prev_total_ms = (time.monotonic() - start) * 1000.0
        except websockets.ConnectionClosed:
            pass   # client went away (also mid-request): nothing to answer
        except asyncio.CancelledError:
            pass   # server stopping
        finally:
            self.counts["active"] -= 1
            self._tasks.pop(task, None)
            close = getattr(conn.policy, "close", None) if conn is not None else None
            if callable(close):   # per-connection resources (e.g. a proxy's upstream connection)
                try:
                    self._executor.submit(close)
                except RuntimeError:   # executor already shut down (server stopping)
                    close()

    async def _serve_frame(self, conn: _Conn, frame) -> dict:
        if isinstance(frame, str):
            raise _BadRequest("text frames are not requests; send a msgpack binary frame", 1003)
        try:
            msg = wire.decode(frame)
            if wire.RESET_KEY in msg:
                task, seed = _parse_reset(msg[wire.RESET_KEY])
            else:
                obs = wire.from_wire(msg)
        except wire.WireError as exc:
            raise _BadRequest(str(exc), 1007) from None
        if wire.RESET_KEY in msg:
            await self._call(conn.policy.reset, task, seed)
            conn.reset_done = True
            self.counts["resets"] += 1
            return {"reset": True}
        if not conn.reset_done:   # plain openpi clients never reset
            await self._call(conn.policy.reset, str(obs.get(TASK) or obs.get(PROMPT) or ""),
                             self.default_seed)
            conn.reset_done = True
        start = time.monotonic()
        chunk = await self._call(conn.policy.act, obs)
        infer_ms = (time.monotonic() - start) * 1000.0
        actions = check_chunk(chunk, conn.meta, f"policy {conn.meta.name}")
        if actions.shape[0] != conn.meta.chunk_length:
            raise ValueError(f"policy {conn.meta.name}: {actions.shape[0]} actions, expected "
                             f"chunk_length={conn.meta.chunk_length}")
        self.counts["requests"] += 1
        timing = {"infer_ms": infer_ms}
        if conn.prev_total_ms is not None:
            timing["prev_total_ms"] = conn.prev_total_ms
        return {"actions": np.ascontiguousarray(actions, dtype=np.float32),
                "server_timing": timing}


def _close_code(exc: BaseException) -> int:
    """1011 (internal error) unless the exception names its own close code (e.g. 1014 bad gateway)."""
    code = getattr(exc, "close_code", None)
    return code if code in (1011, 1012, 1013, 1014) or (isinstance(code, int) and 3000 <= code <= 4999) else 1011


def _parse_reset(value) -> tuple[str, int]:
    if (not isinstance(value, dict) or not isinstance(value.get("task"), str)
            or not isinstance(value.get("seed"), (int, np.integer))
            or isinstance(value.get("seed"), bool)):
        raise wire.WireError(f"{wire.RESET_KEY} must be {{'task': str, 'seed': int}}, got {value!r:.200}")
    return value["task"], int(value["seed"])


async def _fail(ws, message: str, code: int) -> None:
    """Send the one-line error as a text frame, then close with `code`."""
    try:
        await ws.send(message)
        await ws.close(code=code, reason=message.encode()[:120].decode("utf-8", "ignore"))
    except websockets.ConnectionClosed:
        pass


async def _fail_at_connect(ws, message: str, code: int) -> None:
    """Before the metadata frame a client expects binary msgpack (openpi's client unpacks the first frame
    as its metadata): send the error as a metadata-shaped binary frame {"error", "error_code"}, then close
    with `code`; the client's next call then fails on the close code and its reason."""
    try:
        await ws.send(wire.encode({"error": message, "error_code": code}))
        await ws.close(code=code, reason=message.encode()[:120].decode("utf-8", "ignore"))
    except websockets.ConnectionClosed:
        pass


def _health_check(connection, request):
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None
