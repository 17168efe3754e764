"""`evaluate` stage: closed-loop grids (VLA-only vs VLA-ULAP over local fractions), latency-aware
runs, the longer-chunk baseline, the ACT / SP-VLA / RT-Cache baselines (paper §4.2), paired statistics and
the consistency checks of the per-episode rows."""
from __future__ import annotations

import dataclasses
import json

from ulap.analysis.summary import (
    CREDIT_FAMILIES,
    REFERENCE_FAMILIES,
    all_comparisons,
    check_evaluation,
    compare_reruns,
    latency_table,
    longer_chunk_table,
    summarize,
    summarize_suites,
)
from ulap.analysis.timing import time_breakdown
from ulap.baselines.conditions import build_memory, calibrate_sp_vla, save_memory
from ulap.io.tables import (
    COMPARE,
    EPISODES,
    EPISODES_EXTRA,
    FEATURES,
    LATENCY,
    LONGER_CHUNK,
    SUMMARY,
    TIME_BREAKDOWN,
    TIMING,
)
from ulap.jobs.evaluate import (
    EvalResources,
    EvalSpec,
    evaluate_episode,
    evaluation_items,
    planned_conditions,
    resources_needed,
)
from ulap.predictor.model import ULAPConfig, config_parameters
from ulap.sim.registry import get_benchmark
from ulap.training.artifact import TrainInfo

from stages.inputs import base_policy
from stages.rollouts import by_task


def rt_cache_memory(ctx, info: TrainInfo, tasks: list[str]) -> str:
    """RT-Cache memory (paper App. B) of the training-split successful teacher episodes (partition 0's
    train ids, the split ULAP member 0 trains on), written into this artifact; returns its directory."""
    feats = ctx.input("encode")
    train_ids = set(info.partitions[0]["train"])
    cache, episodes = build_memory(feats.path, FEATURES.read(feats.file("features.csv")), train_ids, tasks)
    for task, ids in episodes.items():
        ctx.require(f"RT-Cache memory of {task} from training-split episodes only", set(ids) <= train_ids,
                    f"episodes outside the training split: {sorted(set(ids) - train_ids)[:3]}")
        ctx.count(f"rt_cache/frames/{task}", int(cache.keys[task].shape[0]))
        ctx.count(f"rt_cache/episodes/{task}", len(ids))
    return str(save_memory(cache, episodes, ctx.output_dir("rt_cache")))


def sp_vla_calibration(ctx, info: TrainInfo, tasks: list[str], records: list[dict]) -> dict:
    """SP-VLA x8 / x32 motion band (paper App. B: calibrated on 160 successful training/validation
    trajectories disjoint from evaluation, then frozen) from partition 0's train + val episodes (the test
    split left out), written into this artifact as sp_vla_calibration.json; returns it."""
    feats = ctx.input("encode")
    part = info.partitions[0]
    allowed = set(part["train"]) | set(part["val"])
    cal = calibrate_sp_vla(feats.path, FEATURES.read(feats.file("features.csv")), allowed, tasks)
    used = {e for ids in cal["episodes"].values() for e in ids}
    ctx.require("SP-VLA calibration on training/validation episodes only", used <= allowed,
                f"episodes outside train/val: {sorted(used - allowed)[:3]}")
    evaluated = {r["id"] for r in records}
    ctx.require("SP-VLA calibration disjoint from the evaluation initial states", not used & evaluated,
                f"evaluated episodes used: {sorted(used & evaluated)[:3]}")
    ctx.count("sp_vla/calibration_trajectories", len(used))
    ctx.count("sp_vla/v_min", cal["v_min"])
    ctx.count("sp_vla/v_max", cal["v_max"])
    ctx.output("sp_vla_calibration.json").write_text(json.dumps(cal, indent=1, sort_keys=True) + "\n")
    return cal


def disturbances(p) -> dict | None:
    """The seeded scene disturbances of the evaluation episodes (None: static scenes)."""
    on = p["benchmark"]["disturbances"] and p["evaluate"]["disturbances"]
    return dict(p["benchmark"]["disturbances"]) if on else None


def act_checkpoint(ctx, info: TrainInfo) -> str:
    """The act stage's checkpoint directory (paper App. B: ACT trained on ULAP's corpus and episode split)."""
    art = ctx.input("act")
    meta = json.loads(art.file("act.json").read_text())
    ctx.require("ACT baseline trained", bool(meta.get("enabled")),
                "evaluate.baselines lists ACT conditions but the act artifact is empty (act.enabled = false)")
    ctx.check("ACT episode split = ULAP member 0's", info.partitions[0], meta["partition"])
    ctx.check("ACT tasks = ULAP's", info.tasks, meta["tasks"])
    return str(art.path)


def base_summary(ctx) -> dict | None:
    """What the report says of a learned base (None for a teacher or remote VLA): architecture, size,
    parameters, generated chunk, demonstrations and how it was trained (the base stage's counts)."""
    art = ctx.input("base")
    meta = json.loads(art.file("base.json").read_text())
    if not meta.get("enabled"):
        return None
    c = art.counts
    return {"architecture": meta["architecture"], "size": meta["size"], "parameters": meta["parameters"],
            "chunk": meta["chunk"], "demos_per_task": meta["demos_per_task"],
            "epochs": meta["train_settings"]["epochs"], "selected_epoch": meta["selected_epoch"],
            "train_examples": c["examples/train"], "val_l1": c["val_l1"],
            "demo_success_rate": {k.split("/", 1)[1]: v for k, v in c.items() if k.startswith("demo_success_rate/")}}


