"""`ulap proxy`: VLA-ULAP as a transparent openpi policy server in front of a remote VLA.

    ulap proxy --upstream ws://vla-host:8000 --predictor TRAIN_ARTIFACT_DIR --rho 1/2
               [--scheduler fixed|credit] [--executed N] [--port P] [--task ID]

A robot keeps its unchanged openpi client (`WebsocketClientPolicy`) and connects here instead of
to the VLA. Per connection and episode the proxy follows the paper's schedule (§3 "Scheduling and
closed-loop execution": the first decision calls the VLA, then the fixed accumulator spreads the
requested local fraction rho; or App. D's credit scheduler with the embedding risk): at a V
decision it forwards the observation to the upstream VLA (`RemotePolicy`, or `GrootPolicy` for a
`groot:tcp://` upstream) and returns its chunk, at an L decision it answers with the trained ULAP
(ulap.predictor.local_path.LocalPredictor) from the current views, the state and the executed action
history. The decision logic is `ulap.control.controllers.HybridController` itself, so a closed-loop run
through the proxy equals the in-process VLA-ULAP evaluation with the same schedule.

The executed history: the proxy knows every chunk it returned and assumes the client executes the
first `--executed N` actions of each (default: the whole chunk), so before each decision it holds
the last H executed actions, zero-padded at the episode start, as ulap/control/rollout.py builds them.
Every returned chunk is clipped to the upstream's declared action bounds (`check_chunk`, what
the client's actions are in any case) and cut to the common length min(upstream H, ULAP H).

Episode boundaries: a new connection, or our protocol's reset request {"__reset__": {task, seed}}
(openpi's own client has no reset message: its `reset()` sends nothing, so each episode of a plain
openpi client is a new connection). A connection whose first request is an observation is reset
with (its `task`, else `prompt`, seed 0), as ulap/remote/server.py does. The prompt is matched
to a task id of the predictor via the benchmark's instructions; `--task` fixes it.

Errors, forwarded the way openpi's server does (one text frame, then close): an upstream error
(the VLA failed) -> 1011; the upstream dropped or timed out mid-episode -> 1014 (bad gateway); the
upstream unreachable when a client connects -> 1013 (try again later). Our RemotePolicy treats
1013/1014 as infrastructure failures, so the evaluator re-runs the episode.
If the predictor cannot be loaded the proxy serves VLA-only, with a logged warning (see /stats).

HTTP on the same port: `GET /healthz` -> "OK"; `GET /stats` -> JSON with the mode and, per
connection, V and L decision counts, the current episode's schedule, and latency percentiles.
"""
from __future__ import annotations

import argparse
import collections
import http
import itertools
import json
import logging
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ulap.control.conditions import Condition
from ulap.control.controllers import HybridController
from ulap.control.schedulers import format_fraction, parse_fraction
from ulap.deploy.allocator import single_arena
from ulap.io.observation import IMAGE, STATE, WRIST_IMAGE
from ulap.policies.base import PolicyMetadata, check_chunk
from ulap.remote.client import InfrastructureError, RemotePolicy, RemotePolicyError
from ulap.remote.groot import GrootPolicy, parse_groot_spec, served_groot_url
from ulap.remote.server import DEFAULT_MAX_REQUEST_BYTES, PolicyServer, one_line
from ulap.training.artifact import TrainInfo, load_local_predictor, load_risk

log = logging.getLogger("ulap.deploy.proxy")

SCHEDULERS = ("fixed", "credit")
_LOOPBACK = ("127.0.0.1", "localhost", "::1")


class UpstreamError(RuntimeError):
    """The upstream VLA reported an error or answered something unusable: forwarded, close 1011."""
    close_code = 1011


class UpstreamUnavailable(RuntimeError):
    """The upstream dropped, timed out (close 1014, bad gateway) or cannot be reached (1013)."""

    def __init__(self, message: str, close_code: int = 1014):
        super().__init__(message)
        self.close_code = close_code


@dataclass(frozen=True)
class ProxyConfig:
    upstream: str                      # ws://HOST:PORT (openpi) or groot:tcp://HOST:PORT
    predictor: str | None = None       # train artifact dir (train.json, members/K); None: VLA-only
    rho: str = "1/2"
    scheduler: str = "fixed"           # fixed (§3) | credit (App. D)
    executed: int | None = None        # actions the client executes per chunk (default: all)
    members: int | None = None         # ensemble members to use (default: all trained)
    backend: str = "onnx"
    threads: int = 1
    task: str | None = None            # fix the task id (default: from reset / task / prompt)
    chunk_length: int | None = None    # upstream chunk length to expect (default: ULAP's H)
    upstream_timeout: float = 30.0
    upstream_connect_timeout: float = 10.0


