"""GR00T policy servers as a `Policy` (`GrootPolicy`), and a GR00T-protocol server for any Policy
(`GrootServer`), both over ZeroMQ REQ/REP; the protocol and the key mapping are in groot_wire.py.

Policy specs (ulap/collection.py `build_policy`): `groot:tcp://HOST:PORT[?mapping=NAME|FILE&codec=..
&layout=auto|nested|flat|n1.5&probe=0|1&timeout=S&token=T]` talks to a GR00T server;
`served-groot:NAME[?layout=..&codec=..]` serves registered policy NAME from a loopback GrootServer
thread of this process in that layout and codec and talks to it over the wire (like `served:NAME`).

Observation layout (groot_wire.py `LAYOUTS`), settled at connect, never at the first get_action:
- our server names its layout in its ping extension;
- a modality config whose keys carry "video." / "state." / "action." prefixes is an N1.5 server
  (layout "n1.5": get_action's data is the observation itself, no reset endpoint);
- otherwise an N1.6 server, plain ("nested") or sim-wrapped ("flat"), which answer the same
  modality config: one probe get_action with blank frames (mapping `probe_image_size`) and a zero
  state tells them apart (probe=0 skips it and trusts the layout asked for, "nested" for auto).
A layout asked for (URL `layout=`, or the mapping's `layout`) that the server contradicts fails at
connect in one line naming the layout that works and the option that selects it.

Errors, all one line, the classes RemotePolicy uses (ulap/remote/client.py), so the evaluator
treats both protocols alike:
- `InfrastructureError`: server unreachable, no reply within the timeout (a REQ socket that timed
  out is stuck waiting for its reply, so it is closed and a fresh one connected), a reply that is
  not a protocol message. The evaluator re-runs such an episode.
- `RemoteError`: the server answered {"error": ...}.
- `RemoteMismatchError`: the server's modality config, observation layout or a reply's action
  arrays disagree with the mapping (missing key, wrong horizon, wrong width); the message names
  the field.

Retries (bounded) only when re-sending cannot change the result: a request that never left (the
socket had no peer within the send timeout), and ping / get_modality_config / reset always; a
get_action only for a server without per-episode state, or with no action since the last reset.
A receive timeout is never retried (the server may still be working on it).

Our extension, ignored by GR00T servers: our server's ping reply carries {"ulap": {"protocol",
"metadata", "dims", "layout"}}; a client that sees it sends {"ulap": {"task", "privileged"}} with each
observation (the scripted teachers need simulator state) and reset options {"task", "seed"}; where
the server has no reset endpoint (layout "n1.5") the first observation of an episode carries
{"ulap": {"episode": {"task", "seed"}}} instead.
"""
from __future__ import annotations

import logging
import threading
import time
import urllib.parse
from typing import Callable

import numpy as np
import zmq

from ulap.io.observation import IMAGE, PRIVILEGED, PROMPT, STATE, TASK, WRIST_IMAGE
from ulap.policies.base import Policy, PolicyMetadata, check_chunk
from ulap.policies.registry import make_policy
from ulap.remote import groot_wire as gw
from ulap.remote.client import InfrastructureError, RemoteError, RemoteMismatchError
from ulap.remote.server import one_line

log = logging.getLogger("ulap.remote.groot")

PROTOCOL_VERSION = 1
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
PROBE_PROMPT = "hold still"   # the connect-time probe's instruction (its frames are blank)


def _context() -> zmq.Context:
    return zmq.Context.instance()   # one per process (pyzmq re-creates it after a fork)


