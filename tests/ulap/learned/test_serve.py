"""`ulap serve --policy learned --checkpoint DIR` (ulap/cli/serve.py, ulap/learned/serve.py) serves a
tiny learned base over the openpi websocket protocol: our RemotePolicy client, openpi's own client and
`ulap proxy` (VLA-only, the learned base as its upstream VLA) get exactly the in-process chunks.

Loopback only, port 0. The served policy builds the real frozen encoder named in base.json
(efficientnet-lite0, grid 1) and the action layout from a robosuite env, as a deployment would."""
import threading

import numpy as np
import pytest

from ulap.cli.serve import cli_main
from ulap.deploy.proxy import ProxyConfig, ProxyServer
from ulap.learned.policy import LearnedBasePolicy
from ulap.learned.serve import learned_base_policy
from ulap.learned.train import load_base
from ulap.predictor.encoders import make_encoder
from ulap.remote import wire
from ulap.remote.client import RemotePolicy

from .support import GRID, LAYOUT, make_obs

pytestmark = pytest.mark.slow
H = 16


def in_process(directory, obs_list, task="lift", chunk_length=H):
    ckpt = load_base(directory)
    p = LearnedBasePolicy(ckpt, make_encoder(ckpt.encoder, grid=GRID), chunk_length, LAYOUT)
    p.reset(task, 0)
    return [p.act(o) for o in obs_list]


def serve(directory, check, *extra):
    """Run `ulap serve --policy learned --checkpoint DIR` until `check(url)` returns; re-raise its failure."""
    stop, failure = threading.Event(), []

    def on_ready(url):
        try:
            check(url)
        except BaseException as e:      # surfaced after the server stopped
            failure.append(e)
        finally:
            stop.set()

    rc = cli_main(["--policy", "learned", "--checkpoint", str(directory), "--port", "0", "--chunk-length", str(H),
                   *extra], stop_event=stop, on_ready=on_ready)
    if failure:
        raise failure[0]
    return rc


def test_served_chunks_equal_in_process(mlp_checkpoint, capsys):
    directory = mlp_checkpoint[0]
    obs_list = [make_obs(i) for i in range(3)]
    want = in_process(directory, obs_list)
    seen = {}

    def check(url):
        with RemotePolicy(url, expected_chunk_length=H) as pol:
            assert pol.metadata.chunk_length == H and pol.server_metadata["extra"]["generated"] == 48
            pol.reset("lift", 0)
            seen["remote"] = [pol.act(o) for o in obs_list]
        try:
            from openpi_client.websocket_client_policy import WebsocketClientPolicy
        except ImportError:
            return
        host, port = url.removeprefix("ws://").rsplit(":", 1)
        client = WebsocketClientPolicy(host=host, port=int(port))
        try:
            assert client.get_server_metadata()["name"] == "learned_base"
            seen["openpi"] = [client.infer(wire.to_wire(o))["actions"] for o in obs_list]   # sends `task`
        finally:
            client._ws.close()

    assert serve(directory, check) == 0
    assert "learned at ws://127.0.0.1:" in capsys.readouterr().err
    for name, got in seen.items():
        assert len(got) == len(want)
        for g, w in zip(got, want):
            assert g.dtype == np.float32 and g.shape == (H, 7)
            assert np.array_equal(g, w), name


def test_proxy_in_front_of_the_served_base(mlp_checkpoint):
    """`ulap proxy` without a predictor forwards every decision to the learned base (VLA-only)."""
    directory = mlp_checkpoint[0]
    obs_list = [make_obs(i) for i in range(3)]
    want = in_process(directory, obs_list)
    got = []

    def check(url):
        with ProxyServer(ProxyConfig(upstream=url, predictor=None, backend="torch", threads=1)) as proxy:
            with RemotePolicy(proxy.url, expected_chunk_length=H) as pol:
                pol.reset("lift", 0)
                got.extend(pol.act(o) for o in obs_list)
            conn = [c for c in proxy.stats_snapshot()["connections"] if c["episodes"]][0]
            assert conn["schedule"] == "VVV"

    assert serve(directory, check) == 0
    assert len(got) == 3 and all(np.array_equal(g, w) for g, w in zip(got, want))


def test_factory_shares_one_model_per_checkpoint(mlp_checkpoint):
    a = learned_base_policy(str(mlp_checkpoint[0]), chunk_length=H)
    b = learned_base_policy(str(mlp_checkpoint[0]), chunk_length=H)
    assert a is not b and a.net is b.net and a.featurize is b.featurize
    a.reset("lift", 0)
    assert b.task is None and a.layout == b.layout and a.layout.dim == 7


def test_serve_errors_are_one_line(tmp_path, capsys):
    assert cli_main(["--policy", "learned", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ulap serve: error:") and "--checkpoint" in err and "\n" not in err
    assert cli_main(["--policy", "learned", "--checkpoint", str(tmp_path), "--port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "base.json: missing" in err and "\n" not in err


def test_first_chunk_does_not_depend_on_the_thread_count_before(mlp_checkpoint):
    """The real encoder's numbers depend on torch's thread count; the policy runs it at its own `threads`."""
    import torch

    old = torch.get_num_threads()
    try:
        runs = []
        for before in (2, 1):
            torch.set_num_threads(before)
            runs.append(in_process(mlp_checkpoint[0], [make_obs(7)])[0])
    finally:
        torch.set_num_threads(old)
    assert np.array_equal(runs[0], runs[1])
