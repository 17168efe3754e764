"""`replay` stage: offline comparison of adaptive routing signals against fixed scheduling on the
held-out test episodes, with the exact oracle bound (paper App. D; oracle: beyond the paper)."""
from __future__ import annotations

import math

from ulap.io.tables import REPLAY, REPLAY_DETAILS
from ulap.jobs.replay import replay_job
from ulap.training.artifact import TrainInfo


def run(ctx):
    p, H = ctx.params["replay"], ctx.params["benchmark"]["chunk_length"]
    train, feats, col = ctx.input("train"), ctx.input("encode"), ctx.input("collect")
    info = TrainInfo.read(train.path)
    if all(t in ctx.params["benchmark"]["exec_horizon"] for t in info.tasks):   # e.g. manifests/latency.toml
        # no task decides every H steps: nothing to replay against the fixed schedule
        REPLAY.write(ctx.output("replay.csv"), [])
        REPLAY_DETAILS.write(ctx.output("replay_details.csv"), [])
        ctx.count("test_trajectories", 0)
        return
    ctx.require("embedding-risk bank trained", "risk.json" in train.files,
                "train has no embedding-risk bank (no validation episodes): raise collect.attempts")
    (res,) = ctx.map(replay_job, [{"train_dir": str(train.path), "feature_dir": str(feats.path),
                                   "collect_dir": str(col.path), "benchmark": ctx.params["benchmark"]["name"],
                                   "chunk_length": H, "exec_horizon": dict(ctx.params["benchmark"]["exec_horizon"]),
                                   "fractions": list(p["fractions"]), "oracle": p["oracle"]}], desc="replay")
    ctx.require("test trajectories", res["table"] is not None,
                f"need test and validation trajectories with >= 2 decisions, got {res['test']} and {res['val']}")
    table, details = res["table"], res["details"]
    REPLAY.write(ctx.output("replay.csv"), table)
    REPLAY_DETAILS.write(ctx.output("replay_details.csv"), details)
    # each signal's mean row is the equal-weight mean over tasks and fractions of the detail rows
    for name in {r["signal"] for r in table}:
        vals = [d["rmse_reduction_pct"] for d in details if d["signal"] == name and not math.isnan(d["rmse_reduction_pct"])]
        mean = next(r["rmse_reduction_pct"] for r in table if r["signal"] == name and r["fraction"] == "mean")
        if vals:
            ctx.check(f"{name} mean over tasks and fractions", sum(vals) / len(vals), mean, tol=1e-9)
    ctx.count("test_trajectories", res["test"])
    ctx.count("val_trajectories", res["val"])
    for r in table:
        if r["fraction"] == "mean":
            ctx.count(f"mean_rmse_reduction_pct/{r['signal']}", r["rmse_reduction_pct"])
