"""The report's sections, from the upstream artifacts of a run: data, frontier, per task, baselines,
single vs ensemble, latency, longer chunks, offline replay, fleet plan, costs, claims audit.

`sections` reads through `ReportInputs` (file paths and keys of the upstream artifacts), so it knows
nothing of the engine. Every table carries a stable id; `ulap.report.verify` finds tables by id.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Protocol

import torch

from ulap.analysis.summary import PRIOR_METHODS
from ulap.baselines.act.model import ACT, PAPER_PARAMETERS, ACTConfig, paper_size_parameters, parameter_count
from ulap.io.tables import (
    AUDIT,
    CLAIMS,
    COLLECT_EPISODES,
    COMPARE,
    COMPARISON_COSTS,
    COSTS,
    LONGER_CHUNK,
    PLAN,
    REPLAY,
    SUMMARY,
)
from ulap.report.baselines_table import baseline_table
from ulap.report.tables import table
from ulap.training.artifact import TrainInfo

UPSTREAM = ("collect", "audit", "train", "act", "evaluate", "replay", "plan", "costs", "figures", "claims")


class ReportInputs(Protocol):
    def file(self, stage: str, rel: str) -> Path: ...
    def has(self, stage: str, rel: str) -> bool: ...
    def key(self, stage: str) -> str: ...          # the artifact's content id, as printed (16 hex digits; InputArtifact.content_id)


FRONTIER = [("condition", "text"), ("task", "text"), ("episodes", "int"), ("successes", "int"),
            ("success_rate", "percent:1"), ("wilson_low", "percent:1"), ("wilson_high", "percent:1"),
            ("retention", "percent:1"), ("call_reduction", "percent:1"), ("mcnemar_p", "sci:2"), ("holm_p", "sci:2")]


def fig(inp, name, caption, keys):
    rel = f"figures/{name}.png"
    if not inp.has("figures", rel):
        return []
    return [{"caption": caption, "png": str(inp.file("figures", rel)),
             "svg": str(inp.file("figures", f"figures/{name}.svg")), "source_keys": keys}]


def sections(inp: ReportInputs, manifest: str, policy: str, *, label: str = "", prefix: str = "",
             claims: bool = True) -> list[dict]:
    """The sections of one benchmark chain (render.render_report's input) from its upstream artifacts:
    titles start with `label`, table ids with `prefix` (so one report holds several chains), and the
    claims audit comes last unless `claims` is False."""
    out = _chain_sections(inp, manifest, policy)
    for sec in out:
        if label:
            sec["title"] = f"{label}: {sec['title']}"
        for t in sec.get("tables", []):
            t["id"] = prefix + t["id"]
        for f in sec.get("figures", []):
            f["prefix"] = prefix.replace(".", "_")
    return out + [claims_section(inp)] if claims else out


def _chain_sections(inp: ReportInputs, manifest: str, policy: str) -> list[dict]:
    """One chain's part of the report, section by section in the report's order."""
    key = {n: inp.key(n) for n in UPSTREAM}
    summary = SUMMARY.read(inp.file("evaluate", "summary.csv"))
    out = [_data_section(inp, manifest, policy, key)] + _frontier_sections(inp, summary, key)
    out += baselines_section(inp, summary, key)
    out += _paired_sections(inp, key) + _latency_sections(inp, summary, key) + _longer_chunk_sections(inp, key)
    out.append(_replay_section(inp, key))
    out += _plan_sections(inp, key)
    out.append(_costs_section(inp, key))
    return out


def _data_section(inp: ReportInputs, manifest: str, policy: str, key: dict) -> dict:
    """The base policy's rollouts per task and the initial-state audit."""
    collect_rows = COLLECT_EPISODES.read(inp.file("collect", "episodes.csv"))
    teacher = []
    for task in sorted({r["task"] for r in collect_rows}):
        mine = [r for r in collect_rows if r["task"] == task]
        n_ok = sum(r["success"] == 1 for r in mine)
        teacher.append({"task": task, "episodes": len(mine), "successes": n_ok, "success_rate": n_ok / len(mine),
                        "policy_calls": sum(r["policy_calls"] for r in mine)})
    audit = AUDIT.read(inp.file("audit", "audit.csv"))
    train = TrainInfo.read(inp.file("train", "train.json").parent)
    return {"title": "Data: teacher rollouts and initial-state audit",
            "text": [f"Manifest {manifest}. Base policy: {policy}. "
                     f"ULAP: {train.members} member(s), {train.examples} training examples, "
                     f"selected epochs {train.selected_epochs}."],
            "tables": [table("teacher", "Teacher (VLA stand-in) on the train initial states", teacher,
                             [("task", "text"), ("episodes", "int"), ("successes", "int"),
                              ("success_rate", "percent:1"), ("policy_calls", "int")], [key["collect"]]),
                       table("audit", "Train/eval initial-state disjointness (L-inf, paper App. B)", audit,
                             [("task", "text"), ("train", "int"), ("eval", "int"), ("min_linf", "sci:3")],
                             [key["audit"]])]}


def _frontier_sections(inp: ReportInputs, summary: list[dict], key: dict) -> list[dict]:
    """Success vs VLA calls removed over all tasks, per suite (where there are several) and per task."""
    grid = [r for r in summary if r["task"] == "ALL" and not r["family"].startswith("latency")]
    out = [{"title": "Success vs VLA calls removed (all tasks)",
            "text": "Call reduction = 1 - sum C_hybrid / sum C_VLA-only over all episodes, failures included "
                    "(paper App. B). McNemar exact vs VLA-only, Holm across fractions.",
            "tables": [table("frontier", "Frontier per condition", grid, FRONTIER, [key["evaluate"]])],
            "figures": fig(inp, "frontier", "Success rate vs VLA-call reduction; star and dashed line: VLA-only; "
                           "green: >= 95 % retention, amber: 90-95 %.", [key["figures"], key["evaluate"]])}]
    if inp.has("evaluate", "summary_suites.csv"):
        suites = [r for r in SUMMARY.read(inp.file("evaluate", "summary_suites.csv"))
                  if not r["family"].startswith("latency")]
        if len({r["task"] for r in suites}) > 1:   # paper: per-suite results (LIBERO's four suites)
            out.append({"title": "Per suite", "text": "Each suite's tasks pooled; McNemar exact vs VLA-only on the "
                                                      "same initial states, Holm across the fractions of each suite.",
                        "tables": [table("frontier_suites", "Frontier per suite (column task = suite)", suites,
                                         FRONTIER, [key["evaluate"]])],
                        "figures": fig(inp, "frontier_suites_tasks", "Per-suite panels", [key["figures"]])})
    per_task = [r for r in summary if r["task"] != "ALL" and not r["family"].startswith("latency")]
    out.append({"title": "Per task", "tables": [table("frontier_tasks", "Frontier per task", per_task, FRONTIER, [key["evaluate"]])],
                "figures": fig(inp, "frontier_tasks", "Per-task panels", [key["figures"]])})
    return out


def _paired_sections(inp: ReportInputs, key: dict) -> list[dict]:
    """Paired comparisons on the same initial states: single vs ensemble, fixed vs risk-aware."""
    out = []
    compare = COMPARE.read(inp.file("evaluate", "compare.csv"))
    paired = [("rho", "text"), ("episodes", "int"), ("successes_a", "int"), ("successes_b", "int"),
              ("a_wins", "int"), ("b_wins", "int"), ("mcnemar_p", "sci:2"), ("holm_p", "sci:2")]
    ens = [r for r in compare if r["task"] == "ALL" and (r["family_a"], r["family_b"]) == ("single", "ensemble")]
    if ens:
        out.append({"title": "Single predictor vs ensemble", "tables": [table(
            "single_vs_ensemble", "Paired single vs ensemble (McNemar, Holm across fractions)", ens,
            paired, [key["evaluate"]])]})
    # paper App. D: the risk-aware (credit) scheduler vs the fixed one on the same predictor
    risk = [r for r in compare if r["task"] == "ALL" and r["family_b"] in ("risk", "risk_ensemble")]
    if risk:
        out.append({"title": "Fixed vs risk-aware scheduling on the same predictor (paper App. D)", "tables": [table(
            "fixed_vs_risk", "Paired fixed (a) vs risk-aware (b) scheduling (McNemar, Holm across fractions)", risk,
            [("family_a", "text"), ("family_b", "text")] + paired, [key["evaluate"]])]})
    return out


def _latency_sections(inp: ReportInputs, summary: list[dict], key: dict) -> list[dict]:
    """Latency-aware execution (paper §4.5), where the chain ran it."""
    out = []
    lat = [r for r in summary if r["family"].startswith("latency") and r["task"] == "ALL"]
    if lat:
        vs = _latency_vs_paper(lat)
        out.append({"title": "Latency-aware execution (paper §4.5)",
                    "text": ["VLA delay of k control steps (local delay 0) on the dynamic task: the VLA request leaves "
                             "k steps before the interval ends (it sees that step's observation), the current chunk "
                             "keeps executing and the elapsed prefix of the reply is skipped.", vs["text"]],
                    "tables": [table("latency", "Latency-aware runs", lat, FRONTIER, [key["evaluate"]]),
                               table("latency_paper", "Ours beside the paper's Table ulap-safety (pi0.5, LIBERO-Safety)",
                                     vs["rows"], vs["spec"], [key["evaluate"]])],
                    "figures": fig(inp, "latency", "VLA-only vs VLA-ULAP under delay", [key["figures"]])})
    return out


def _longer_chunk_sections(inp: ReportInputs, key: dict) -> list[dict]:
    """VLA-only with longer open-loop chunks (paper App. E), where the chain ran them."""
    out = []
    longer = LONGER_CHUNK.read(inp.file("evaluate", "longer_chunk.csv"))
    if longer:
        out.append({"title": "Longer action chunks vs local prediction (paper App. E)",
                    "tables": [table("longer_chunk", "VLA-only executing H' actions per call", longer,
                                     [("condition", "text"), ("exec_horizon", "int"), ("episodes", "int"),
                                      ("successes", "int"), ("success_rate", "percent:1"), ("vla_calls", "int"),
                                      ("call_reduction", "percent:1")], [key["evaluate"]])],
                    "figures": fig(inp, "longer_chunk", "Longer chunks vs VLA-ULAP", [key["figures"]])})
    return out


def _replay_section(inp: ReportInputs, key: dict) -> dict:
    """Offline adaptive routing vs fixed scheduling (paper App. D)."""
    replay = REPLAY.read(inp.file("replay", "replay.csv"))
    return {"title": "Offline adaptive routing vs fixed scheduling (paper App. D)",
            "text": "Action-RMSE reduction relative to fixed scheduling (%) on held-out test episodes, matched "
                    "VLA-call prefix; credit scheduler driven by each signal; oracle = exact MILP bound at the "
                    "same budget and gap limit (beyond the paper).",
            "tables": [table("replay", "Offline action-RMSE reduction relative to fixed scheduling (%)", replay,
                             [("signal", "text"), ("fraction", "text"), ("rmse_reduction_pct", "fixed:1")],
                             [key["replay"]])],
            "figures": fig(inp, "replay", "Signals vs oracle", [key["figures"], key["replay"]])}


def _plan_sections(inp: ReportInputs, key: dict) -> list[dict]:
    """The fleet planner's example (beyond the paper), where the chain has a fleet."""
    out = []
    plan_rows = PLAN.read(inp.file("plan", "plan.csv"))
    if plan_rows:        # a chain without an example fleet ([plan] robots empty) gets no section
        out.append({"title": "Fleet planner (beyond the paper)",
                    "text": inp.file("plan", "plan.txt").read_text().strip().splitlines(),
                    "tables": [table("plan", "Example fleet plan", plan_rows,
                                     [("task", "text"), ("robots", "int"), ("condition", "text"),
                                      ("weight", "fixed:3"), ("task_success", "percent:1"),
                                      ("task_calls_per_s", "fixed:2")], [key["plan"]])]})
    return out


def _costs_section(inp: ReportInputs, key: dict) -> dict:
    """Time and energy per successful episode (paper App. B cost model)."""
    costs = COSTS.read(inp.file("costs", "costs.csv"))
    return {"title": "Cost per successful episode",
            "text": "T = N_V t_V + N_L t_L and E = N_V e_V + N_L e_L per successful episode (paper App. B), "
                    "priced with the paper's device profiles; each row's local path is priced with the device "
                    "of its member count (single vs ensemble, App. 'Real robot x GR00T N1.7', the measured Jetson Orin Nano costs table), rows a profile "
                    "has no figure for are left out, and N_L includes the risk-aware scheduler's ULAP passes at "
                    "VLA decisions (risk evals, App. D). This machine's own latencies and the costs they give "
                    "are wall-clock measurements: they live in the costs artifact's volatile files "
                    "measured.json and costs_measured.csv, outside this report, so the report is the same on "
                    "every fresh run.",
            "tables": [table("costs", "Costs", costs, [("condition", "text"), ("profile", "text"),
                                              ("local_device", "text"), ("successes", "int"),
                                              ("vla_calls_per_success", "fixed:2"),
                                              ("local_calls_per_success", "fixed:2"),
                                              ("risk_evals_per_success", "fixed:2"),
                                              ("time_per_success_s", "fixed:3"), ("energy_per_success_j", "fixed:2"),
                                              ("time_reduction", "percent:1"), ("energy_reduction", "percent:1")],
                             [key["costs"]])],
            "figures": fig(inp, "costs", "Time (and energy) per successful episode", [key["figures"]])}


def claims_section(inp: ReportInputs) -> dict:
    """The audit of the paper's printed numbers (the claims stage)."""
    claims = CLAIMS.read(inp.file("claims", "claims.csv"))
    counts = {}
    for c in claims:
        counts[c["status"]] = counts.get(c["status"], 0) + 1
    return {"title": "Audit of the paper's reported numbers",
            "text": f"{len(claims)} claims: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
                    + ". Full list in claims.md.",
            "tables": [table("claims", "Claims ledger audit", claims, [("id", "text"), ("status", "text"),
                                                            ("reported", "text"), ("recomputed", "text"),
                                                            ("rule", "text")], [inp.key("claims")])]}


BASELINES = [("condition", "text"), ("task", "text"), ("selection", "text"), ("episodes", "int"),
             ("successes", "int"), ("success_rate", "percent:1"), ("retention", "percent:1"),
             ("call_reduction", "percent:1"), ("profile", "text"), ("time_per_success_s", "fixed:3"),
             ("speedup", "fixed:2")]


def baselines_section(inp, summary: list[dict], key: dict) -> list[dict]:
    """Paper §4.2 / the prior-methods comparison figure: ACT, SP-VLA and RT-Cache next to VLA-only and the best VLA-ULAP settings."""
    if not any(r["family"] in PRIOR_METHODS for r in summary):
        return []
    priced = (COMPARISON_COSTS.read(inp.file("costs", "comparison_costs.csv"))
              if inp.has("costs", "comparison_costs.csv") else [])
    rows = baseline_table(summary, priced)
    names = ", ".join(sorted({r["profile"] for r in rows if r["profile"]})) or "none"
    return [{"title": "Baselines in the hybrid framework (paper §4.2)",
             "text": "ACT: a CVAE action-chunk policy (LeRobot's architecture on the frozen encoder's features, z = 0 "
                     "at inference) replacing ULAP under the same fixed scheduler (local calls = ACT queries). "
                     "SP-VLA: the VLA chunk executed exactly, then one ridge-extrapolated action per decision while "
                     "its gates allow (local calls = extrapolated actions). RT-Cache: standalone retrieval (no VLA "
                     "call), top-5 cosine neighbours among training-split teacher frames, mean of their following "
                     "chunks. Time per successful episode from the comparison cost profiles (" + names + "); "
                     "speedup = VLA-only time / method time. RT-Cache has no printed device cost in the paper.",
             "tables": [table("baselines", "Baselines in the hybrid framework", rows, BASELINES, [key["evaluate"], key["costs"]])]
             + act_size_table(inp, key),
             "figures": fig(inp, "baselines", "ACT, SP-VLA and RT-Cache vs VLA-ULAP: success rate vs VLA-call "
                            "reduction (task ALL)", [key["figures"], key["evaluate"]])
             + fig(inp, "baselines_costs", "Inference time and energy per successful episode, each local path "
                   "priced with its comparison profile", [key["figures"], key["costs"]])}]


def act_size_table(inp, key: dict) -> list[dict]:
    """The ACT trained here beside the paper-size configuration (§4.2: "ACT's 51.6M-parameter model"),
    counted from the checkpoint's config; nothing when the act stage is disabled."""
    meta = json.loads(inp.file("act", "act.json").read_text())
    if not meta.get("enabled"):
        return []
    c = ACTConfig(**meta["config"])
    with torch.device("meta"):
        built = parameter_count(ACT(c))
    if built != meta["parameters"]:
        raise ValueError(f"act.json: parameters: recorded {meta['parameters']}, the recorded config builds {built}")
    paper = paper_size_parameters(c.action_dim, c.proprio_dim, c.num_views, c.num_tasks)
    tc = meta.get("train_config", {})
    rows = [{"model": f"trained here (width {c.dim_model}, {tc.get('epochs', '?')} epochs, selected epoch "
                      f"{meta['selected_epoch']})", "parameters": built},
            {"model": "paper size on the frozen 7x7x192 features (width 512, LeRobot's layer counts)",
             "parameters": paper["ours"]},
            {"model": "paper size with LeRobot's ResNet18 trunk instead (not runnable here: no ImageNet weights)",
             "parameters": paper["lerobot"]},
            {"model": "paper §4.2, as printed", "parameters": int(PAPER_PARAMETERS)}]
    return [table("act_size", "ACT: parameters here and at the paper's size", rows,
                  [("model", "text"), ("parameters", "int")], [key["act"]])]


# paper §4.5, Table ulap-safety: (task, pi0.5-only successes, VLA-ULAP successes, episodes, VLA-call reduction)
PAPER_LATENCY = (("Moka pots -> stove", 155, 177, 200, 0.518), ("Mug -> microwave", 100, 131, 200, 0.525))


def _latency_vs_paper(lat: list[dict]) -> dict:
    """The paper's latency rows beside ours (gain in pp, call reduction, exact McNemar) and a plain verdict."""
    spec = [("source", "text"), ("task", "text"), ("vla_only", "percent:1"), ("vla_ulap", "percent:1"),
            ("gain_pp", "fixed:1"), ("call_reduction", "percent:1"), ("mcnemar_p", "sci:2")]
    rows = [{"source": "paper", "task": t, "vla_only": a / n, "vla_ulap": b / n, "gain_pp": 100 * (b - a) / n,
             "call_reduction": red, "mcnemar_p": None} for t, a, b, n, red in PAPER_LATENCY]
    base = {r["condition"]: r for r in lat if r["family"] == "latency_vla_only"}
    paper_gain = " and ".join(f"{100 * (b - a) / n:+.1f}" for _, a, b, n, _ in PAPER_LATENCY)
    paper_red = " and ".join(f"{100 * red:.1f} %" for *_, red in PAPER_LATENCY)
    texts = []
    for r in (r for r in lat if r["family"] == "latency_ulap"):
        # latency_ulap_rho<r>_k<d> pairs with latency_vla_only_k<d> (ulap.control.conditions)
        ref = base["latency_vla_only_" + r["condition"].rsplit("_", 1)[-1]]
        gain = 100 * (r["success_rate"] - ref["success_rate"])
        rows.append({"source": "ours", "task": r["condition"], "vla_only": ref["success_rate"],
                     "vla_ulap": r["success_rate"], "gain_pp": gain, "call_reduction": r["call_reduction"],
                     "mcnemar_p": r["mcnemar_p"]})
        p = r["mcnemar_p"]
        if gain <= 0:
            verdict = "no gain: the paper's result is not reproduced here"
        elif p is not None and p < 0.05:
            verdict = "a significant gain, in the paper's direction"
        else:
            verdict = (f"a gain in the paper's direction, not significant at 0.05 with {r['episodes']} paired "
                       "episodes: not established here")
        texts.append(f"{r['condition']}: VLA-ULAP {r['successes']}/{r['episodes']} vs VLA-only {ref['successes']}/"
                     f"{ref['episodes']} under delay, {gain:+.1f} pp (paper: {paper_gain} pp), VLA-call reduction "
                     f"{100 * r['call_reduction']:.1f} % (paper: {paper_red}), exact McNemar p = "
                     f"{'n/a' if p is None else f'{p:.3g}'}: {verdict}.")
    return {"rows": rows, "spec": spec, "text": " ".join(texts)}

