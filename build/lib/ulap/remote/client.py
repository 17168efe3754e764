"""`RemotePolicy`: a Policy whose `act` is one round trip to an openpi-protocol websocket server.

Works with openpi's WebsocketPolicyServer (pi0 / pi0.5) and with our `PolicyServer`
(server.py documents the protocol). Synchronous (websockets.sync.client); one instance per
thread.

Errors, all one line:
- `RemoteError`: the server reported an error (text frame) or refused the request (too big).
  Never retried: the same request would fail again.
- `InfrastructureError`: could not connect, connection lost, call timeout, malformed reply.
  The evaluator records such an episode as failed-by-infrastructure and re-runs it.
- `RemoteMismatchError` (also a ValueError): the server's metadata or action chunk disagrees with
  what the manifest expects (chunk length, action dim).

Retries (bounded, with reconnect) only cover connection-level failures, and only when the
re-sent request cannot change the result: always for connect and reset; for `act` only if the
server keeps no per-connection episode state (a plain openpi server) or no action was taken
since the last reset (the reset is replayed on the new connection first). A call timeout is not
retried (the server may still be working on it); the connection is dropped instead.

The chunk is returned as float32 [expected H, Da] without clipping (our server already clips to
its policy's bounds; an openpi server's actions are passed through as the VLA produced them).
"""
from __future__ import annotations

import inspect
import time

import numpy as np
import websockets
from websockets.sync.client import connect

from ulap.policies.base import PolicyMetadata
from ulap.remote import wire
from ulap.remote.server import one_line

# websockets >= 15 reads proxy settings from the environment (we want none, even for loopback);
# >= 17.1 warns unless a directly returned connection is asked for with legacy=True.
_PARAMS = inspect.signature(connect).parameters
_CONNECT_KW = {k: v for k, v in (("proxy", None), ("legacy", True)) if k in _PARAMS}


class RemotePolicyError(RuntimeError):
    """Base class of the errors RemotePolicy raises."""


class RemoteError(RemotePolicyError):
    """The server reported an error or refused the request."""


class InfrastructureError(RemotePolicyError):
    """Connection failed or lost, timeout, or a reply that is not a protocol message."""


class RemoteMismatchError(RemotePolicyError, ValueError):
    """Server metadata or action shape disagrees with what the manifest expects."""


class _ConnectFailed(InfrastructureError):
    """Could not (re)connect: retryable."""


