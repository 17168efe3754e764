"""The chain's base policy ("VLA") as worker jobs build it: the scripted teacher, the `base` stage's learned
base, an openpi websocket server, a GR00T server, or a named policy served on loopback; and the error a
worker retries (a dropped server), as the paper counts only valid trials (§4, App. real robot)."""
from __future__ import annotations

from ulap.jobs.cache import cached
from ulap.jobs.encode import encoder_for
from ulap.jobs.envs import ROBOSUITE, action_dim
from ulap.learned.policy import LearnedBasePolicy
from ulap.learned.train import load_base
from ulap.policies.base import Policy
from ulap.policies.benchmark_teachers import make_teacher
from ulap.policies.registry import make_policy
from ulap.remote.client import InfrastructureError, RemotePolicy
from ulap.remote.groot import build_groot_policy
from ulap.remote.server import PolicyServer

__all__ = ["INFRA_RETRIES", "InfrastructureError", "Policy", "build_policy", "learned_base"]

INFRA_RETRIES = 3  # the paper counts only valid trials after infrastructure failures (§4, App. real robot)


def learned_base(directory: str, chunk_length: int, env) -> LearnedBasePolicy:
    """The `base` stage's learned base policy (ulap/learned), its checkpoint and frozen encoder loaded once
    per process; bound to the env's action layout."""
    ckpt = cached("learned_base", directory, lambda: load_base(directory))
    encoder = encoder_for(ckpt.encoder, ckpt.grid, ckpt.backend, ckpt.theia_path)
    return LearnedBasePolicy(ckpt, encoder, chunk_length, env.action)


def build_policy(spec: str, chunk_length: int, env=None) -> Policy:
    """`teacher` (in process; bound to `env` for non-robosuite benchmarks), `learned:DIR` (the `base`
    stage's learned base in DIR, in process), `remote:ws://HOST:PORT` (an openpi websocket server), or
    `served:NAME` (NAME served on loopback by a background server thread of this process, spoken to
    over the wire)."""
    if spec.startswith("learned:"):
        return learned_base(spec.removeprefix("learned:"), chunk_length, env)
    if spec.startswith(("groot:", "served-groot:")):  # GR00T ZeroMQ servers (ulap/remote/groot.py)
        return build_groot_policy(spec, chunk_length)
    if spec.startswith("served:"):
        name = spec.removeprefix("served:")
        make_policy(name, chunk_length=chunk_length)  # unknown name: one-line error before serving
        server = cached("policy_server", (name, chunk_length),
                        lambda: PolicyServer(lambda: make_policy(name, chunk_length=chunk_length)).start())
        spec = "remote:" + server.url
    if spec.startswith("remote:"):
        return RemotePolicy(spec.removeprefix("remote:"), expected_chunk_length=chunk_length,
                            expected_action_dim=action_dim(env))
    if spec == "teacher" and env is not None and env.benchmark != ROBOSUITE:
        return make_teacher(env, chunk_length)   # the benchmark's chunked teacher, bound to the env
    return make_policy(spec, chunk_length=chunk_length)