class GrootPolicy:
    """A Policy whose `act` is one get_action round trip to a GR00T policy server."""

    def __init__(self, url: str, *, mapping=None, codec: str = "auto", connect_timeout: float = 10.0,
                 call_timeout: float = 30.0, retries: int = 2, retry_backoff_s: float = 0.25,
                 expected_chunk_length: int | None = None, api_token: str | None = None,
                 max_reply_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, name: str | None = None,
                 layout: str | None = None, probe: bool = True):
        if not isinstance(url, str) or not url.startswith("tcp://"):
            raise ValueError(f"GrootPolicy: url must start with tcp://, got {url!r}")
        for field, value in (("connect_timeout", connect_timeout), ("call_timeout", call_timeout)):
            if not value > 0:
                raise ValueError(f"GrootPolicy: {field} must be > 0, got {value}")
        if int(retries) < 0:
            raise ValueError(f"GrootPolicy: retries must be >= 0, got {retries}")
        if codec not in ("auto",) + gw.CODECS:
            raise ValueError(f"GrootPolicy: codec {codec!r}, expected auto or one of {gw.CODECS}")
        if layout is not None and layout not in (gw.AUTO,) + gw.LAYOUTS:
            raise ValueError(f"GrootPolicy: layout {layout!r}, expected auto or one of {gw.LAYOUTS}")
        self.url = url
        self.mapping = gw.load_mapping(mapping)
        self.requested_layout = layout or self.mapping.layout
        self.probe = bool(probe)
        self.layout: str | None = None       # the server's observation layout, settled at connect
        self.codec = codec
        self.connect_timeout, self.call_timeout = float(connect_timeout), float(call_timeout)
        self.retries, self.retry_backoff_s = int(retries), float(retry_backoff_s)
        self.expected_chunk_length = expected_chunk_length
        self.api_token = api_token
        self.max_reply_bytes = int(max_reply_bytes)
        self._name = name
        self._sock: zmq.Socket | None = None
        self.server_info: dict = {}          # our ping extension, {} for a GR00T server
        self.modality_config: dict | None = None
        self.metadata: PolicyMetadata | None = None
        self.horizon: int | None = None      # the server's action horizon
        self._reset_supported = True
        self._episode: tuple[str, int] | None = None
        self._acted = False
        self.reset_stats()
        self._connect()

    # ---- Policy interface ------------------------------------------------------------------
    def reset(self, task: str, seed: int) -> None:
        """Start an episode; the server's `reset` endpoint gets options {"task", "seed"} (a server
        without one, ours, gets them with the next observation)."""
        self._episode = (str(task), int(seed))
        self._acted = False
        if self._reset_supported:
            try:
                self._call("reset", {"options": {"task": str(task), "seed": int(seed)}}, retry_safe=True)
            except RemoteError as exc:
                if "Unknown endpoint" not in str(exc):
                    raise
                self._reset_supported = False   # older servers have no reset endpoint

    def act(self, observation: dict) -> np.ndarray:
        """Send the observation in GR00T keys, return the chunk [H, Da] float32."""
        start = time.perf_counter()
        images = bool(self.metadata.needs_images) or IMAGE in observation
        extras = None
        if self._ulap:
            extras = {"task": str(observation.get(TASK, ""))}
            if isinstance(observation.get(PRIVILEGED), dict):
                extras[PRIVILEGED] = observation[PRIVILEGED]
            if not self._reset_supported and not self._acted and self._episode is not None:
                extras["episode"] = {"task": self._episode[0], "seed": self._episode[1]}
        try:
            obs = self.mapping.observation(observation, images=images, extras=extras, layout=self.layout)
        except ValueError as exc:
            raise RemoteMismatchError(f"{self.url}: {exc}") from None
        reply = self._call("get_action", self.mapping.request_data(obs, self.layout),
                           retry_safe=not (self._ulap and self._acted))
        self._acted = True
        action = self._action_of(reply)
        try:
            chunk = self.mapping.chunk_from(action, self.horizon, self.layout)
        except ValueError as exc:
            raise RemoteMismatchError(f"{self.url}: {exc}") from None
        self._rtt_ms.append((time.perf_counter() - start) * 1000.0)
        return np.ascontiguousarray(chunk[:self.metadata.chunk_length])

    def _action_of(self, reply) -> dict:
        """The action map of a get_action reply: [action, info] (N1.6) or the map alone (N1.5)."""
        action = reply[0] if isinstance(reply, list) and len(reply) == 2 else reply
        if not isinstance(action, dict):
            self._reset_socket()
            raise InfrastructureError(f"{self.url}: malformed get_action reply ({type(reply).__name__})")
        return action

    def ping(self) -> dict:
        reply = self._call("ping", None, retry_safe=True)
        if not isinstance(reply, dict):
            raise InfrastructureError(f"{self.url}: malformed ping reply ({type(reply).__name__})")
        return reply

    # ---- stats / lifecycle -----------------------------------------------------------------
    @property
    def stats(self) -> dict:
        rtt = np.asarray(self._rtt_ms, dtype=np.float64)
        pct = (lambda q: float(np.percentile(rtt, q))) if rtt.size else (lambda q: 0.0)
        return {"calls": int(rtt.size), "total_ms": float(rtt.sum()),
                "mean_ms": float(rtt.mean()) if rtt.size else 0.0, "p50_ms": pct(50), "p90_ms": pct(90),
                "retries": self._retries, "socket_resets": self._resets}

    def reset_stats(self) -> None:
        self._rtt_ms: list[float] = []
        self._retries = 0
        self._resets = 0

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close(linger=0)

    def __enter__(self) -> "GrootPolicy":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- connection ------------------------------------------------------------------------
    @property
    def _ulap(self) -> bool:
        return bool(self.server_info)

    def _open_socket(self) -> None:
        sock = _context().socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.IMMEDIATE, 1)   # a send with no connected peer times out instead of queueing
        sock.setsockopt(zmq.SNDTIMEO, int(self.connect_timeout * 1000))
        sock.setsockopt(zmq.RCVTIMEO, int(self.call_timeout * 1000))
        sock.setsockopt(zmq.MAXMSGSIZE, self.max_reply_bytes)
        sock.connect(self.url)
        self._sock = sock

    def _reset_socket(self) -> None:
        """A REQ socket that missed its reply cannot send again: replace it."""
        self.close()
        self._resets += 1

    def _connect(self) -> None:
        info = self.ping()
        ext = info.get(gw.EXTRA_KEY)
        self.server_info = ext if isinstance(ext, dict) and ext.get("protocol") == PROTOCOL_VERSION else {}
        seen: set = set()
        config = self._call("get_modality_config", None, retry_safe=True, seen=seen)
        if self.codec == "auto":   # answer in the encoding the server itself uses
            self.codec = gw.MSGPACK_NUMPY if seen == {gw.MSGPACK_NUMPY} else gw.NPY
        try:
            self.horizon = self.mapping.check_server(config, self.expected_chunk_length,
                                                     self.server_info.get("dims"))
        except ValueError as exc:
            self.close()
            raise RemoteMismatchError(f"{self.url}: modality mismatch: {exc}") from None
        self.modality_config = config
        try:
            self.layout = self._resolve_layout(config)
        except Exception:
            self.close()
            raise
        if self.layout == gw.N15:   # the N1.5 service has no reset endpoint
            self._reset_supported = False
        self.metadata = self._metadata()

    def _resolve_layout(self, config: dict) -> str:
        """The server's observation layout (module docstring), or a one-line RemoteMismatchError
        naming what contradicts the layout asked for and the option that fixes it."""
        want = self.requested_layout
        announced = self.server_info.get("layout")
        if announced is not None and announced not in gw.LAYOUTS:
            raise RemoteMismatchError(f"{self.url}: layout mismatch: the server announces layout "
                                      f"{announced!r}, expected one of {gw.LAYOUTS}")
        prefixed = gw.config_prefixed(config)
        example = (config["video"].modality_keys or config["state"].modality_keys or ["?"])[0]
        found = announced or (gw.N15 if prefixed else None)
        if found is None and want == gw.N15:
            raise RemoteMismatchError(
                f"{self.url}: layout mismatch: layout 'n1.5' was asked for, but the server's modality "
                f"keys carry no modality prefix ({example!r}), as an Isaac-GR00T N1.6 server's; set "
                f"layout=nested or layout=flat (or auto)")
        if found is not None:
            if want not in (gw.AUTO, found):
                why = (f"the server announces layout {found!r}" if announced else
                       f"the server's modality keys carry modality prefixes ({example!r}), as an "
                       f"Isaac-GR00T N1.5 server's")
                raise RemoteMismatchError(f"{self.url}: layout mismatch: layout {want!r} was asked "
                                          f"for, but {why}; set layout={found} (or auto)")
            return found
        # an N1.6 server: plain and sim-wrapped answer the same modality config
        if not self.probe:
            return gw.NESTED if want == gw.AUTO else want
        order = [gw.NESTED, gw.FLAT] if want == gw.AUTO else [want, gw.FLAT if want == gw.NESTED else gw.NESTED]
        errors: dict[str, str] = {}
        for layout in order:
            try:
                self._probe(layout)
            except RemoteError as exc:
                text = str(exc).removeprefix(f"{self.url}: ")
                errors[layout] = text if len(text) <= 160 else text[:157] + "..."
                continue
            if want in (gw.AUTO, layout):
                return layout
            raise RemoteMismatchError(
                f"{self.url}: layout mismatch: get_action in layout {want!r} failed ({errors[want]}); "
                f"the server takes layout {layout!r}: set layout={layout} (URL option or mapping "
                f"field), or layout=auto")
        raise RemoteMismatchError(
            f"{self.url}: layout mismatch: no observation layout works ("
            + "; ".join(f"{k}: {v}" for k, v in errors.items())
            + "); check the mapping's video / state / language keys")

    def _probe(self, layout: str) -> None:
        """One get_action in `layout` with blank frames and a zero state; RemoteError if the server
        refuses it, RemoteMismatchError if it answers actions of the wrong shape."""
        h, w = self.mapping.probe_image_size
        blank = {IMAGE: np.zeros((h, w, 3), np.uint8), WRIST_IMAGE: np.zeros((h, w, 3), np.uint8),
                 STATE: np.zeros(self.mapping.state_dim, np.float32), PROMPT: PROBE_PROMPT}
        obs = self.mapping.observation(blank, layout=layout)
        reply = self._call("get_action", self.mapping.request_data(obs, layout), retry_safe=True)
        try:
            self.mapping.chunk_from(self._action_of(reply), self.horizon, layout)
        except ValueError as exc:
            raise RemoteMismatchError(f"{self.url}: modality mismatch: connect-time get_action in "
                                      f"layout {layout!r}: {exc}") from None

    def _metadata(self) -> PolicyMetadata:
        m = self.mapping
        served = self.server_info.get("metadata") if isinstance(self.server_info.get("metadata"), dict) else {}
        h = self.expected_chunk_length or self.horizon
        bounds = {}
        if m.action_low is not None:
            bounds = {"action_low": tuple(m.action_low), "action_high": tuple(m.action_high)}
        elif isinstance(served.get("action_low"), list) and len(served["action_low"]) == m.action_dim:
            bounds = {"action_low": tuple(map(float, served["action_low"])),
                      "action_high": tuple(map(float, served["action_high"]))}
        elif m.action_dim != 7:
            bounds = {"action_low": (-1.0,) * m.action_dim, "action_high": (1.0,) * m.action_dim}
        name = self._name or f"groot:{served.get('name', 'gr00t')}"
        return PolicyMetadata(name=name, chunk_length=int(h), action_dim=m.action_dim,
                              needs_images=bool(served.get("needs_images", True)),
                              extra={"url": self.url, "ulap_server": self._ulap, "codec": self.codec,
                                     "layout": self.layout},
                              **bounds)

    def _call(self, endpoint: str, data, *, retry_safe: bool, seen: set | None = None):
        """One request/reply; reconnect and retry when the request provably never left."""
        request: dict = {"endpoint": endpoint}
        if data is not None:
            request["data"] = data
        if self.api_token:
            request["api_token"] = self.api_token
        try:
            frame = gw.encode(request, self.codec if self.codec != "auto" else gw.NPY)
        except gw.GrootWireError as exc:
            raise RemoteMismatchError(f"{self.url}: {exc}") from None
        attempt = 0
        while True:
            if self._sock is None:
                self._open_socket()
            try:
                self._sock.send(frame)
            except zmq.Again:   # nothing connected within the send timeout: the request never left
                self._reset_socket()
                error = f"{self.url}: server unreachable (no connection within {self.connect_timeout} s)"
                if not retry_safe:
                    raise InfrastructureError(error + "; mid-episode, the server's episode state may be "
                                              "gone (call reset)") from None
                if attempt >= self.retries:
                    raise InfrastructureError(error + (f" (after {attempt} retries)" if attempt else "")) \
                        from None
                attempt += 1
                self._retries += 1
                time.sleep(self.retry_backoff_s * attempt)
                continue
            except zmq.ZMQError as exc:
                self._reset_socket()
                raise InfrastructureError(f"{self.url}: send failed ({one_line(exc)})") from None
            break
        try:
            reply = self._sock.recv()
        except zmq.Again:
            self._reset_socket()
            raise InfrastructureError(f"{self.url}: no reply to {endpoint} within call_timeout="
                                      f"{self.call_timeout} s") from None
        except zmq.ZMQError as exc:
            self._reset_socket()
            raise InfrastructureError(f"{self.url}: receive failed ({one_line(exc)})") from None
        if reply == b"ERROR":
            raise RemoteError(f"{self.url}: server error (raw ERROR reply to {endpoint})")
        try:
            msg = gw.decode(reply, seen)
        except gw.GrootWireError as exc:
            raise InfrastructureError(f"{self.url}: malformed reply to {endpoint} ({exc})") from None
        if isinstance(msg, dict) and "error" in msg:
            text = str(msg["error"]).strip().splitlines()
            raise RemoteError(f"{self.url}: server error: {text[0][:400] if text else 'unknown'}")
        return msg


