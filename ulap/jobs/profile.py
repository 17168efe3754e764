"""This machine's own per-call latencies (App. B: warm-up calls, then timed blocks; mean, p50, p90):
the local path (encode current views once, K predictors, average), the base policy's `act` and, with an
ACT checkpoint (item["act_dir"]), ACT's local path.
The env is rebuilt from the initial-state record (any benchmark, ulap/sim/initial_states.py)."""
from __future__ import annotations

import numpy as np

from ulap.analysis.costs import profile_latency
from ulap.baselines.act.controller import ACTController, view_featurizer
from ulap.baselines.act.train import ACTPolicy, load_act
from ulap.io.observation import IMAGE, STATE, WRIST_IMAGE
from ulap.jobs.cache import release_free
from ulap.jobs.policies import build_policy
from ulap.jobs.encode import encoder_for
from ulap.jobs.evaluate import local_predictor
from ulap.sim.initial_states import env_from_record


def _act_controller(item: dict, env, policy) -> ACTController:
    """The ACT controller evaluate builds, on the encode stage's frame encoder (item["encoder"])."""
    enc, lay = item["encoder"], env.action
    act = ACTPolicy(load_act(item["act_dir"]), item["threads"])
    return ACTController(policy, act, view_featurizer(encoder_for(enc["name"], enc["grid"], enc["backend"],
                                                                  enc.get("theia_path", ""))),
                         "1.0", item["task_index"], lay.low, lay.high, lay.gripper, gripper_bounds=(lay.low, lay.high))


def measure(item: dict) -> dict:
    rec = item["init"]
    env, obs = env_from_record(rec, item["camera_size"])
    release_free()   # the scene build's freed scratch does not stay under what follows (ulap/jobs/cache.py)
    try:
        policy = build_policy(item["policy"], item["chunk_length"], env)
        policy.reset(rec["task"], int(rec["seed"]))
        hist = np.zeros((item.get("history_length", item["chunk_length"]), env.action.dim), np.float32)
        out = {"vla": profile_latency(lambda: policy.act(obs), **item["timing"])}
        for members in item["members"]:
            local = local_predictor(item["train_dir"], members, item["backend"], item["threads"], env.action)
            views = [obs[IMAGE], obs[WRIST_IMAGE]]
            out[f"ulap_{members}"] = profile_latency(
                lambda: local.predict(views, obs[STATE], hist, item["task_index"]), **item["timing"])
        if item.get("act_dir"):   # ACT's local path: encode the current views, one z = 0 pass (paper App. B)
            act = _act_controller(item, env, policy)
            out["act"] = profile_latency(lambda: act.local_chunk(obs), **item["timing"])
        return {k: {m: float(v[m]) for m in ("mean", "p50", "p90", "n")} for k, v in out.items()}
    finally:
        env.close()
