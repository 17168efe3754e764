"""`ulap serve --policy NAME [--host 127.0.0.1] [--port P] [--chunk-length H] [--checkpoint DIR]`.

NAME is a registered policy (`ulap.policies.registry.make_policy(NAME, **kw)`, imported lazily),
`learned` (the `base` stage's learned base policy in `--checkpoint DIR`, ulap/learned/serve.py), or
`module:callable` for a user's own Policy factory. Loopback by default (the protocol has no
authentication). Prints the bound URL on stderr, serves until SIGINT/SIGTERM, exits 0.
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from typing import Callable

from ulap.deploy.allocator import single_arena
from ulap.policies.registry import make_policy
from ulap.remote.server import DEFAULT_MAX_REQUEST_BYTES, PolicyServer, one_line

_LOOPBACK = ("127.0.0.1", "localhost", "::1")
# Served names whose factory lives outside ulap.policies (its registry cannot import them: they import
# ulap.policies themselves); resolved as `module:callable`, so torch loads only when they are served.
NAMED = {"learned": "ulap.learned.serve:learned_base_policy"}


def _registry_make_policy(name: str, **kw):
    return make_policy(name, **kw)


def resolve_factory(name: str, kwargs: dict,
                    make_policy: Callable[..., object] | None = None) -> Callable[[], object]:
    """A zero-argument factory for policy NAME (`module:callable`, a NAMED one or a registry name)."""
    name = NAMED.get(name, name)
    if ":" in name:
        module, _, attr = name.partition(":")
        try:
            fn = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            raise ValueError(f"--policy {name}: cannot import ({one_line(exc)})") from None
    else:
        make = make_policy or _registry_make_policy
        return lambda: make(name, **kwargs)
    return lambda: fn(**kwargs)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ulap serve", description="Serve a policy over the openpi "
                                "websocket protocol.")
    p.add_argument("--policy", required=True, help="registered policy name or module:callable")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback)")
    p.add_argument("--port", type=int, default=8000, help="port (0 = any free port)")
    p.add_argument("--chunk-length", type=int, default=None, help="H, passed to the policy")
    p.add_argument("--checkpoint", default=None, help="checkpoint directory, passed to the policy "
                   "(--policy learned: the `base` stage's artifact holding base.json)")
    p.add_argument("--max-request-bytes", type=int, default=DEFAULT_MAX_REQUEST_BYTES)
    p.add_argument("--max-workers", type=int, default=4, help="concurrent inferences")
    return p


def cli_main(argv: list[str] | None = None, *, make_policy: Callable[..., object] | None = None,
             stop_event: threading.Event | None = None,
             on_ready: Callable[[str], None] | None = None) -> int:
    """Entry point; `make_policy(name, **kw)` replaces the registry (tests), `stop_event` and
    `on_ready(url)` let a caller on another thread drive it. Without `stop_event` the process is the
    CLI's own, and its request threads are served from the main heap (ulap/deploy/allocator.py)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    kwargs = {} if args.chunk_length is None else {"chunk_length": args.chunk_length}
    if args.checkpoint is not None:
        kwargs["checkpoint"] = args.checkpoint
    if args.host not in _LOOPBACK:
        print(f"ulap serve: warning: binding {args.host} exposes the policy without "
              f"authentication", file=sys.stderr)
    if stop_event is None:   # the process is the CLI's own: its request threads share the main heap
        single_arena()
    stop = stop_event or threading.Event()
    try:
        factory = resolve_factory(args.policy, kwargs, make_policy)
        server = PolicyServer(factory, args.host, args.port,
                              max_request_bytes=args.max_request_bytes,
                              max_workers=args.max_workers).start()
    except Exception as exc:   # bad name, bad kwargs, port in use: one line, not a traceback
        print(f"ulap serve: error: {one_line(exc)}", file=sys.stderr)
        return 2
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        print(f"ulap serve: {args.policy} at {server.url} (health: "
              f"{server.url.replace('ws://', 'http://')}/healthz)", file=sys.stderr, flush=True)
        if on_ready is not None:
            on_ready(server.url)
        while not stop.wait(0.5):
            pass
    finally:
        server.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("ulap serve: stopped", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(cli_main(sys.argv[1:]))