def ulap_parameters(member_json) -> int:
    """Trainable parameters of one ULAP member (paper §3: ~1.9 M), counted on a model built from its config."""
    return config_parameters(ULAPConfig.from_dict(json.loads(member_json.read_text())["config"], str(member_json)))


def run(ctx):
    info = TrainInfo.read(ctx.input("train").path)
    records = json.loads(ctx.input("audit").file("eval_states.json").read_text())
    p = ctx.params
    spec = EvalSpec(bench=p["benchmark"], evaluate=p["evaluate"], encode=p["encode"],
                    policy=base_policy(ctx), eval_count=p["initial_states"]["eval_count"],
                    train_dir=str(ctx.input("train").path), benchmark=p["benchmark"]["name"], disturbances=disturbances(p))
    # what the baselines need, resolved here before fan-out (paper App. B), only for the conditions that use it
    need, tasks = resources_needed(planned_conditions(spec, info)), list(p["evaluate"]["tasks"])
    resources = EvalResources(
        act_dir=act_checkpoint(ctx, info) if "act_dir" in need else None,
        rt_cache_dir=rt_cache_memory(ctx, info, tasks) if "rt_cache_dir" in need else None,
        sp_vla_calibration=sp_vla_calibration(ctx, info, tasks, records) if "sp_vla_calibration" in need else None)
    items, tasks_of, inits_of = evaluation_items(spec, info, records, resources)
    results: list = [None] * len(items)
    for i, r in ctx.imap_unordered(evaluate_episode, items, desc="episodes", group=by_task):
        if "mcap" in r:   # a sampled episode's recording: written on arrival, not held with the rest
            row = r["row"]
            ctx.output(f"recordings/{row['condition']}/{row['init_id'].replace('/', '_')}.mcap").write_bytes(r.pop("mcap"))
        results[i] = r
    rows = [r["row"] for r in results]
    summary, compare, latency = summarize(rows), all_comparisons(rows), latency_table(rows)
    longer = longer_chunk_table(rows) if any(r["family"] == "longer_chunk" for r in rows) else []
    EPISODES.write(ctx.output("episodes.csv"), rows, extra=EPISODES_EXTRA)
    # wall clock (VLA round trips, simulation, rendering): volatile
    TIMING.write(ctx.output("timing.csv"), [r["timing"] for r in results])
    TIME_BREAKDOWN.write(ctx.output("time_breakdown.csv"),
                         time_breakdown([dict(r["timing"], family=r["row"]["family"]) for r in results]))
    ctx.mark_volatile("timing.csv")
    ctx.mark_volatile("time_breakdown.csv")
    SUMMARY.write(ctx.output("summary.csv"), summary)
    bench = get_benchmark(p["benchmark"]["name"])
    suite_of = {t: bench.task(t).suite for t in sorted({r["task"] for r in rows})}
    SUMMARY.write(ctx.output("summary_suites.csv"), summarize_suites(rows, suite_of))
    ctx.output("benchmark.json").write_text(json.dumps({   # what the report labels this chain with
        "name": p["benchmark"]["name"], "suite": p["benchmark"]["suite"], "suite_of": suite_of,
        "eval_placement": p["initial_states"]["eval_placement"], "policy": p["collect"]["policy"],
        "disturbances": disturbances(p) is not None, "members": info.members,
        "chunk_length": p["benchmark"]["chunk_length"], "base": base_summary(ctx),
        "ulap_parameters": ulap_parameters(ctx.input("train").file("members/0/member.json"))},
        indent=1, sort_keys=True) + "\n")
    COMPARE.write(ctx.output("compare.csv"), compare)
    LATENCY.write(ctx.output("latency.csv"), latency)
    LONGER_CHUNK.write(ctx.output("longer_chunk.csv"), longer)

    risks = {(r["condition"], r["task"], r["init_id"]): [float(x) for x in r["risks"].split()]
             for r in rows if r["family"] in CREDIT_FAMILIES}
    fails = check_evaluation(rows, summary, tasks_of, inits_of, compare_rows=compare, latency_rows=latency,
                             longer_chunk_rows=longer or None, risks=risks or None,
                             expected_conditions=list(tasks_of))
    ctx.require("evaluation consistency", not fails, "; ".join(fails[:3]))
    # VLA-only is rho-independent: rerunning a sample, after the workers ran the whole grid, must reproduce
    # it exactly (in the workers: this process never builds a simulator or a policy)
    ref = next(f for f in REFERENCE_FAMILIES if any(r["family"] == f for r in rows))   # latency-only: latency_vla_only
    sample = [dataclasses.replace(it, save_episode=False) for it in items if it.condition.family == ref][:2]
    again = [r["row"] for r in ctx.map(evaluate_episode, sample, desc="reruns")]
    drift = compare_reruns([r for r in rows if r["family"] == ref][:len(again)], again)
    ctx.require("VLA-only identical across reruns", not drift, "; ".join(drift[:3]))
    ctx.count("episodes", len(rows))
    ctx.count("conditions", len(tasks_of))
    for s in summary:
        if s["task"] == "ALL":
            ctx.count(f"success_rate/{s['condition']}", s["success_rate"])
