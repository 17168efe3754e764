"""Remote policies, the VLA of a chain served out of process.

- openpi's websocket protocol: the wire format (wire.py), `PolicyServer` (server.py; `ulap serve`:
  ulap/cli/serve.py) and the `RemotePolicy` client (client.py);
- Isaac-GR00T's ZeroMQ protocol: its codecs and observation/action mapping (groot_wire.py), the
  `GrootPolicy` client and a `GrootServer` for loopback tests (groot.py);
- a deterministic dummy policy for protocol tests and benchmarks (dummy.py).
"""
