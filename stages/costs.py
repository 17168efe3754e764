"""`costs` stage: time and energy per successful episode, T = N_V t_V + N_L t_L, E = N_V e_V + N_L e_L,
for the paper's device profiles and this machine's measured ones (paper App. B, real-robot cost model).
Each row's local path is priced with the device of its member count (single vs ensemble: the paper's
Jetson Orin Nano costs table in App. "Real robot x GR00T N1.7"; this machine: the 1-member and K-member
measurements), and N_L includes the
risk-aware scheduler's ULAP passes at VLA decisions (`risk_evals`, App. D); see ulap.analysis.costs.
ACT / SP-VLA / RT-Cache conditions have their own local path, so the `profiles` (ULAP local devices) skip them;
comparison_costs.csv prices every local path with its own profile (paper the prior-methods comparison figure), and with act.enabled
ACT's local path is measured here too (measured.json 'act'; costs_measured.csv profile this_machine_act)."""
from __future__ import annotations

import json

from ulap.analysis.comparison_costs import OWN_LOCAL_PATH, comparison_cost_rows
from ulap.analysis.costs import (
    cost_rows,
    load_cost_table,
    measured_act_profile,
    measured_profile,
    unpriced_conditions,
)
from ulap.io.tables import COMPARISON_COSTS, COSTS, EPISODES
from ulap.jobs.profile import measure
from ulap.training.artifact import TrainInfo

from stages.inputs import base_policy


def run(ctx):
    p = ctx.params["costs"]
    _, profiles = load_cost_table(ctx.data_path(p["table"]))
    all_rows = EPISODES.read(ctx.input("evaluate").file("episodes.csv"))
    rows = [r for r in all_rows if r["family"] not in OWN_LOCAL_PATH]  # their local path is not ULAP
    info = TrainInfo.read(ctx.input("train").path)
    measured = _measure(ctx, info)
    ctx.output("measured.json").write_text(json.dumps(measured, indent=1, sort_keys=True) + "\n")
    out, used = [], {}
    for name in p["profiles"]:
        if name == "this_machine":
            prof = measured_profile(measured, info.members)
        elif name in profiles:
            prof = profiles[name]
        else:
            raise ValueError(f"{p['table']}: costs.profiles names '{name}', which is not a [profile.*] entry "
                             f"(known: {', '.join(sorted(profiles))}, this_machine)")
        used[name] = prof
        out += cost_rows(rows, prof)
        skipped = unpriced_conditions(rows, prof)
        ctx.count(f"unpriced/{name}", len(skipped))
        if skipped:
            ctx.log(f"costs: profile {name} has no local-path figure for {', '.join(skipped)} (left out)")
    # wall-clock measurements (this machine) are volatile outputs: the paper-profile tables stay reproducible
    MEASURED, MEASURED_ACT = "this_machine", "this_machine_act"
    if "act" in measured and any(r["family"] == "act" for r in all_rows):
        used["this_machine_act"] = prof = measured_act_profile(measured)
        out += cost_rows([r for r in all_rows if r["family"] in ("vla_only", "act")], prof)
    COSTS.write(ctx.output("costs.csv"), [r for r in out if r["profile"] not in (MEASURED, MEASURED_ACT)])
    COSTS.write(ctx.output("costs_measured.csv"), [r for r in out if r["profile"] in (MEASURED, MEASURED_ACT)])
    ctx.mark_volatile("costs_measured.csv")
    ctx.mark_volatile("measured.json")
    comparison = {}
    for path, name in sorted(p["comparison_profiles"].items()):
        if name not in profiles:
            raise ValueError(f"{p['table']}: costs.comparison_profiles.{path} names '{name}', which is not a "
                             f"[profile.*] entry (known: {', '.join(sorted(profiles))})")
        comparison[path] = used[name] = profiles[name]
    compared = comparison_cost_rows(all_rows, comparison)
    COMPARISON_COSTS.write(ctx.output("comparison_costs.csv"), compared)
    out = out + compared
    _check_time_per_success(ctx, out, used, all_rows)
    ctx.count("profiles", len(p["profiles"]))
    ctx.count("rows", len(out))


def _measure(ctx, info: TrainInfo) -> dict:
    """This machine's VLA and local-path latencies (ULAP single and ensemble, ACT's where the chain
    trained it) on the first eval state, as one executor job in a fresh worker, which goes with what it
    loaded (README "Memory")."""
    p, bench, ev, enc = ctx.params["costs"], ctx.params["benchmark"], ctx.params["evaluate"], ctx.params["encode"]
    init = json.loads(ctx.input("audit").file("eval_states.json").read_text())[0]
    members = sorted({1, info.members})   # the single predictor and the K-member ensemble
    act = ctx.input("act")
    act_on = bool(json.loads(act.file("act.json").read_text()).get("enabled"))
    act_item = ({"act_dir": str(act.path), "encoder": {"name": enc["encoder"], "grid": enc["grid"],
                                                       "backend": enc["backend"], "theia_path": enc["theia_path"]}}
                if act_on else {})   # ACT's local path measured beside ULAP's (paper App. B)
    (measured,) = ctx.map(measure, [{**act_item, "init": init, "camera_size": bench["camera_size"], "chunk_length": bench["chunk_length"],
                        "history_length": info.horizon,   # train.horizon
                        "policy": base_policy(ctx), "train_dir": str(ctx.input("train").path),
                        "members": members, "backend": ev["backend"], "threads": ev["threads"],
                        "task_index": info.task_index(init["task"]),
                        "timing": {"warmup": p["warmup_calls"], "blocks": p["blocks"],
                                   "calls_per_block": p["calls_per_block"]}}], desc="latencies",
                        fresh=True)   # nothing an earlier map left in a worker sits under the simulator
    return measured


def _check_time_per_success(ctx, out: list[dict], used: dict, all_rows: list[dict]) -> None:
    """Every time per success recomputed from its primitives (App. B): mean over successful episodes,
    each local path at the device of its member count, risk-only ULAP passes (App. D) as local calls."""
    for r in out:
        prof = used[r["profile"]]
        succ = [e for e in all_rows if e["condition"] == r["condition"] and e["success"] == 1 and not e["infra_failure"]]
        if not succ:
            continue
        dev = prof.local_for(succ[0]["members"])
        invoked = any(e["local_calls"] + e["risk_evals"] for e in succ)
        ctx.check(f"local device {r['profile']}/{r['condition']}", dev.name if invoked else "", r["local_device"])
        t = sum(e["vla_calls"] * prof.vla.time_s + (e["local_calls"] + e["risk_evals"]) * dev.time_s
                for e in succ) / len(succ)
        ctx.check(f"time per success {r['profile']}/{r['condition']}", t, float(r["time_per_success_s"]), tol=1e-9)
