"""`replay` stage: offline comparison of adaptive routing signals against fixed scheduling on the
held-out test episodes, with the exact oracle bound (paper App. D; oracle: beyond the paper)."""
from __future__ import annotations

import math

from safetensors.numpy import load_file

from ulap.analysis.offline.oracle import silence_highs_banner
from ulap.analysis.offline.replay import fit_signal_cdfs, replay_compare
from ulap.analysis.offline.trajectories import trajectory
from ulap.io.episodes import read_episode
from ulap.io.tables import COLLECT_EPISODES, FEATURES, REPLAY, REPLAY_DETAILS
from ulap.jobs.envs import action_layout
from ulap.jobs.evaluate import risk_model
from ulap.training.artifact import TrainInfo
from ulap.training.checkpoint import load_member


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
    member = load_member(train.path / "members" / "0")
    ctx.require("embedding-risk bank trained", "risk.json" in train.files,
                "train has no embedding-risk bank (no validation episodes): raise collect.attempts")
    risk = risk_model(str(train.path))
    part = info.partitions[0]
    episodes = {r["init_id"]: r for r in COLLECT_EPISODES.read(col.file("episodes.csv"))}
    sets = {"test": [], "val": []}
    for row in FEATURES.read(feats.file("features.csv")):
        split = "test" if row["init_id"] in part["test"] else "val" if row["init_id"] in part["val"] else None
        overridden = row["task"] in ctx.params["benchmark"]["exec_horizon"]  # decisions not every H steps
        if split is None or overridden or row["task"] not in risk.train:
            continue
        arrays = load_file(str(feats.file(row["file"])))
        actions = read_episode(col.file(episodes[row["init_id"]]["file"]), images=False)["actions"]
        bench = ctx.params["benchmark"]["name"]
        layout = None if bench == "robosuite" else action_layout(bench, row["task"])  # None: robosuite's layout
        traj = trajectory(arrays, actions, row["task"], info.task_index(row["task"]), H, member, risk,
                          row["init_id"], layout=layout)
        if traj is not None:
            sets[split].append(traj)
    ctx.require("test trajectories", bool(sets["test"]) and bool(sets["val"]),
                f"need test and validation trajectories with >= 2 decisions, got {len(sets['test'])} and "
                f"{len(sets['val'])}")
    silence_highs_banner()
    cdfs = fit_signal_cdfs(sets["val"])
    table, details = replay_compare(sets["test"], cdfs, member.stats.action_mean, member.stats.action_std,
                                    fractions=p["fractions"], oracle=p["oracle"])
    REPLAY.write(ctx.output("replay.csv"), table)
    REPLAY_DETAILS.write(ctx.output("replay_details.csv"), details)
    # each signal's mean row is the equal-weight mean over tasks and fractions of the detail rows
    for name in {r["signal"] for r in table}:
        vals = [d["rmse_reduction_pct"] for d in details if d["signal"] == name and not math.isnan(d["rmse_reduction_pct"])]
        mean = next(r["rmse_reduction_pct"] for r in table if r["signal"] == name and r["fraction"] == "mean")
        if vals:
            ctx.check(f"{name} mean over tasks and fractions", sum(vals) / len(vals), mean, tol=1e-9)
    ctx.count("test_trajectories", len(sets["test"]))
    ctx.count("val_trajectories", len(sets["val"]))
    for r in table:
        if r["fraction"] == "mean":
            ctx.count(f"mean_rmse_reduction_pct/{r['signal']}", r["rmse_reduction_pct"])
