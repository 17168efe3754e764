"""`ulap export lerobot ARTIFACT_DIR --out DIR`: a collect or evaluate artifact as a LeRobot v3.0 dataset.

collect: every rollout (successful and failed; `next.success` marks the last frame of a success),
with its episodes.csv row and initial-state record, so `collect.source = "lerobot:DIR"` imports it
back exactly. evaluate: the recorded episodes (recordings/<condition>/*.mcap), each step's action
source (V = VLA, L = ULAP, H = hold) in the `action.source` column and the condition per episode.
"""
from __future__ import annotations

import json
from pathlib import Path

from ulap.cli.common import ToolParser, run_tool
from ulap.io.episodes import read_episode
from ulap.io.lerobot import ExportEpisode, find_ffmpeg, write_dataset
from ulap.io.tables import COLLECT_EPISODES
from ulap.sim.robosuite_tasks import task_spec


def artifact_stage(artifact: Path) -> str:
    """'collect' or 'evaluate', from the artifact's manifest.json (or its files)."""
    man = artifact / "manifest.json"
    if man.is_file():
        try:
            stage = json.loads(man.read_text()).get("stage")
        except json.JSONDecodeError:
            stage = None
        if stage in ("collect", "evaluate"):
            return stage
        if stage:
            raise ValueError(f"{artifact}: a '{stage}' artifact; expected a collect or evaluate artifact")
    if (artifact / "episodes.csv").is_file() and (artifact / "episodes").is_dir():
        return "collect"
    if (artifact / "recordings").is_dir():
        return "evaluate"
    raise ValueError(f"{artifact}: not a collect artifact (episodes.csv + episodes/) nor an evaluate artifact "
                     f"(recordings/)")


def _instruction(meta: dict) -> str:
    return meta.get("instruction") or task_spec(meta["task"]).instruction


def collect_episodes(artifact: Path) -> list[ExportEpisode]:
    rows = COLLECT_EPISODES.read(artifact / "episodes.csv")
    records = {}
    if (artifact / "initial_states.json").is_file():
        records = {r["id"]: r for r in json.loads((artifact / "initial_states.json").read_text())}
    out = []
    for row in rows:
        ep = read_episode(artifact / row["file"], images=False, encoded=True)
        meta = ep["metadata"]
        out.append(ExportEpisode(task=row["task"], instruction=_instruction(meta), episode=ep,
                                 success=bool(row["success"]), row={k: row[k] for k in COLLECT_EPISODES.names},
                                 record=records.get(row["init_id"])))
    return out


def evaluate_episodes(artifact: Path) -> list[ExportEpisode]:
    paths = sorted((artifact / "recordings").rglob("*.mcap"))
    if not paths:
        raise ValueError(f"{artifact}/recordings: no recorded episodes (evaluate.recordings_per_condition = 0?)")
    out = []
    for p in paths:
        ep = read_episode(p, images=False, encoded=True)
        meta = ep["metadata"]
        out.append(ExportEpisode(task=meta["task"], instruction=_instruction(meta), episode=ep,
                                 success=bool(meta.get("success")),
                                 extra={"ulap/condition": str(meta.get("condition", p.parent.name))}))
    return out


def export_lerobot(artifact: Path, out: Path, media: str = "auto") -> dict:
    stage = artifact_stage(artifact)
    episodes = collect_episodes(artifact) if stage == "collect" else evaluate_episodes(artifact)
    freqs = {int(e.episode["metadata"].get("control_freq", 20)) for e in episodes}
    if len(freqs) != 1:
        raise ValueError(f"{artifact}: episodes have different control frequencies {sorted(freqs)}")
    return dict(write_dataset(episodes, out, fps=freqs.pop(), media=media), stage=stage)


def cli_main(argv: list[str] | None = None) -> int:
    p = ToolParser(prog="ulap export", description="Export an artifact in another format")
    p.add_argument("format", choices=["lerobot"], help="output format: lerobot (LeRobot dataset v3.0)")
    p.add_argument("artifact", help="a collect or evaluate artifact directory (artifacts/<stage>/<key>)")
    p.add_argument("--out", required=True, help="output dataset directory (absent or empty)")
    p.add_argument("--media", choices=["auto", "images", "video"], default="auto",
                   help="camera frames as encoded images in the parquet, or mp4 per camera (needs ffmpeg); "
                        "auto: video when an ffmpeg executable is found")

    def body(args) -> int:
        art = Path(args.artifact)
        if not art.is_dir():
            raise ValueError(f"{art}: no such artifact directory")
        s = export_lerobot(art, Path(args.out), args.media)
        why = "" if s["media"] == "video" or args.media == "images" else \
            " (no ffmpeg executable found)" if find_ffmpeg() is None else ""
        print(f"wrote {args.out}: LeRobot v3.0, {s['episodes']} episodes, {s['frames']} frames, {s['tasks']} tasks "
              f"from {'an' if s['stage'] == 'evaluate' else 'a'} {s['stage']} artifact; cameras as {s['media']}"
              + (f" ({s['codec']} mp4)" if s["codec"] else why))
        return 0
    return run_tool("ulap export", p, body, argv)