# ---- the local predictor, loaded once per proxy ------------------------------------------------
@dataclass
class Predictor:
    local: object
    risk: object | None
    tasks: list
    horizon: int
    members: int
    instructions: dict = field(default_factory=dict)   # task -> instruction (train.json)


def load_predictor(cfg: ProxyConfig) -> Predictor:
    """LocalPredictor (+ risk model for the credit scheduler) from a train artifact directory."""

    parse_fraction(cfg.rho)
    d = Path(cfg.predictor)
    info = TrainInfo.read(d)
    members = int(cfg.members or info.members)
    if not 1 <= members <= info.members:
        raise ValueError(f"--members {members}: the artifact has {info.members}")
    local = load_local_predictor(d, members, cfg.backend, cfg.threads)
    risk = load_risk(d) if cfg.scheduler == "credit" else None
    c = local.ensemble.config
    if c.num_views != 2:
        raise ValueError(f"predictor uses {c.num_views} views; the proxy sends the primary and wrist views")
    return Predictor(local, risk, list(info.tasks), int(c.horizon), members, dict(info.instructions))


# ---- per-connection statistics -----------------------------------------------------------------
def _summary(ms) -> dict:
    a = np.asarray(ms, dtype=np.float64)
    if not a.size:
        return {"n": 0}
    return {"n": int(a.size), "mean_ms": round(float(a.mean()), 3), "p50_ms": round(float(np.percentile(a, 50)), 3),
            "p90_ms": round(float(np.percentile(a, 90)), 3)}


@dataclass
class ConnStats:
    id: int
    opened: float = field(default_factory=time.time)
    open: bool = True
    episodes: int = 0
    decisions: dict = field(default_factory=lambda: {"V": 0, "L": 0})
    schedule: str = ""                 # the current episode's decisions
    task: str = ""
    errors: int = 0
    ms: dict = field(default_factory=lambda: {"V": collections.deque(maxlen=4096),
                                              "L": collections.deque(maxlen=4096)})

    def snapshot(self) -> dict:
        return {"id": self.id, "open": self.open, "episodes": self.episodes, "task": self.task,
                "decisions": dict(self.decisions), "schedule": self.schedule, "errors": self.errors,
                "latency": {s: _summary(v) for s, v in self.ms.items()}}


class ProxyStats:
    """Thread-safe registry (policies update it from worker threads, /stats reads it)."""

    def __init__(self, keep_closed: int = 256):
        self.lock = threading.Lock()
        self.conns: dict[int, ConnStats] = {}
        self._ids = itertools.count(1)
        self.keep_closed = keep_closed

    def new(self) -> ConnStats:
        with self.lock:
            s = ConnStats(next(self._ids))
            self.conns[s.id] = s
            closed = [k for k, v in self.conns.items() if not v.open]
            for k in closed[:max(0, len(closed) - self.keep_closed)]:
                del self.conns[k]
            return s

    def snapshot(self) -> dict:
        with self.lock:
            conns = [c.snapshot() for c in self.conns.values()]
            all_ms = {s: [x for c in self.conns.values() for x in c.ms[s]] for s in ("V", "L")}
        totals = {s: sum(c["decisions"][s] for c in conns) for s in ("V", "L")}
        return {"decisions": totals, "latency": {s: _summary(v) for s, v in all_ms.items()},
                "connections": conns}