class RemotePolicy:
    def __init__(self, url: str, *, connect_timeout: float = 10.0, call_timeout: float = 30.0,
                 retries: int = 2, retry_backoff_s: float = 0.25,
                 expected_chunk_length: int | None = None, expected_action_dim: int = 7,
                 truncate_chunk: bool = False, max_reply_bytes: int = 64 * 1024 * 1024,
                 name: str | None = None):
        if not isinstance(url, str) or not url.startswith(("ws://", "wss://")):
            raise ValueError(f"RemotePolicy: url must start with ws:// or wss://, got {url!r}")
        for field, value in (("connect_timeout", connect_timeout), ("call_timeout", call_timeout)):
            if not value > 0:
                raise ValueError(f"RemotePolicy: {field} must be > 0, got {value}")
        if int(retries) < 0:
            raise ValueError(f"RemotePolicy: retries must be >= 0, got {retries}")
        self.url = url
        self.connect_timeout = float(connect_timeout)
        self.call_timeout = float(call_timeout)
        self.retries = int(retries)
        self.retry_backoff_s = float(retry_backoff_s)
        self.expected_chunk_length = expected_chunk_length
        self.expected_action_dim = int(expected_action_dim)
        self.truncate_chunk = bool(truncate_chunk)   # openpi-style: use the first H of a longer chunk
        self.max_reply_bytes = int(max_reply_bytes)
        self._name = name
        self._ws = None
        self.server_metadata: dict | None = None
        self.metadata: PolicyMetadata | None = None
        self._episode: tuple[str, int] | None = None
        self._acted = False                 # an act happened since the last reset
        self._connected_once = False
        self.reset_stats()
        self._with_retries(lambda: None, retry_safe=lambda: True)   # connect, read metadata

    # ---- Policy interface ------------------------------------------------------------------
    def reset(self, task: str, seed: int) -> None:
        """Start an episode; on our servers the per-connection policy is reset remotely."""
        self._episode = (str(task), int(seed))
        self._acted = False
        if self._ulap:
            self._with_retries(self._send_reset, retry_safe=lambda: True, replay_reset=False)

    def act(self, observation: dict) -> np.ndarray:
        """Send the observation (wire keys), return the chunk [H, Da] float32."""
        start = time.perf_counter()
        frame = wire.encode(wire.to_wire(observation, extras=self._ulap))
        limit = self.server_metadata.get("max_request_bytes")
        if isinstance(limit, int) and len(frame) > limit:
            raise RemoteError(f"{self.url}: request of {len(frame)} bytes exceeds the server's "
                              f"max_request_bytes={limit}")
        reply = self._with_retries(lambda: self._roundtrip(frame),
                                   retry_safe=lambda: not (self._ulap and self._acted))
        self._acted = True
        chunk = self._parse_actions(reply)
        self._rtt_ms.append((time.perf_counter() - start) * 1000.0)
        timing = reply.get("server_timing")
        if isinstance(timing, dict) and isinstance(timing.get("infer_ms"), (int, float)):
            self._infer_ms.append(float(timing["infer_ms"]))
        return chunk

    # ---- stats -----------------------------------------------------------------------------
    @property
    def stats(self) -> dict:
        """Calls and round-trip times of `act` (ms, encode + network + decode) since reset_stats."""
        rtt = np.asarray(self._rtt_ms, dtype=np.float64)
        pct = (lambda q: float(np.percentile(rtt, q))) if rtt.size else (lambda q: 0.0)
        return {"calls": int(rtt.size), "total_ms": float(rtt.sum()),
                "mean_ms": float(rtt.mean()) if rtt.size else 0.0,
                "p50_ms": pct(50), "p90_ms": pct(90),
                "server_infer_ms_mean": float(np.mean(self._infer_ms)) if self._infer_ms else 0.0,
                "retries": self._retries, "reconnects": self._reconnects}

    def reset_stats(self) -> None:
        self._rtt_ms: list[float] = []
        self._infer_ms: list[float] = []
        self._retries = 0
        self._reconnects = 0

    def close(self) -> None:
        self._drop()

    def __enter__(self) -> "RemotePolicy":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- connection ------------------------------------------------------------------------
    @property
    def _ulap(self) -> bool:
        return bool(self.server_metadata and self.server_metadata.get("ulap_reset") is True)

    def _drop(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            try:
                ws.close()
            except Exception:
                pass

    def _connect(self) -> None:
        try:
            ws = connect(self.url, open_timeout=self.connect_timeout, close_timeout=1.0,
                         compression=None, max_size=self.max_reply_bytes, **_CONNECT_KW)
        except Exception as exc:   # refused, DNS, handshake, timeout: all connection-level
            raise _ConnectFailed(f"cannot connect to {self.url}: {one_line(exc)}") from None
        try:
            first = ws.recv(timeout=self.connect_timeout)
        except TimeoutError:
            ws.close()
            raise _ConnectFailed(f"{self.url}: no metadata within connect_timeout="
                                      f"{self.connect_timeout} s") from None
        except websockets.ConnectionClosed as exc:
            raise _ConnectFailed(f"{self.url}: closed before sending metadata "
                                      f"({one_line(exc)})") from None
        if not isinstance(first, str):
            try:
                meta = wire.decode(first)
            except wire.WireError as exc:
                ws.close()
                raise InfrastructureError(f"{self.url}: malformed metadata frame ({exc})") from None
            error = meta.get("error") if isinstance(meta, dict) and "name" not in meta else None
        else:   # servers that answer a refused connection with a text frame
            meta, error = None, first
        if error is not None:
            code = _close_code(ws)
            if code == 1013:
                raise _ConnectFailed(f"{self.url}: {str(error).strip()[:400]}")
            raise RemoteError(f"{self.url}: {str(error).strip()[:400]}")
        try:
            self._adopt_metadata(meta)
        except RemoteMismatchError:
            ws.close()
            raise
        self._reconnects += int(self._connected_once)
        self._connected_once = True
        self._ws = ws

    def _adopt_metadata(self, meta: dict) -> None:
        if self.server_metadata is not None:   # reconnect: must be the same policy
            keys = ("name", "chunk_length", "action_dim", "ulap_reset")
            if any(meta.get(k) != self.server_metadata.get(k) for k in keys):
                raise RemoteMismatchError(f"{self.url}: server metadata changed on reconnect")
            return
        self.metadata = self._metadata_from(meta)
        self.server_metadata = meta

    def _metadata_from(self, meta: dict) -> PolicyMetadata:
        want_h, want_d = self.expected_chunk_length, self.expected_action_dim
        got_h, got_d = meta.get("chunk_length"), meta.get("action_dim")
        if got_d is not None and got_d != want_d:
            raise RemoteMismatchError(f"{self.url}: server action_dim={got_d}, expected {want_d}")
        if got_h is not None and want_h is not None and got_h != want_h \
                and not (self.truncate_chunk and got_h > want_h):
            raise RemoteMismatchError(f"{self.url}: server chunk_length={got_h}, "
                                      f"expected {want_h}")
        h = want_h if want_h is not None else got_h
        if not isinstance(h, int) or h < 1:
            raise RemoteMismatchError(f"{self.url}: server metadata has no chunk_length; "
                                      f"pass expected_chunk_length")
        low, high = meta.get("action_low"), meta.get("action_high")
        bounds = {}
        if isinstance(low, list) and isinstance(high, list) and len(low) == len(high) == want_d:
            bounds = {"action_low": tuple(map(float, low)), "action_high": tuple(map(float, high))}
        elif want_d != 7:
            bounds = {"action_low": (-1.0,) * want_d, "action_high": (1.0,) * want_d}
        name = self._name or f"remote:{meta.get('name', 'openpi')}"
        return PolicyMetadata(name=name, chunk_length=h, action_dim=want_d,
                              needs_images=bool(meta.get("needs_images", True)),
                              extra={"url": self.url, "ulap_server": meta.get("ulap_reset") is True},
                              **bounds)

    def _with_retries(self, call, retry_safe, replay_reset: bool = True):
        """Run `call` on a live connection; reconnect and retry connection-level failures."""
        attempt = 0
        while True:
            try:
                if self._ws is None:
                    if self._connected_once and not retry_safe():
                        raise InfrastructureError(
                            f"{self.url}: connection closed mid-episode; the server's episode "
                            f"state is gone (call reset)")
                    self._connect()
                    if replay_reset and self._ulap and self._episode is not None \
                            and not self._acted:
                        self._send_reset()   # replay: the new connection has a fresh policy
                return call()
            except TimeoutError:
                self._drop()
                raise InfrastructureError(f"{self.url}: no reply within call_timeout="
                                          f"{self.call_timeout} s") from None
            except websockets.ConnectionClosed as exc:
                self._drop()
                if exc.rcvd is not None and exc.rcvd.code == 1009:
                    raise RemoteError(f"{self.url}: server refused the request: frame too big "
                                      f"(close 1009)") from None
                error = f"{self.url}: connection lost ({one_line(exc)})"
            except OSError as exc:
                self._drop()
                error = f"{self.url}: connection lost ({one_line(exc)})"
            except _ConnectFailed as exc:
                self._drop()
                error = str(exc)
            if attempt >= self.retries or not retry_safe():
                suffix = f" (after {attempt} retries)" if attempt else ""
                raise InfrastructureError(error + suffix) from None
            attempt += 1
            self._retries += 1
            time.sleep(self.retry_backoff_s * attempt)

    def _roundtrip(self, frame: bytes) -> dict:
        self._ws.send(frame)
        reply = self._ws.recv(timeout=self.call_timeout)
        if isinstance(reply, str):
            text = f"{self.url}: {reply.strip().splitlines()[0][:400] if reply.strip() else 'error'}"
            code = _close_code(self._ws)   # 1013 try again later / 1014 bad gateway: infrastructure
            self._drop()
            raise (InfrastructureError if code in (1013, 1014) else RemoteError)(text)
        try:
            msg = wire.decode(reply)
        except wire.WireError as exc:
            self._drop()
            raise InfrastructureError(f"{self.url}: malformed reply ({exc})") from None
        return msg

    def _send_reset(self) -> None:
        task, seed = self._episode
        reply = self._roundtrip(wire.encode({wire.RESET_KEY: {"task": task, "seed": seed}}))
        if reply.get("reset") is not True:
            self._drop()
            raise InfrastructureError(f"{self.url}: malformed reply to reset: {reply!r:.200}")

    def _parse_actions(self, reply: dict) -> np.ndarray:
        actions = reply.get("actions")
        if not isinstance(actions, np.ndarray):
            self._drop()
            raise InfrastructureError(f"{self.url}: malformed reply: no 'actions' array")
        h, d = self.metadata.chunk_length, self.metadata.action_dim
        if actions.ndim != 2 or actions.shape[1] != d or actions.shape[0] < h \
                or (actions.shape[0] > h and not self.truncate_chunk):
            raise RemoteMismatchError(f"{self.url}: server actions have shape {actions.shape}, "
                                      f"expected ({h}, {d})")
        if actions.dtype.kind != "f":
            raise RemoteMismatchError(f"{self.url}: server actions have dtype {actions.dtype}, "
                                      f"expected float")
        chunk = np.ascontiguousarray(actions[:h], dtype=np.float32)
        if not np.all(np.isfinite(chunk)):
            raise RemoteMismatchError(f"{self.url}: server actions contain NaN or inf")
        return chunk


def _close_code(ws) -> int | None:
    """Wait briefly for the server's close frame after an error text; return its code."""
    try:
        ws.recv(timeout=2.0)
    except websockets.ConnectionClosed as exc:
        return exc.rcvd.code if exc.rcvd is not None else None
    except Exception:
        pass
    ws.close()
    return None
