"""`encode` stage: frozen encoder features of every recorded frame of the successful train episodes."""
from __future__ import annotations

from safetensors.numpy import save_file

from ulap.io.tables import COLLECT_EPISODES, FEATURES
from ulap.jobs.encode import encode_episode


def run(ctx):
    p = ctx.params["encode"]
    col = ctx.input("collect")
    episodes = [r for r in COLLECT_EPISODES.read(col.file("episodes.csv")) if r["success"] == 1]
    items = [{"path": str(col.file(r["file"])), "encoder": p["encoder"], "grid": p["grid"],
              "backend": p["backend"], "theia_path": p["theia_path"]} for r in episodes]
    rows, shape = [], ()
    # each episode's features are written as they arrive and let go (ctx.imap): the stage holds one or a few
    for r, arrays in zip(episodes, ctx.imap(encode_episode, items, desc="episodes")):
        rel = r["file"].replace("episodes/", "features/").replace(".mcap", ".safetensors")
        save_file(arrays, str(ctx.output(rel)))
        rows.append({"task": r["task"], "init_id": r["init_id"], "file": rel, "frames": len(arrays["frame_steps"]),
                     "steps": len(arrays["actions"])})
        ctx.check(f"frames of {r['init_id']}", r["frames"], len(arrays["frame_steps"]))
        ctx.check(f"steps of {r['init_id']}", r["steps"], len(arrays["actions"]))
        shape = shape or arrays["features"].shape[1:]
    FEATURES.write(ctx.output("features.csv"), rows)
    ctx.count("episodes", len(rows))
    ctx.count("frames", sum(r["frames"] for r in rows))
    ctx.count("feature_shape", list(shape))
