"""`ulap view EPISODE.mcap [--out FILE.rrd]`: convert an episode file into a rerun recording:
both cameras, proprioception and executed actions as time series, and a
per-step marker of the branch whose chunk was executing (1 = VLA, 0 = local ULAP, -1 = hold)."""
from __future__ import annotations

import hashlib
import json
import uuid
from pathlib import Path

import numpy as np

from ulap.io.episodes import CAMERA_TOPICS, read_episode

STATE_NAMES = ["x", "y", "z", "ax", "ay", "az", "grip_l", "grip_r"]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
SOURCE_VALUE = {"V": 1.0, "L": 0.0, "H": -1.0}


def mcap_to_rrd(mcap_path, out_path) -> Path:
    """Write a rerun .rrd recording of one MCAP episode; returns the output path."""
    import rerun as rr

    ep = read_episode(mcap_path, images=False, encoded=True)
    meta = ep["metadata"]
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    rid = uuid.UUID(bytes=hashlib.sha256(Path(mcap_path).read_bytes()).digest()[:16])
    rec = rr.RecordingStream("ulap_episode", recording_id=rid)
    rec.save(out_path)
    rec.log("episode", rr.TextDocument(json.dumps(meta, indent=1, sort_keys=True), media_type="text/markdown"),
            static=True)
    rec.log("proprio", rr.SeriesLines(names=STATE_NAMES), static=True)
    rec.log("action", rr.SeriesLines(names=ACTION_NAMES), static=True)
    period = 1.0 / float(meta.get("control_freq", 20))
    fmt = meta.get("image_format", "png")
    media = "image/png" if fmt == "png" else "image/jpeg"

    def at(step: int) -> None:
        rec.set_time("step", sequence=int(step))
        rec.set_time("sim_time", duration=float(step) * period)

    for key, topic in CAMERA_TOPICS.items():
        name = topic.rsplit("/", 1)[-1]
        for step, data in zip(ep["frame_steps"], ep[key + "_encoded"]):
            at(step)
            rec.log(f"camera/{name}", rr.EncodedImage(contents=data, media_type=media))
    for step, st in zip(ep["state_steps"], ep["states"]):
        at(step)
        rec.log("proprio", rr.Scalars(np.asarray(st, np.float64)))
    for step, (act, src) in enumerate(zip(ep["actions"], ep["sources"])):
        at(step)
        rec.log("action", rr.Scalars(np.asarray(act, np.float64)))
        rec.log("policy/branch", rr.Scalars(SOURCE_VALUE.get(src, np.nan)))
    for d, (step, src) in enumerate(zip(ep["chunk_steps"], ep["chunk_sources"])):
        at(step)
        rec.log("policy/decisions", rr.TextLog(f"decision {d}: {'VLA' if src == 'V' else 'local ULAP'} ({src})"))
    rec.flush()
    rec.disconnect()
    return out_path
