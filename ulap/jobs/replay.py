"""The replay job (paper App. D, offline): trajectories of the held-out test and validation episodes
under member 0 and the embedding risk, then the adaptive-signal vs fixed comparison with the oracle
bound. One job per stage, run in a worker: the main process never loads the member or the episodes."""
from __future__ import annotations

from pathlib import Path

from safetensors.numpy import load_file

from ulap.analysis.offline.oracle import silence_highs_banner
from ulap.analysis.offline.replay import fit_signal_cdfs, replay_compare
from ulap.analysis.offline.trajectories import trajectory
from ulap.io.episodes import read_episode
from ulap.io.tables import COLLECT_EPISODES, FEATURES
from ulap.jobs.envs import action_layout
from ulap.jobs.evaluate import risk_model
from ulap.training.artifact import TrainInfo
from ulap.training.checkpoint import load_member


def replay_job(item: dict) -> dict:
    """item: train_dir, feature_dir, collect_dir (artifact folders), benchmark, chunk_length, exec_horizon
    ({task: actions per call}: those tasks are left out), fractions, oracle. Returns the trajectory counts
    and, when both sets have some, the comparison table and its per-task details."""
    train, feats, col = Path(item["train_dir"]), Path(item["feature_dir"]), Path(item["collect_dir"])
    info = TrainInfo.read(train)
    member = load_member(train / "members" / "0")
    risk = risk_model(str(train))
    part = info.partitions[0]
    bench = item["benchmark"]
    episodes = {r["init_id"]: r for r in COLLECT_EPISODES.read(col / "episodes.csv")}
    sets = {"test": [], "val": []}
    for row in FEATURES.read(feats / "features.csv"):
        split = "test" if row["init_id"] in part["test"] else "val" if row["init_id"] in part["val"] else None
        overridden = row["task"] in item["exec_horizon"]   # decisions not every H steps
        if split is None or overridden or row["task"] not in risk.train:
            continue
        arrays = load_file(str(feats / row["file"]))
        actions = read_episode(col / episodes[row["init_id"]]["file"], images=False)["actions"]
        layout = None if bench == "robosuite" else action_layout(bench, row["task"])  # None: robosuite's layout
        traj = trajectory(arrays, actions, row["task"], info.task_index(row["task"]), item["chunk_length"], member,
                          risk, row["init_id"], layout=layout)
        if traj is not None:
            sets[split].append(traj)
    out = {"test": len(sets["test"]), "val": len(sets["val"]), "table": None, "details": None}
    if sets["test"] and sets["val"]:
        silence_highs_banner()
        cdfs = fit_signal_cdfs(sets["val"])
        out["table"], out["details"] = replay_compare(sets["test"], cdfs, member.stats.action_mean,
                                                      member.stats.action_std, fractions=item["fractions"],
                                                      oracle=item["oracle"])
    return out