# ---- one connection ---------------------------------------------------------------------------
class ProxyPolicy:
    """The Policy PolicyServer gives each connection: an upstream client + a HybridController."""

    def __init__(self, proxy: "ProxyServer"):
        self.proxy = proxy
        self.upstream = proxy.connect_upstream()
        try:
            self.metadata = proxy.client_metadata(self.upstream.metadata)
        except Exception:
            self.upstream.close()
            raise
        self.stats = proxy.stats.new()
        self.ctrl = None
        self.decision = 0
        self.executed: collections.deque = collections.deque(maxlen=proxy.history_length)

    def reset(self, task: str, seed: int) -> None:
        p = self.proxy
        task_id, index = p.resolve_task(task)
        try:
            self.upstream.reset(task_id, int(seed))
        except Exception as exc:
            raise _upstream_failure(exc, p.cfg.upstream) from None
        self.ctrl = HybridController(self.upstream, p.local, p.condition, index, p.risk, task_id)
        self.decision = 0
        self.executed.clear()
        with p.stats.lock:
            self.stats.episodes += 1
            self.stats.schedule = ""
            self.stats.task = task_id

    def act(self, observation: dict) -> np.ndarray:
        p, d = self.proxy, self.decision
        if self.ctrl is None:
            raise RuntimeError("proxy: act before reset")
        # 'L', or None when the credit scheduler decides from the risk: the local path needs the views
        if p.local is not None and self.ctrl.planned_source(d) != "V":
            missing = [k for k in (IMAGE, WRIST_IMAGE, STATE) if k not in observation]
            if missing:
                raise ValueError(f"local decision {d}: the observation lacks {missing} (wire keys "
                                 f"observation/image, observation/wrist_image, observation/state)")
        history = np.zeros((p.history_length, self.metadata.action_dim), dtype=np.float32)
        if self.executed:
            past = np.asarray(self.executed, dtype=np.float32)
            history[p.history_length - len(past):] = past
        start = time.perf_counter()
        try:
            chunk, source = self.ctrl.decide(d, observation, history)
        except RemotePolicyError as exc:
            with p.stats.lock:
                self.stats.errors += 1
            raise _upstream_failure(exc, p.cfg.upstream) from None
        chunk = check_chunk(np.asarray(chunk)[:self.metadata.chunk_length], self.metadata, self.metadata.name)
        ms = (time.perf_counter() - start) * 1000.0
        if chunk.shape[0] < p.executed:
            raise UpstreamError(f"decision {d}: {chunk.shape[0]} actions, fewer than --executed {p.executed}")
        self.executed.extend(chunk[:p.executed])
        self.decision += 1
        with p.stats.lock:
            self.stats.decisions[source] += 1
            self.stats.schedule += source
            self.stats.ms[source].append(ms)
        return chunk

    def close(self) -> None:
        with self.proxy.stats.lock:
            self.stats.open = False
        self.upstream.close()


def _upstream_failure(exc: Exception, url: str) -> Exception:
    if isinstance(exc, InfrastructureError):
        return UpstreamUnavailable(f"upstream {url} unavailable: {exc}", 1014)
    if isinstance(exc, RemotePolicyError):
        return UpstreamError(f"upstream {url}: {exc}")
    return exc


