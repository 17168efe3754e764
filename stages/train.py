"""`train` stage: K ULAP members with episode-level repartitions, checkpoint selection by validation
macro-task standardized RMSE (paper App. B), plus the embedding-risk bank (App. D)."""
from __future__ import annotations

import json
import math

from safetensors.numpy import save_file

from ulap.io.tables import FEATURES, write_csv
from ulap.jobs.train import train_job
from ulap.sim.registry import get_benchmark
from ulap.training.artifact import TrainInfo
from ulap.training.checkpoint import TIMING_FILE, load_member, save_member, selected_row
from ulap.training.dataset import member_partitions


def run(ctx):
    bench, tp, enc = ctx.params["benchmark"], ctx.params["train"], ctx.params["encode"]
    feats = ctx.input("encode")
    rows = FEATURES.read(feats.file("features.csv"))
    tasks = list(bench["tasks"])
    bench_info = get_benchmark(bench["name"])
    horizon = tp["horizon"] or bench["chunk_length"]   # predicted = history length (paper App. LIBERO-Safety: 5)
    job = {"feature_dir": str(feats.path), "rows": rows, "tasks": tasks, "horizon": horizon,
           "stride": bench["stride"], "grid": enc["grid"], "model": dict(tp["model"]), **{k: tp[k] for k in
           ("epochs", "warmup_epochs", "batch_size", "micro_batch", "cpu_bf16", "lr", "weight_decay", "seed",
            "threads")}}
    # the episodes and their tasks from the features table (the examples themselves stay in the workers)
    episode_tasks = {r["init_id"]: tasks.index(r["task"]) for r in rows}
    parts = member_partitions(episode_tasks, tp["split_seed"], list(range(tp["members"])))
    # member 0 also fits the App. D embedding-risk bank (its training embeddings per task, CDF calibrated
    # on validation), in its worker
    jobs = [dict(job, member=k, partition=p.to_dict(), seed=tp["seed"] + k, risk_bank=k == 0) for k, p in enumerate(parts)]
    # fresh workers: a member's training peak (its batch's activations) does not sit on what encoding left;
    # retired after: what training leaves in a worker (~70 MB) does not sit under the evaluation's
    results = ctx.map(train_job, jobs, desc="members", fresh=True, retire=True)
    curves = []
    for k, res in enumerate(results):
        m = res["member"]
        save_member(ctx.output(f"members/{k}"), m)
        ctx.mark_volatile(f"members/{k}/{TIMING_FILE}")
        curves += [dict(row, member=k) for row in m.curves]
        # normalization statistics come from the member's own training partition only (App. B), recomputed
        # by the worker from its examples
        saved = load_member(ctx.output(f"members/{k}"))
        ctx.check(f"member {k} stats from its training partition", res["stats"], saved.stats.to_dict())
        ctx.check(f"member {k} examples", results[0]["examples"], res["examples"])
        ctx.check(f"member {k} test split fixed", sorted(parts[0].test), sorted(parts[k].test))
        ctx.check(f"member {k} partition sizes", [len(parts[0].train), len(parts[0].val)],
                  [len(parts[k].train), len(parts[k].val)])
        best = selected_row(m.curves, "val_macro_rmse")
        ctx.check(f"member {k} selected epoch = argmin val macro RMSE", best["epoch"], m.selected_epoch)
        ctx.count(f"member{k}/selected_epoch", m.selected_epoch)
        ctx.count(f"member{k}/val_macro_rmse", best["val_macro_rmse"] if math.isfinite(best["val_macro_rmse"]) else None)
    cols = ["member", "epoch", "train_loss", "val_loss", "val_macro_rmse", "lr"]
    write_csv(ctx.output("curves.csv"), cols, [{c: r[c] for c in cols} for r in curves])

    risk, k_nn = results[0]["risk"]
    if risk is not None:
        arrays, meta = risk
        save_file(arrays, str(ctx.output("risk.safetensors")))
        ctx.output("risk.json").write_text(json.dumps(meta, sort_keys=True) + "\n")
    info = TrainInfo(tasks=tasks, members=tp["members"], encoder=enc["encoder"], grid=enc["grid"],
                     encoder_kwargs={"source": enc["theia_path"]} if enc["encoder"] == "theia-tiny" and enc["theia_path"] else {},
                     horizon=horizon, examples=results[0]["examples"], risk_k=k_nn, partitions=[p.to_dict() for p in parts],
                     selected_epochs=[r["member"].selected_epoch for r in results],
                     instructions={t: bench_info.task(t).instruction for t in tasks})
    info.write(ctx.out)
    ctx.count("examples", results[0]["examples"])
    ctx.count("episodes", len(episode_tasks))
