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
    # each episode's features are written as they arrive and let go: the stage holds a few at a time
    done = []
    for i, arrays in ctx.imap_unordered(encode_episode, items, desc="episodes"):
        rel = episodes[i]["file"].replace("episodes/", "features/").replace(".mcap", ".safetensors")
        save_file(arrays, str(ctx.output(rel)))
        done.append((i, rel, len(arrays["frame_steps"]), len(arrays["actions"]), arrays["features"].shape[1:]))
    done.sort(key=lambda d: d[0])
    rows = []
    for i, rel, frames, steps, _ in done:
        r = episodes[i]
        rows.append({"task": r["task"], "init_id": r["init_id"], "file": rel, "frames": frames, "steps": steps})
        ctx.check(f"frames of {r['init_id']}", r["frames"], frames)
        ctx.check(f"steps of {r['init_id']}", r["steps"], steps)
    shape = done[0][4] if done else ()
    FEATURES.write(ctx.output("features.csv"), rows)
    ctx.count("episodes", len(rows))
    ctx.count("frames", sum(r["frames"] for r in rows))
    ctx.count("feature_shape", list(shape))