class GrootServer:
    """Serve one Policy over the GR00T protocol on a background thread (REP socket, one request at a
    time, one policy for all clients, as GR00T's own server); `start()`, `url`, `stop()` or `with`.

    The modality config comes from the mapping and the policy's chunk length. `layout` (default:
    the mapping's, "nested" for auto) is the server kind it stands in for: "nested" (N1.6
    `PolicyServer`), "flat" (N1.6 with the sim policy wrapper) or "n1.5" (N1.5 inference service:
    data = the observation, no reset endpoint, prefixed modality keys, the action map alone as
    reply, unbatched for an unbatched request). get_action answers [action, {"ulap_infer_ms": ms}]
    otherwise. Errors are answered as {"error": one line}; the server keeps serving. A request must
    fit in `max_request_bytes` (ZeroMQ drops larger ones)."""

    def __init__(self, policy_factory: Callable[[], Policy], host: str = "127.0.0.1", port: int = 0, *,
                 mapping=None, codec: str = gw.NPY, api_token: str | None = None, default_seed: int = 0,
                 max_request_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, layout: str | None = None):
        if codec not in gw.CODECS:
            raise ValueError(f"GrootServer: codec {codec!r}, expected one of {gw.CODECS}")
        self.policy_factory = policy_factory
        self.host, self._requested_port = host, int(port)
        self.mapping = gw.load_mapping(mapping)
        self.layout = layout or self.mapping.layout
        if self.layout == gw.AUTO:
            self.layout = gw.NESTED
        if self.layout not in gw.LAYOUTS:
            raise ValueError(f"GrootServer: layout {self.layout!r}, expected one of {gw.LAYOUTS}")
        self.codec, self.api_token, self.default_seed = codec, api_token, int(default_seed)
        self.max_request_bytes = int(max_request_bytes)
        self.port: int | None = None
        self.policy: Policy | None = None
        self.counts = {"requests": 0, "errors": 0, "resets": 0, "actions": 0}
        self._reset_done = False
        self._sock: zmq.Socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def url(self) -> str:
        if self.port is None:
            raise RuntimeError("GrootServer: not started")
        return f"tcp://{self.host}:{self.port}"

    def start(self) -> "GrootServer":
        if self._thread is not None:
            raise RuntimeError("GrootServer: already started")
        policy = self.policy_factory()
        if not isinstance(getattr(policy, "metadata", None), PolicyMetadata):
            raise ValueError("GrootServer: policy_factory must return a Policy")
        if policy.metadata.action_dim != self.mapping.action_dim:
            raise ValueError(f"GrootServer: policy action_dim={policy.metadata.action_dim}, the mapping "
                             f"has action_dim={self.mapping.action_dim}")
        self.policy = policy
        sock = _context().socket(zmq.REP)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, self.max_request_bytes)
        try:
            if self._requested_port:
                sock.bind(f"tcp://{self.host}:{self._requested_port}")
                self.port = self._requested_port
            else:
                self.port = sock.bind_to_random_port(f"tcp://{self.host}")
        except zmq.ZMQError as exc:
            sock.close(linger=0)
            raise RuntimeError(f"GrootServer: cannot bind {self.host}:{self._requested_port}: "
                               f"{one_line(exc)}") from None
        self._sock = sock
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="ulap-groot-server", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop serving and close the socket (clients then time out); idempotent."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout)
        self._thread = None

    def __enter__(self) -> "GrootServer":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        sock = self._sock
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        try:
            while not self._stop.is_set():
                if not poller.poll(50):
                    continue
                frame = sock.recv()
                reply = self._serve(frame)
                sock.send(reply)
                if reply is _KILLED:
                    break
        except zmq.ZMQError as exc:
            log.error("groot server stopped: %s", one_line(exc))
        finally:
            sock.close(linger=0)
            self._sock = None

    def _serve(self, frame: bytes) -> bytes:
        self.counts["requests"] += 1
        try:
            request = gw.decode(frame)
            if not isinstance(request, dict):
                raise ValueError(f"bad request: expected a map, got {type(request).__name__}")
            if self.api_token is not None and request.get("api_token") != self.api_token:
                return gw.encode({"error": "Unauthorized: Invalid API token"}, self.codec)
            endpoint = request.get("endpoint", "get_action")
            data = request.get("data") or {}
            if not isinstance(data, dict):
                raise ValueError(f"bad request: 'data' must be a map, got {type(data).__name__}")
            n15 = self.layout == gw.N15
            if endpoint == "ping":
                result = {"status": "ok", "message": "Server is running",
                          gw.EXTRA_KEY: {"protocol": PROTOCOL_VERSION, "metadata": self.policy.metadata.to_dict(),
                                         "dims": self.mapping.dims(), "layout": self.layout}}
            elif endpoint == "kill":
                self._stop.set()
                return _KILLED
            elif endpoint == "get_modality_config":
                result = self.mapping.modality_config(self.policy.metadata.chunk_length, self.layout)
            elif endpoint == "reset" and not n15:
                result = self._reset(data.get("options"))
            elif endpoint == "get_action":   # N1.5: data is the observation; N1.6: {"observation", "options"}
                result = self._get_action(data if n15 else data.get("observation"))
            else:
                raise ValueError(f"Unknown endpoint: {endpoint}")
            return gw.encode(result, self.codec)
        except Exception as exc:   # answered, as GR00T's server does; the loop keeps serving
            self.counts["errors"] += 1
            log.warning("groot server: %s", one_line(exc))
            return gw.encode({"error": one_line(exc)}, self.codec)

    def _reset(self, options) -> dict:
        if isinstance(options, dict) and isinstance(options.get("task"), str) \
                and isinstance(options.get("seed"), int) and not isinstance(options.get("seed"), bool):
            self.policy.reset(options["task"], int(options["seed"]))
            self._reset_done = True
        else:   # a GR00T client's reset carries no task: reset at the next observation
            self._reset_done = False
        self.counts["resets"] += 1
        return {}

    def _get_action(self, observation):
        meta = self.policy.metadata
        images = bool(meta.needs_images) or _has_video(observation, self.mapping, self.layout)
        obs = self.mapping.from_observation(observation, images=images, layout=self.layout)
        episode = (observation.get(gw.EXTRA_KEY) or {}).get("episode") \
            if isinstance(observation.get(gw.EXTRA_KEY), dict) else None
        if isinstance(episode, dict) and isinstance(episode.get("task"), str) \
                and isinstance(episode.get("seed"), int) and not isinstance(episode.get("seed"), bool):
            self.policy.reset(episode["task"], int(episode["seed"]))   # our client, no reset endpoint
            self._reset_done = True
            self.counts["resets"] += 1
        if not self._reset_done:   # never reset with a task: (task or prompt, default seed)
            self.policy.reset(str(obs.get(TASK) or obs.get(PROMPT) or ""), self.default_seed)
            self._reset_done = True
        start = time.perf_counter()
        chunk = self.policy.act(obs)
        infer_ms = (time.perf_counter() - start) * 1000.0
        chunk = check_chunk(chunk, meta, f"policy {meta.name}")
        if chunk.shape[0] != meta.chunk_length:
            raise ValueError(f"policy {meta.name}: {chunk.shape[0]} actions, expected "
                             f"chunk_length={meta.chunk_length}")
        self.counts["actions"] += 1
        action = self.mapping.action_dict(chunk, self.layout, self.mapping.batched(observation, self.layout))
        if self.layout == gw.N15:   # the N1.5 service answers the action map alone
            return action
        return [action, {"ulap_infer_ms": infer_ms}]