# ---- the server ---------------------------------------------------------------------------------
class ProxyServer(PolicyServer):
    """PolicyServer whose per-connection policy is a ProxyPolicy; adds `GET /stats`."""

    def __init__(self, cfg: ProxyConfig, host: str = "127.0.0.1", port: int = 0, **kwargs):
        if cfg.scheduler not in SCHEDULERS:
            raise ValueError(f"--scheduler {cfg.scheduler!r}: expected one of {SCHEDULERS}")
        if cfg.executed is not None and cfg.executed < 1:
            raise ValueError(f"--executed {cfg.executed}: expected >= 1")
        self.cfg = cfg
        rho = format_fraction(parse_fraction(cfg.rho))
        self.stats = ProxyStats()
        self.local = self.risk = None
        self.tasks: list = []
        self.instructions: dict = {}
        self.predictor_error: str | None = None
        self.members = 0
        if cfg.predictor is None:
            self.predictor_error = "no --predictor given"
        else:
            try:
                pred = load_predictor(cfg)
                self.local, self.risk, self.tasks, self.members = pred.local, pred.risk, pred.tasks, pred.members
                self.instructions = pred.instructions
                self.history_length = pred.horizon
            except Exception as exc:   # degrade to VLA-only (the robot keeps working)
                self.predictor_error = one_line(exc)
        if self.predictor_error is not None:
            log.warning("proxy: serving VLA-only, predictor unavailable: %s", self.predictor_error)
            self.history_length = int(cfg.chunk_length or 1)
        self.mode = "vla_ulap" if self.local is not None else "vla_only"
        kind = cfg.scheduler if self.local is not None else "vla_only"
        family = {"fixed": "single" if self.members == 1 else "ensemble",
                  "credit": "risk" if self.members == 1 else "risk_ensemble"}.get(kind, "vla_only")
        self.condition = Condition(f"proxy_{family}_rho{rho}", family, kind, int(cfg.executed or 0),
                                   rho if self.local is not None else "", self.members)
        self.rho = rho
        self.executed: int = 0           # set from the first upstream's metadata (client_metadata)
        self._meta: PolicyMetadata | None = None
        self._policies_lock = threading.Lock()
        self._policies: list[ProxyPolicy] = []
        super().__init__(self._make_policy, host, port, **kwargs)

    # ---- pieces used by ProxyPolicy ----------------------------------------------------------
    def _make_policy(self) -> ProxyPolicy:
        policy = ProxyPolicy(self)
        with self._policies_lock:
            self._policies = [q for q in self._policies if q.stats.open] + [policy]
        return policy

    def connect_upstream(self):
        spec = self.cfg.upstream.removeprefix("remote:")
        h = self.cfg.chunk_length or (self.history_length if self.local is not None else None)
        try:
            if spec.startswith(("groot:", "served-groot:")):

                if spec.startswith("served-groot:"):
                    spec = "groot:" + served_groot_url(spec.removeprefix("served-groot:"), h or 16)
                url, kw = parse_groot_spec(spec)
                kw.setdefault("call_timeout", self.cfg.upstream_timeout)
                return GrootPolicy(url, expected_chunk_length=h, connect_timeout=self.cfg.upstream_connect_timeout,
                                   **kw)
            if spec.startswith(("ws://", "wss://")):
                return RemotePolicy(spec, expected_chunk_length=h, truncate_chunk=True,
                                    connect_timeout=self.cfg.upstream_connect_timeout,
                                    call_timeout=self.cfg.upstream_timeout)
        except InfrastructureError as exc:
            raise UpstreamUnavailable(f"upstream {self.cfg.upstream} unreachable: {exc}", 1013) from None
        raise ValueError(f"--upstream {self.cfg.upstream!r}: expected ws://HOST:PORT or groot:tcp://HOST:PORT")

    def client_metadata(self, up: PolicyMetadata) -> PolicyMetadata:
        """What clients see: the upstream's metadata, the common chunk length, images when local."""
        h = up.chunk_length if self.local is None else min(up.chunk_length, self.history_length)
        if self.local is not None and up.action_dim != self.local.ensemble.config.action_dim:
            raise ValueError(f"upstream action_dim={up.action_dim}, the predictor's is "
                             f"{self.local.ensemble.config.action_dim}")
        executed = int(self.cfg.executed or h)
        if executed > h:
            raise ValueError(f"--executed {executed}: chunks have only {h} actions")
        extra = {"proxy": {"mode": self.mode, "upstream": self.cfg.upstream, "scheduler": self.condition.kind,
                           "rho": self.rho if self.local is not None else "", "executed": executed,
                           "members": self.members, **({"predictor_error": self.predictor_error}
                                                       if self.predictor_error else {})}}
        meta = PolicyMetadata(name=f"vla-ulap({up.name})", chunk_length=h, action_dim=up.action_dim,
                              action_low=up.action_low, action_high=up.action_high,
                              needs_images=bool(up.needs_images or self.local is not None), extra=extra)
        if self._meta is None:
            self._meta, self.executed = meta, executed
        elif meta != self._meta:
            raise UpstreamError(f"upstream {self.cfg.upstream}: metadata changed ({up.name}, H={up.chunk_length})")
        return self._meta

    def resolve_task(self, name: str) -> tuple[str, int]:
        """(task id, predictor task index) for a reset's task or prompt text."""
        if self.local is None:
            return str(name), 0
        if self.cfg.task is not None:
            name = self.cfg.task
        if name in self.tasks:
            return name, self.tasks.index(name)

        by_prompt = [t for t in self.tasks if self.instructions.get(t) == name]
        if len(by_prompt) == 1:
            return by_prompt[0], self.tasks.index(by_prompt[0])
        if len(self.tasks) == 1:
            return self.tasks[0], 0
        raise ValueError(f"task {name!r:.80} is not one of the predictor's tasks {self.tasks}; pass --task")

    # ---- HTTP and lifecycle ------------------------------------------------------------------
    def stats_snapshot(self) -> dict:
        return {"mode": self.mode, "upstream": self.cfg.upstream, "scheduler": self.condition.kind,
                "rho": self.rho if self.local is not None else "", "executed": self.executed,
                "members": self.members, "predictor_error": self.predictor_error,
                "config": asdict(self.cfg), **self.stats.snapshot()}

    def _process_request(self, connection, request):
        if request.path == "/stats":
            response = connection.respond(http.HTTPStatus.OK, json.dumps(self.stats_snapshot()) + "\n")
            del response.headers["Content-Type"]   # Headers is a multi-dict: replace, not add
            response.headers["Content-Type"] = "application/json"
            return response
        return super()._process_request(connection, request)

    def start(self, timeout: float = 30.0) -> "ProxyServer":
        """Start serving; the first policy (built by PolicyServer to fail fast on a bad upstream or
        configuration) is closed at once: each connection opens its own upstream connection."""
        super().start(timeout)
        with self._spare_lock:
            spare, self._spare = self._spare, None
        if spare is not None:
            spare.close()
            with self.stats.lock:   # the start-up probe is no client connection
                self.stats.conns.pop(spare.stats.id, None)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        super().stop(timeout)
        with self._policies_lock:
            policies, self._policies = self._policies, []
        for policy in policies:   # the spare and any connection still open: close their upstreams
            try:
                policy.close()
            except Exception as exc:   # shutting down: report, keep closing the others
                log.warning("proxy: closing an upstream connection failed: %s", exc)


