"""Fault handling of the remote policy path: every fault leaves the server
serving other clients, and the client raises a one-line error of the right class.

Loopback only, port 0; servers (threads or subprocesses) are stopped at the end of each test.
"""
import os
import re
import selectors
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import websockets
from websockets.sync.client import connect

from ulap.remote import wire
from ulap.remote.client import InfrastructureError, RemoteError, RemotePolicy
from ulap.remote.dummy import DummyPolicy, make_dummy
from ulap.remote.server import PolicyServer

ROOT = Path(__file__).resolve().parents[3]


def obs(i=0, **extra):
    rng = np.random.default_rng(i)
    return {"agentview_image": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
            "state": rng.normal(size=8).astype(np.float32), "prompt": "p", "task": "lift", **extra}


def assert_one_line(exc_info):
    text = str(exc_info.value)
    assert text and "\n" not in text and len(text) < 600


def assert_still_serving(server):
    with RemotePolicy(server.url, retries=0) as pol:
        pol.reset("lift", 7)
        want = DummyPolicy()
        want.reset("lift", 7)
        assert np.array_equal(pol.act(obs(5)), want.act(obs(5)))


def raw_exchange(url, frame):
    """Send one frame on a fresh raw connection; return (reply, close code)."""
    with connect(url, compression=None, proxy=None, max_size=None, open_timeout=5) as ws:
        ws.recv(timeout=5)   # metadata
        ws.send(frame)
        reply = None
        try:
            reply = ws.recv(timeout=5)
            ws.recv(timeout=5)
        except websockets.ConnectionClosed as exc:
            return reply, exc.rcvd.code if exc.rcvd else None
    return reply, None


@pytest.fixture
def server():
    with PolicyServer(make_dummy, max_request_bytes=64 * 1024, max_workers=4) as srv:
        yield srv


# ---- server killed mid-episode (separate process) --------------------------------------------
def start_cli_server():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "ulap.cli.serve", "--policy",
                             "ulap.remote.dummy:make_dummy", "--port", "0"], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sel = selectors.DefaultSelector()
    sel.register(proc.stderr, selectors.EVENT_READ)
    deadline, seen = time.monotonic() + 30, ""
    while time.monotonic() < deadline:
        if sel.select(timeout=0.5):
            line = proc.stderr.readline()
            seen += line
            match = re.search(r"(ws://127\.0\.0\.1:\d+)", line)
            if match:
                return proc, match.group(1)
            if not line and proc.poll() is not None:
                break
    proc.kill()
    proc.wait(5)
    raise AssertionError(f"server did not start: {seen!r}")


def test_server_killed_mid_episode():
    proc, url = start_cli_server()
    try:
        pol = RemotePolicy(url, retries=2, retry_backoff_s=0.05, connect_timeout=2)
        pol.reset("lift", 1)
        pol.act(obs(0))
        proc.kill()
        proc.wait(5)
        start = time.monotonic()
        with pytest.raises(InfrastructureError) as info:
            pol.act(obs(1))
        assert_one_line(info)
        assert pol.stats["retries"] == 0   # mid-episode: the server's episode state is gone
        with pytest.raises(InfrastructureError, match="after 2 retries") as info:
            pol.reset("lift", 2)   # a reset may retry, but nobody listens any more
        assert_one_line(info)
        assert pol.stats["retries"] == 2 and time.monotonic() - start < 5
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(5)


def test_cli_exits_cleanly_on_sigterm():
    proc, url = start_cli_server()
    try:
        with RemotePolicy(url) as pol:
            pol.reset("lift", 0)
            assert pol.act(obs(0)).shape == (8, 7)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert "stopped" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(5)


def test_unreachable_server_is_infrastructure_error():
    with PolicyServer(make_dummy) as srv:
        url = srv.url
    start = time.monotonic()
    with pytest.raises(InfrastructureError, match="cannot connect.*after 1 retries") as info:
        RemotePolicy(url, retries=1, retry_backoff_s=0.05, connect_timeout=2)
    assert_one_line(info)
    assert time.monotonic() - start < 5


# ---- client disconnect mid-request ------------------------------------------------------------
def test_client_disconnect_mid_request(server):
    ws = connect(server.url, compression=None, proxy=None, legacy=True)
    ws.recv(timeout=5)
    ws.send(wire.encode(wire.to_wire(obs(0, delay_s=0.5))))
    time.sleep(0.05)
    ws.close()   # gone while the policy is still computing its reply
    assert_still_serving(server)
    deadline = time.monotonic() + 5
    while server.counts["active"] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.counts["active"] == 0 and server.counts["policy_errors"] == 0
    assert_still_serving(server)


# ---- malformed, oversized, wrong dtype --------------------------------------------------------
def _tagged(dtype, data, shape):
    return msgpack.packb({"observation/state": {b"__ndarray__": True, b"data": data,
                                                b"dtype": dtype, b"shape": shape}},
                         use_bin_type=True)