_KILLED = gw.encode({"status": "ok", "message": "Server is shutting down"})


def _has_video(observation, mapping: gw.GrootMapping, layout: str) -> bool:
    if not isinstance(observation, dict):
        return False
    if layout != gw.NESTED:
        return f"video.{mapping.primary_video}" in observation
    return bool(isinstance(observation.get("video"), dict) and observation["video"])


# ---- policy specs ----------------------------------------------------------------------------
_SERVERS: dict = {}   # served-groot:NAME -> one loopback GrootServer per (name, H, layout, codec) per process
SERVED_OPTIONS = ("layout", "codec")   # served-groot options that configure the loopback server


def served_groot_url(name: str, chunk_length: int) -> str:
    """URL of a loopback GrootServer of registered policy NAME (started on first use); NAME may end
    in `?layout=..&codec=..`, the server's layout and codec."""
    name, _, query = name.partition("?")
    opts = {}
    for key, value in _query(f"served-groot:{name}", query):
        if key not in SERVED_OPTIONS:
            raise ValueError(f"served-groot:{name}: unknown server option {key!r} ({', '.join(SERVED_OPTIONS)})")
        opts[key] = value
    layout, codec = opts.get("layout", gw.NESTED), opts.get("codec", gw.NPY)
    if layout not in gw.LAYOUTS:
        raise ValueError(f"served-groot:{name}: layout={layout!r}, expected one of {', '.join(gw.LAYOUTS)}")
    if codec not in gw.CODECS:
        raise ValueError(f"served-groot:{name}: codec={codec!r}, expected one of {', '.join(gw.CODECS)}")
    key = (name, int(chunk_length), layout, codec)
    if key not in _SERVERS:
        make_policy(name, chunk_length=chunk_length)   # unknown name: one-line error before serving
        _SERVERS[key] = GrootServer(lambda: make_policy(name, chunk_length=chunk_length),
                                    layout=layout, codec=codec).start()
    return _SERVERS[key].url