# ---- CLI ---------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ulap proxy", description="VLA-ULAP as a transparent openpi proxy: "
                                "VLA at scheduled decisions, the trained ULAP at the others.")
    p.add_argument("--upstream", required=True, help="the VLA: ws://HOST:PORT (openpi) or groot:tcp://HOST:PORT")
    p.add_argument("--predictor", default=None, help="train artifact dir (train.json, members/); "
                   "missing or unloadable: VLA-only")
    p.add_argument("--rho", default="1/2", help="requested local fraction, e.g. 1/2 or 0.3")
    p.add_argument("--scheduler", choices=SCHEDULERS, default="fixed")
    p.add_argument("--executed", type=int, default=None, help="actions the client executes per chunk")
    p.add_argument("--members", type=int, default=None, help="ensemble members (default: all)")
    p.add_argument("--backend", choices=("torch", "onnx"), default="onnx")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--task", default=None, help="task id for the predictor (default: from the client)")
    p.add_argument("--chunk-length", type=int, default=None, help="upstream chunk length (default: ULAP's H)")
    p.add_argument("--upstream-timeout", type=float, default=30.0, help="seconds per upstream call")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback)")
    p.add_argument("--port", type=int, default=8000, help="port (0 = any free port)")
    p.add_argument("--max-request-bytes", type=int, default=DEFAULT_MAX_REQUEST_BYTES)
    p.add_argument("--max-workers", type=int, default=4)
    return p


def cli_main(argv: list[str] | None = None, *, stop_event: threading.Event | None = None,
             on_ready=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    logging.basicConfig(level=logging.WARNING, format="ulap proxy: %(levelname)s: %(message)s")
    if stop_event is None:   # the process is the CLI's own: its request threads share the main heap
        single_arena()
    if args.host not in _LOOPBACK:
        print(f"ulap proxy: warning: binding {args.host} exposes the policy without authentication",
              file=sys.stderr)
    cfg = ProxyConfig(upstream=args.upstream, predictor=args.predictor, rho=args.rho, scheduler=args.scheduler,
                      executed=args.executed, members=args.members, backend=args.backend, threads=args.threads,
                      task=args.task, chunk_length=args.chunk_length, upstream_timeout=args.upstream_timeout)
    stop = stop_event or threading.Event()
    try:
        server = ProxyServer(cfg, args.host, args.port, max_request_bytes=args.max_request_bytes,
                             max_workers=args.max_workers).start()
    except Exception as exc:   # bad rho, upstream unreachable, port in use: one line
        print(f"ulap proxy: error: {one_line(exc)}", file=sys.stderr)
        return 2
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        http_url = server.url.replace("ws://", "http://")
        what = (f"rho {server.rho}, {server.condition.kind} scheduler, {server.members} member(s), "
                f"{server.executed} executed per chunk" if server.mode == "vla_ulap" else "VLA-only")
        print(f"ulap proxy: {cfg.upstream} via {server.url} ({what}; stats: {http_url}/stats)",
              file=sys.stderr, flush=True)
        if on_ready is not None:
            on_ready(server)
        while not stop.wait(0.5):
            pass
    finally:
        server.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("ulap proxy: stopped", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(cli_main(sys.argv[1:]))