@pytest.mark.parametrize("frame, code, needle", [
    (b"\xc1\x00garbage", 1007, "not a valid msgpack"),
    (msgpack.packb([1, 2]), 1007, "must be a map"),
    ("a text frame", 1003, "text frames"),
    (msgpack.packb({"__reset__": {"task": 3}}), 1007, "__reset__"),
    (_tagged("<f4", b"\0" * 5, [2]), 1007, "expected 8"),
    (_tagged("|O", b"\0" * 8, [1]), 1007, "not allowed"),            # object dtype
    (_tagged("<f4,<i4", b"\0" * 8, [1]), 1007, "not allowed"),       # structured dtype
])
def test_bad_request_gets_text_and_close(server, frame, code, needle):
    reply, got_code = raw_exchange(server.url, frame)
    assert isinstance(reply, str) and reply.startswith("bad request:") and needle in reply
    assert "\n" not in reply and got_code == code
    assert server.counts["bad_requests"] == 1
    assert_still_serving(server)


def test_oversized_frame(server):
    big = {"observation/image": np.zeros(100_000, np.uint8)}
    reply, code = raw_exchange(server.url, wire.encode(big))
    assert code == 1009 and reply is None   # websockets enforces max_request_bytes
    assert_still_serving(server)
    with RemotePolicy(server.url) as pol:
        pol.reset("lift", 0)
        with pytest.raises(RemoteError, match="max_request_bytes=65536") as info:
            pol.act({"agentview_image": np.zeros((200, 200, 3), np.uint8)})   # checked locally
        assert_one_line(info)
        pol.server_metadata.pop("max_request_bytes")   # as if the server did not advertise it
        with pytest.raises(RemoteError, match="too big") as info:
            pol.act({"agentview_image": np.zeros((200, 200, 3), np.uint8)})
        assert_one_line(info)
        assert pol.stats["retries"] == 0
    assert_still_serving(server)


def test_wrong_dtype_refused_before_sending(server):
    with RemotePolicy(server.url) as pol:
        pol.reset("lift", 0)
        with pytest.raises(wire.WireError, match="not allowed") as info:
            pol.act({**obs(0), "state": np.array([object()] * 8, dtype=object)})
        assert_one_line(info)
        assert pol.act(obs(1)).shape == (8, 7)   # nothing was sent: the episode goes on
    assert server.counts["bad_requests"] == 0


# ---- policy errors and slow servers -----------------------------------------------------------
def test_policy_error_is_remote_error(server):
    pol = RemotePolicy(server.url)
    try:
        pol.reset("lift", 0)
        pol.act(obs(0))
        with pytest.raises(RemoteError, match="policy error: ValueError: boom") as info:
            pol.act(obs(1, **{"raise": "boom\nsecond line"}))
        assert_one_line(info)
        assert server.counts["policy_errors"] == 1 and pol.stats["retries"] == 0
        assert_still_serving(server)
        with pytest.raises(InfrastructureError, match="mid-episode"):
            pol.act(obs(2))   # never silently continue on a fresh server-side policy
        pol.reset("lift", 0)   # a new episode reconnects
        assert pol.act(obs(0)).shape == (8, 7)
    finally:
        pol.close()


def test_slow_server_past_timeout(server):
    pol = RemotePolicy(server.url, call_timeout=0.3)
    try:
        pol.reset("lift", 4)
        start = time.monotonic()
        with pytest.raises(InfrastructureError, match="call_timeout=0.3") as info:
            pol.act(obs(0, delay_s=1.5))
        assert_one_line(info)
        assert time.monotonic() - start < 1.2
        assert_still_serving(server)   # while the slow inference still runs
        # First act of the episode timed out: reconnect, replay the reset, same result.
        want = DummyPolicy()
        want.reset("lift", 4)
        assert np.array_equal(pol.act(obs(1)), want.act(obs(1)))
        assert pol.stats["reconnects"] == 1 and pol.stats["retries"] == 0
    finally:
        pol.close()


def test_server_busy_is_infrastructure_error():
    with PolicyServer(make_dummy, max_connections=1) as srv:
        with RemotePolicy(srv.url):
            with pytest.raises(InfrastructureError, match="server busy") as info:
                RemotePolicy(srv.url, retries=0)
            assert_one_line(info)
        assert srv.counts["refused"] == 1


def test_server_stop_mid_request_is_fast_and_infrastructure():
    srv = PolicyServer(make_dummy).start()
    pol = RemotePolicy(srv.url, retries=1, retry_backoff_s=0.05)
    errors = []

    def slow_act():
        try:
            pol.act(obs(0, delay_s=1.5))
        except Exception as exc:
            errors.append(exc)

    try:
        pol.reset("lift", 0)
        pol.act(obs(1))
        t = threading.Thread(target=slow_act)
        t.start()
        time.sleep(0.2)
        start = time.monotonic()
        srv.stop()
        assert time.monotonic() - start < 1.0   # does not wait for the running inference
        t.join(5)
        assert len(errors) == 1 and isinstance(errors[0], InfrastructureError)
        assert "1001" in str(errors[0]) and "\n" not in str(errors[0])
    finally:
        srv.stop()
        pol.close()