def _query(spec: str, query: str) -> list[tuple[str, str]]:
    try:
        return urllib.parse.parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise ValueError(f"{spec}: options {query!r} are not key=value pairs joined by '&'") from None


def parse_groot_spec(spec: str) -> tuple[str, dict]:
    """`groot:tcp://HOST:PORT[?mapping=..&codec=..&layout=..&probe=0|1&timeout=S&token=T]` ->
    (url, GrootPolicy kwargs)."""
    rest = spec.removeprefix("groot:")
    url, _, query = rest.partition("?")
    kwargs: dict = {}
    for key, value in dict(_query(spec, query)).items():
        if key == "mapping":
            kwargs["mapping"] = value
        elif key == "codec":
            kwargs["codec"] = value
        elif key == "layout":
            if value not in (gw.AUTO,) + gw.LAYOUTS:
                raise ValueError(f"{spec}: layout={value!r}, expected one of auto, {', '.join(gw.LAYOUTS)}")
            kwargs["layout"] = value
        elif key == "probe":
            if value not in ("0", "1"):
                raise ValueError(f"{spec}: probe={value!r}, expected 0 or 1")
            kwargs["probe"] = value == "1"
        elif key == "timeout":
            try:
                kwargs["call_timeout"] = float(value)
            except ValueError:
                raise ValueError(f"{spec}: timeout={value!r} is not a number") from None
        elif key == "token":
            kwargs["api_token"] = value
        else:
            raise ValueError(f"{spec}: unknown option {key!r} (mapping, codec, layout, probe, timeout, "
                             f"token)")
    return url, kwargs


def build_groot_policy(spec: str, chunk_length: int) -> GrootPolicy:
    """`groot:tcp://...` or `served-groot:NAME[?..]` -> a connected GrootPolicy expecting H actions
    (for served-groot, `layout` and `codec` configure the server, the client finds them itself)."""
    if spec.startswith("served-groot:"):
        name, _, query = spec.removeprefix("served-groot:").partition("?")
        pairs = _query(spec, query)
        server = urllib.parse.urlencode([(k, v) for k, v in pairs if k in SERVED_OPTIONS])
        client = urllib.parse.urlencode([(k, v) for k, v in pairs if k not in SERVED_OPTIONS])
        spec = "groot:" + served_groot_url(name + (f"?{server}" if server else ""), chunk_length) \
            + (f"?{client}" if client else "")
    url, kwargs = parse_groot_spec(spec)
    return GrootPolicy(url, expected_chunk_length=chunk_length, **kwargs)
