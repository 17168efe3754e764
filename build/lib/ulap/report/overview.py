"""The report's opening screen across benchmarks: the main table (paper §4.1: rows = benchmark x base
policy; VLA-only success, then the selected single and ensemble points), the real-robot style table
for SO-101 (paper App. "Real robot": mean VLA calls per successful episode, R), and the paper's
findings beside ours, each marked reproduced / not reproduced / not testable here.

Every derived number is computed from the per-episode rows of each chain's `evaluate` artifact, and
`verify_overview` recomputes the printed ones from those rows again.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from fractions import Fraction

from ulap.analysis.stats import discordant_counts, mcnemar_exact
from ulap.analysis.summary import PRIOR_METHODS, RETENTION_BAR
from ulap.report.render import format_value, parse_markdown_tables
from ulap.report.tables import table
from ulap.report.verify import recompute

RETAIN = RETENTION_BAR
REPRODUCED, NOT_REPRODUCED, NOT_TESTABLE = "reproduced", "not reproduced", "not testable here"
REAL_ROBOT_RHO = Fraction(3, 4)   # paper App. "Real robot": requested local fraction 0.75
REAL_ROBOT_PROFILE = "paper_groot_a6000_jetson"


@dataclass
class Chain:
    """One benchmark chain of the experiment, as the report sees it."""
    name: str                    # instance suffix ("" = the base manifest)
    label: str                   # e.g. "metaworld (mt10)"
    bench: dict                  # evaluate's benchmark.json
    episodes: list[dict]         # evaluate's episodes.csv rows (typed)
    compare: list[dict] = field(default_factory=list)
    longer: list[dict] = field(default_factory=list)
    costs: list[dict] = field(default_factory=list)

    @property
    def prefix(self) -> str:
        """Table-id prefix of this chain's sections ("" for the base chain)."""
        return f"{self.name}." if self.name else ""


def chain_label(name: str, bench: dict) -> str:
    label = bench["name"] + (f" {bench['suite']}" if bench.get("suite") else "")
    if bench.get("eval_placement", "id") != "id":
        label += f" ({bench['eval_placement'].upper()} placements)"
    if bench.get("disturbances"):
        label += ", disturbed"
    if bench.get("base"):
        label += ", learned base"
    return label


def base_policy_name(bench: dict) -> str:
    """The main table's base-policy cell: the scripted teacher, a learned base (architecture, parameters) or
    the remote policy spec."""
    base = bench.get("base")
    if base:
        return f"learned {base['architecture']} ({base['parameters'] / 1e6:.1f} M)"
    policy = bench.get("policy", "")
    return "scripted teacher" if policy == "teacher" else policy


MIN_BASE_SUCCESS = 0.5   # a learned base below this on a suite is reported, not used for retention claims


def weak_suites(ch: "Chain") -> dict[str, float]:
    """Suites where a learned base's VLA-only success is below MIN_BASE_SUCCESS: suite -> success."""
    if not ch.bench.get("base"):
        return {}
    suite_of = ch.bench.get("suite_of") or {}
    agg: dict[str, list[int]] = {}
    for e in ch.episodes:
        if e["family"] == "vla_only":
            agg.setdefault(suite_of.get(e["task"], e["task"]), []).append(int(e["success"]))
    return {s: sum(v) / len(v) for s, v in sorted(agg.items()) if sum(v) / len(v) < MIN_BASE_SUCCESS}


# ---- metrics straight from episode rows -------------------------------------------------------
def condition_stats(episodes: list[dict]) -> dict[str, dict]:
    """condition -> family, rho, n, successes, vla_calls, success_rate, retention, call_reduction (all
    tasks pooled, paper App. B: call reduction = 1 - sum C_hybrid / sum C_VLA-only, failures included)."""
    agg: dict[str, dict] = {}
    for e in episodes:
        a = agg.setdefault(e["condition"], {"family": e["family"], "rho": e["rho"], "n": 0, "s": 0, "v": 0,
                                            "v_succ": 0})
        a["n"] += 1
        a["s"] += int(e["success"])
        a["v"] += int(e["vla_calls"])
        a["v_succ"] += int(e["vla_calls"]) if int(e["success"]) else 0
    ref = next((a for a in agg.values() if a["family"] == "vla_only"), None)
    for a in agg.values():
        a["success_rate"] = a["s"] / a["n"]
        a["retention"] = a["success_rate"] / ref["success_rate"] if ref and ref["s"] else None
        a["call_reduction"] = 1 - a["v"] / ref["v"] if ref and ref["v"] else None
        a["calls_per_success"] = a["v_succ"] / a["s"] if a["s"] else None
    return agg


def select(stats: dict[str, dict], family: str) -> str | None:
    """The selected point of a family (paper §4.1 reports it so): the condition with the largest call
    reduction among those retaining >= 95 % of VLA-only success; ties by success, then the smaller
    condition name, as the baselines table's `best_ulap`. None if none does."""
    ok = [(-s["call_reduction"], -s["success_rate"], c) for c, s in stats.items()
          if s["family"] == family and s["retention"] is not None and s["call_reduction"] is not None
          and s["retention"] >= RETAIN - 1e-12]
    return min(ok)[2] if ok else None


MAIN = [("benchmark", "text"), ("base_policy", "text"), ("episodes", "int"), ("vla_only_success", "percent:1")] + [
    (f"{fam}_{c}", fmt) for fam in ("single", "ensemble")
    for c, fmt in (("condition", "text"), ("success", "percent:1"), ("retention", "percent:1"),
                   ("call_reduction", "percent:1"))]


def main_rows(chains: list[Chain]) -> list[dict]:
    rows = []
    for ch in chains:
        st = condition_stats(ch.episodes)
        ref = next((s for s in st.values() if s["family"] == "vla_only"), None)
        if ref is None:      # no grid in this chain (latency-aware runs only)
            continue
        row = {"benchmark": ch.label, "base_policy": base_policy_name(ch.bench), "chain": ch.name,
               "episodes": ref["n"], "vla_only_success": ref["success_rate"]}
        for fam in ("single", "ensemble"):
            c = select(st, fam)
            row[f"{fam}_condition"] = c or "none >= 95 %"
            for k, src in (("success", "success_rate"), ("retention", "retention"), ("call_reduction", "call_reduction")):
                row[f"{fam}_{k}"] = st[c][src] if c else None
        rows.append(row)
    return rows


REAL_ROBOT = [("placement", "text"), ("base_policy", "text"), ("condition", "text"), ("episodes", "int"), ("successes", "int"),
              ("success_rate", "percent:1"), ("vla_calls_per_success", "fixed:2"), ("R", "percent:1"),
              ("time_per_success_s", "fixed:3"), ("energy_per_success_j", "fixed:2")]


def real_robot_rows(chains: list[Chain]) -> list[dict]:
    """Paper App. "Real robot" (Table physical-single-ensemble): per placement set, VLA-only and the
    single and ensemble predictors at rho = 0.75; R = 1 - mean C_ULAP,success / mean C_VLA,success;
    time and energy per successful episode under the paper's GR00T A6000 + Jetson profile."""
    rows = []
    for ch in chains:
        if ch.bench["name"] != "so101":
            continue
        st = condition_stats(ch.episodes)
        ref = next((c for c, s in st.items() if s["family"] == "vla_only"), None)
        picked = [ref] + [c for c, s in st.items() if s["family"] in ("single", "ensemble")
                          and s["rho"] is not None and Fraction(s["rho"]).limit_denominator(1000) == REAL_ROBOT_RHO]
        priced = {r["condition"]: r for r in ch.costs if r["profile"] == REAL_ROBOT_PROFILE}
        base_cps = st[ref]["calls_per_success"] if ref else None
        for c in [c for c in picked if c]:
            s = st[c]
            cps = s["calls_per_success"]
            rows.append({"placement": ch.bench.get("eval_placement", "id").upper(), "base_policy": base_policy_name(ch.bench),
                         "condition": c, "chain": ch.name,
                         "episodes": s["n"], "successes": s["s"], "success_rate": s["success_rate"],
                         "vla_calls_per_success": cps,
                         "R": 1 - cps / base_cps if cps is not None and base_cps else None,
                         "time_per_success_s": priced.get(c, {}).get("time_per_success_s"),
                         "energy_per_success_j": priced.get(c, {}).get("energy_per_success_j")})
    return rows


LONGER = [("benchmark", "text"), ("scenes", "text"), ("condition", "text"), ("success", "percent:1"),
          ("call_reduction", "percent:1"), ("ulap_condition", "text"), ("ulap_success", "percent:1"),
          ("ulap_call_reduction", "percent:1")]


def longer_rows(chains: list[Chain]) -> list[dict]:
    """Paper App. F across chains: VLA-only executing H' > H actions per call beside the single
    predictor's point with the smallest call reduction at least as large, in disturbed and static scenes."""
    rows = []
    for ch in chains:
        st = condition_stats(ch.episodes)
        for c, s in st.items():
            if s["family"] != "longer_chunk" or s["call_reduction"] is None:
                continue
            m = _matched_single(st, s["call_reduction"])
            rows.append({"benchmark": ch.label, "scenes": "disturbed" if ch.bench.get("disturbances") else "static",
                         "condition": c, "success": s["success_rate"], "call_reduction": s["call_reduction"],
                         "ulap_condition": m or "none", "ulap_success": st[m]["success_rate"] if m else None,
                         "ulap_call_reduction": st[m]["call_reduction"] if m else None})
    return rows


def _matched_single(st: dict[str, dict], call_reduction: float) -> str | None:
    """The single-predictor condition with the smallest call reduction >= `call_reduction` (App. F's
    matched comparison); None if every one removes fewer calls."""
    match = sorted((u["call_reduction"], c) for c, u in st.items() if u["family"] == "single"
                   and u["call_reduction"] is not None and u["call_reduction"] >= call_reduction)
    return match[0][1] if match else None


BASES = [("benchmark", "text"), ("base_policy", "text"), ("parameters", "int"), ("ulap_parameters", "int"),
         ("generated_chunk", "int"), ("demos_per_task", "int"), ("teacher_demo_success", "text"), ("epochs", "text"),
         ("train_examples", "int"), ("train_samples", "int"), ("val_l1", "fixed:4"), ("vla_only_by_suite", "text"), ("retention_claims", "text")]


def base_rows(chains: list[Chain]) -> list[dict]:
    """One row per chain: its base policy (paper §4.1: rows = benchmark x base policy) with what a learned
    base is (parameters beside ULAP's, chunk it generates, demonstrations and training) and its VLA-only
    success per suite; a learned base below 50 % on a suite is not used for retention claims."""
    rows = []
    for ch in chains:
        suite_of = ch.bench.get("suite_of") or {}
        agg: dict[str, list[int]] = {}
        for e in ch.episodes:
            if e["family"] == "vla_only":
                agg.setdefault(suite_of.get(e["task"], e["task"]), []).append(int(e["success"]))
        if not agg:
            continue
        by_suite = "; ".join(f"{s} {sum(v)}/{len(v)}" for s, v in sorted(agg.items()))
        base, weak = ch.bench.get("base") or {}, weak_suites(ch)
        rows.append({"benchmark": ch.label, "base_policy": base_policy_name(ch.bench),
                     "parameters": base.get("parameters"), "ulap_parameters": ch.bench.get("ulap_parameters"),
                     "generated_chunk": base.get("chunk", ch.bench.get("chunk_length")),
                     "demos_per_task": base.get("demos_per_task"),
                     "teacher_demo_success": "; ".join(f"{k} {_pct(v)}" for k, v in
                                                       sorted(base.get("demo_success_rate", {}).items())),
                     "epochs": f"{base['selected_epoch']} of {base['epochs']}" if base else "",
                     "train_examples": base.get("train_examples"),
                     # the training's deterministic cost: examples x epochs (its wall time is volatile)
                     "train_samples": base["train_examples"] * base["epochs"] if base else None,
                     "val_l1": base.get("val_l1"),
                     "vla_only_by_suite": by_suite,
                     "retention_claims": ("not used: " + ", ".join(weak) + " below 50 %") if weak else "used"})
    return rows


# ---- the paper's findings beside ours ----------------------------------------------------------
FINDINGS = [("finding", "text"), ("benchmark", "text"), ("paper", "text"), ("ours", "text"), ("status", "text")]


def _pct(x) -> str:
    return format_value(x, "percent:1")


# the paper's numbers the findings compare with
PAPER_MIN_REDUCTION = 0.453       # §4.1: 45.3-77.3 % fewer VLA calls at >= 95 % retention, lowest benchmark
PAPER_RETENTION = "95.0-98.5 % retention at 45.3-77.3 % fewer calls (four benchmarks)"
PAPER_ENSEMBLE = "mean +0.99 pp (GR00T), +0.68 pp (VLA-JEPA)"        # §4.1, over nine fractions
PAPER_LONGER = ("SmolVLA on LIBERO: H 20 -> 50 open loop 64.88 % -> 50.25 % at 53.4 % fewer calls; VLA-ULAP "
                "65.00 % at 56.9 % (App. F)")
PAPER_DOMINANCE = ("a better observed frontier than ACT, SP-VLA and RT-Cache "
                   "(LIBERO x VLA-JEPA)")                                  # §4.2, the prior-methods comparison figure
PAPER_LATENCY_GAIN = "+11.0 / +15.5 pp (LIBERO-Safety, two tasks)"       # §4.5, Table ulap-safety
PAPER_REAL_ROBOT = "R = 70.3 % / 71.9 % (ping-pong / glue-stick), more successes than GR00T-only"   # §4.6
ALPHA = 0.05


def _finding(finding: str, benchmark: str, paper: str, ours: str, reproduced: bool | None) -> dict:
    status = NOT_TESTABLE if reproduced is None else REPRODUCED if reproduced else NOT_REPRODUCED
    return {"finding": finding, "benchmark": benchmark, "paper": paper, "ours": ours, "status": status}


def _retention_finding(ch: Chain, st: dict) -> dict:
    weak = weak_suites(ch)
    if weak:
        return _finding(">= 95 % retention with >= 45 % fewer VLA calls", ch.label, PAPER_RETENTION,
                        "learned base below 50 % VLA-only success on " + ", ".join(
                            f"{s} ({_pct(v)})" for s, v in weak.items()) + ": not used for retention claims", None)
    best = [(st[c]["call_reduction"], fam, c) for fam in ("single", "ensemble") if (c := select(st, fam))]
    if not best:
        return _finding(">= 95 % retention with >= 45 % fewer VLA calls", ch.label, PAPER_RETENTION,
                        "no fraction keeps >= 95 % retention", False)
    cr, _, c = max(best)
    return _finding(">= 95 % retention with >= 45 % fewer VLA calls", ch.label, PAPER_RETENTION,
                    f"{c}: {_pct(st[c]['retention'])} retention at {_pct(cr)} fewer calls", cr >= PAPER_MIN_REDUCTION)


def _ensemble_finding(ch: Chain) -> dict | None:
    pairs = [r for r in ch.compare if r["task"] == "ALL" and (r["family_a"], r["family_b"]) == ("single", "ensemble")]
    if not pairs:
        return None
    gains = [(r["successes_b"] - r["successes_a"]) / r["episodes"] for r in pairs]
    mean = sum(gains) / len(gains)
    low_p = min(r["holm_p"] for r in pairs if r["holm_p"] is not None)
    return _finding("the ensemble adds success on average across fractions", ch.label, PAPER_ENSEMBLE,
                    f"mean {format_value(mean, 'pp:2')} over {len(gains)} fractions (min Holm p {low_p:.2g})", mean > 0)


def _paired(ch: Chain, a: str, b: str) -> tuple[int, int, int]:
    """(pairs, b_count, c_count) of conditions a and b over the initial states both ran (exact McNemar)."""
    out = {c: {(e["task"], e["init_id"]): int(e["success"]) for e in ch.episodes if e["condition"] == c} for c in (a, b)}
    keys = sorted(set(out[a]) & set(out[b]))
    wins_a, wins_b = discordant_counts([out[a][k] for k in keys], [out[b][k] for k in keys])
    return len(keys), wins_a, wins_b


def _longer_findings(ch: Chain, st: dict) -> list[dict]:
    """Paper App. F on this chain. A scripted teacher plans on an exact copy of the simulator, so its long
    chunks do not go stale: not testable, its H' numbers shown. A learned base: each H' against the
    single-predictor point with the smallest call reduction at least as large, exact McNemar over the
    shared initial states; reproduced when VLA-ULAP succeeds more often with p < ALPHA."""
    longer = [c for c, s in st.items() if s["family"] == "longer_chunk"]
    if not longer:
        return []
    scenes = "disturbed" if ch.bench.get("disturbances") else "static"
    ref = next((c for c, s in st.items() if s["family"] == "vla_only"), None)
    if not ch.bench.get("base"):
        shown = ([f"H'={ch.bench.get('chunk_length', '')} {_pct(st[ref]['success_rate'])}"] if ref else []) + [
            f"{c.removeprefix('longer_')} {_pct(st[c]['success_rate'])} at {_pct(st[c]['call_reduction'])} fewer calls"
            for c in sorted(longer, key=lambda c: st[c]["call_reduction"] or 0)]
        return [_finding("local prediction beats longer open-loop chunks", ch.label, PAPER_LONGER,
                         f"teacher alone ({scenes}): " + "; ".join(shown) + " -- the teacher plans on an exact "
                         f"simulator copy, so its chunks never go stale", None)]
    out = []
    for c in sorted(longer, key=lambda c: st[c]["call_reduction"] or 0):
        h = st[c]
        if h["call_reduction"] is None:
            continue
        m = _matched_single(st, h["call_reduction"])
        if m is None:
            out.append(_finding("local prediction beats longer open-loop chunks", ch.label, PAPER_LONGER,
                                f"{c}: no single-predictor point removes {_pct(h['call_reduction'])} of the calls", None))
            continue
        n, ulap_wins, long_wins = _paired(ch, m, c)
        p = mcnemar_exact(ulap_wins, long_wins)
        out.append(_finding("local prediction beats longer open-loop chunks", ch.label, PAPER_LONGER,
                            f"{m} {_pct(st[m]['success_rate'])} at {_pct(st[m]['call_reduction'])} vs {c} "
                            f"{_pct(h['success_rate'])} at {_pct(h['call_reduction'])} ({scenes}; exact McNemar "
                            f"{ulap_wins}:{long_wins} of {n} pairs, p {p:.2g})",
                            st[m]["success_rate"] > h["success_rate"] and p < ALPHA))
    return out


def _dominance_finding(ch: Chain, st: dict) -> dict | None:
    base = [(c, s) for c, s in st.items() if s["family"] in PRIOR_METHODS and s["call_reduction"] is not None]
    if not base:
        return None
    ulap = [s for s in st.values() if s["family"] in ("single", "ensemble") and s["call_reduction"] is not None]
    undominated = [c for c, b in base if not any(u["call_reduction"] >= b["call_reduction"]
                                                 and u["success_rate"] >= b["success_rate"] for u in ulap)]
    methods = ", ".join(sorted({s["family"] for _, s in base}))
    return _finding(f"VLA-ULAP dominates every prior method run ({methods})", ch.label, PAPER_DOMINANCE,
                    f"dominated: all {len(base)}" if not undominated else "not dominated: " + ", ".join(undominated),
                    not undominated)


def _latency_finding(ch: Chain, lat: list[dict]) -> dict | None:
    ulap = [r for r in lat if r["condition"].startswith("latency_ulap")]
    vla = [r for r in lat if r["condition"].startswith("latency_vla_only")]
    if not (ulap and vla):
        return None
    gain, p = ulap[0]["success_rate"] - vla[0]["success_rate"], ulap[0]["mcnemar_p"]
    ours = format_value(gain, "pp:1") + (f" (exact McNemar p {p:.2g})" if p is not None else "")
    return _finding("under VLA delay, VLA-ULAP raises success", ch.label, PAPER_LATENCY_GAIN, ours,
                    gain > 0 and p is not None and p < ALPHA)


def _real_robot_findings(chains: list[Chain]) -> list[dict]:
    robot, out = real_robot_rows(chains), []
    for r in (r for r in robot if r["condition"].startswith("ensemble")):
        ref = next(x for x in robot if x["chain"] == r["chain"] and x["condition"] == "vla_only")
        kept = bool(ref["success_rate"]) and r["success_rate"] / ref["success_rate"] >= RETAIN - 1e-12
        out.append(_finding("real-robot protocol: rho 0.75 ensemble keeps success, R ~ 70 %",
                            f"so101 ({r['placement']}, {r['base_policy']})", PAPER_REAL_ROBOT,
                            f"{r['successes']}/{r['episodes']} vs VLA-only {ref['successes']}/{ref['episodes']}, "
                            f"R = {_pct(r['R'])}", kept))
    return out


def findings(chains: list[Chain], latency_rows: dict[str, list[dict]] | None = None) -> list[dict]:
    """The paper's findings beside this run's, per chain, each reproduced / not reproduced / not testable."""
    latency_rows = latency_rows or {}
    out = []
    for ch in chains:
        st = condition_stats(ch.episodes)
        out += [f for f in (_retention_finding(ch, st), _ensemble_finding(ch)) if f is not None]
        out += _longer_findings(ch, st)
        out += [f for f in (_dominance_finding(ch, st), _latency_finding(ch, latency_rows.get(ch.name) or []))
                if f is not None]
    out += _real_robot_findings(chains)
    if not any(latency_rows.values()):
        out.append(_finding("under VLA delay, VLA-ULAP raises success", "-", PAPER_LATENCY_GAIN,
                            "no latency-aware runs in this manifest (they need a 5-from-5 predictor: make latency)",
                            None))
    return out


# ---- verification -----------------------------------------------------------------------------
def verify_overview(md_text: str, chains: list[Chain]) -> list[str]:
    """Re-read the main and real-robot tables from report.md and recompute each derived number from the
    episode rows with ulap.report.verify.recompute (independent of the code that built the tables),
    including that the printed selection is the largest call reduction at >= 95 % retention."""
    tables = {t["id"]: t for t in parse_markdown_tables(md_text)}
    if "main" not in tables:
        return ["report.md has no table with id 'main'"]
    problems, checked = [], 0

    def check(table_id: str, ident: str, col: str, printed: str, value, fmt: str) -> None:
        nonlocal checked
        checked += 1
        if printed != format_value(value, fmt):
            problems.append(f"table {table_id}: {ident} {col} printed {printed}, recomputed {format_value(value, fmt)}")

    by_label = {c.label: c for c in chains}
    # every chain with a VLA-only grid has a main row; a latency-only chain has none (main_rows)
    expected = {c.label for c in chains if any(e["family"] == "vla_only" for e in c.episodes)}
    problems += [f"table main: chain {label!r} has a VLA-only grid but no row"
                 for label in sorted(expected - {cell["benchmark"] for cell in _cells(tables["main"])})]
    for cell in _cells(tables["main"]):
        ch = by_label.get(cell["benchmark"])
        if ch is None:
            problems.append(f"table main: row {cell['benchmark']!r} is no chain of this experiment")
            continue
        want = _main_truth(ch)
        for col, f in MAIN[2:]:
            check("main", cell["benchmark"], col, cell[col], want[col], f)
    for cell in _cells(tables.get("real_robot")):
        ident = f"{cell['placement']}/{cell['base_policy']}/{cell['condition']}"
        ch = next((c for c in chains if c.bench["name"] == "so101" and base_policy_name(c.bench) == cell["base_policy"]
                   and c.bench.get("eval_placement", "id").upper() == cell["placement"]), None)
        want = _real_robot_truth(ch.episodes if ch else [], cell["condition"])
        if want is None:
            problems.append(f"table real_robot: row {ident} has no episodes")
            continue
        for col, f in REAL_ROBOT[3:8]:
            check("real_robot", ident, col, cell[col], want[col], f)
    for cell in _cells(tables.get("longer_scenes")):
        ch = by_label.get(cell["benchmark"])
        truth = recompute(ch.episodes) if ch else {}
        for cond, cols in ((cell["condition"], ("success", "call_reduction")),
                           (cell["ulap_condition"], ("ulap_success", "ulap_call_reduction"))):
            if cond == "none":
                continue
            want = truth.get((cond, "ALL"))
            if want is None:
                problems.append(f"table longer_scenes: {cell['benchmark']}/{cond} has no episodes")
                continue
            for col, src in zip(cols, ("success_rate", "call_reduction")):
                check("longer_scenes", f"{cell['benchmark']}/{cond}", col, cell[col], want[src], "percent:1")
    for cell in _cells(tables.get("bases")):
        if cell["train_samples"] == format_value(None):
            continue                                  # a teacher or remote VLA: no training
        try:
            epochs, examples = int(cell["epochs"].split(" of ")[1]), int(cell["train_examples"])
        except (IndexError, ValueError):
            problems.append(f"table bases: {cell['benchmark']} epochs {cell['epochs']!r} / train_examples "
                            f"{cell['train_examples']!r}: expected 'S of E' and an integer")
            continue
        check("bases", cell["benchmark"], "train_samples", cell["train_samples"], examples * epochs, "int")
    if expected and not checked:
        problems.append("no derived numbers found to verify in the main table")
    return problems


def _cells(table: dict | None) -> list[dict]:
    """A parsed report table's rows as column -> printed cell (none for an absent table)."""
    return [dict(zip(table["columns"], row)) for row in table["rows"]] if table else []


def _main_truth(ch: Chain) -> dict:
    """One chain's main-table row recomputed by verify.recompute, the selection included."""
    truth = recompute(ch.episodes)
    family = {e["condition"]: e["family"] for e in ch.episodes}
    ref = truth.get(("vla_only", "ALL"))
    want = {"episodes": sum(1 for e in ch.episodes if e["condition"] == "vla_only") or None,
            "vla_only_success": ref["success_rate"] if ref else None}
    for fam in ("single", "ensemble"):
        ok = [(-t["call_reduction"], -t["success_rate"], c) for (c, task), t in truth.items() if task == "ALL"
              and family[c] == fam and t["retention"] is not None and t["call_reduction"] is not None
              and t["retention"] >= RETAIN - 1e-12]
        c = min(ok)[2] if ok else None
        want[f"{fam}_condition"] = c or "none >= 95 %"
        for k, src in (("success", "success_rate"), ("retention", "retention"), ("call_reduction", "call_reduction")):
            want[f"{fam}_{k}"] = truth[(c, "ALL")][src] if c else None
    return want


def _real_robot_truth(episodes: list[dict], condition: str) -> dict | None:
    """A real-robot-table row from the episodes: success, VLA calls per success, R (None: no episodes)."""
    eps = [e for e in episodes if e["condition"] == condition]
    ref = [e for e in episodes if e["condition"] == "vla_only"]
    if not eps or not ref:
        return None
    wins = [e for e in eps if int(e["success"])]
    ref_wins = [e for e in ref if int(e["success"])]
    cps = sum(e["vla_calls"] for e in wins) / len(wins) if wins else None
    ref_cps = sum(e["vla_calls"] for e in ref_wins) / len(ref_wins) if ref_wins else None
    return {"episodes": len(eps), "successes": len(wins), "success_rate": len(wins) / len(eps),
            "vla_calls_per_success": cps, "R": 1 - cps / ref_cps if cps is not None and ref_cps else None}


# ---- the opening screen -----------------------------------------------------------------------
def opening_sections(chains: list[Chain], latency: dict[str, list[dict]], figure: list | None,
                     keys: list[str]) -> list[dict]:
    """Main table, main frontier figure, findings, and (with SO-101 chains) the real-robot table."""
    rows = main_rows(chains)
    found = findings(chains, latency)
    counts = {s: sum(f["status"] == s for f in found) for s in (REPRODUCED, NOT_REPRODUCED, NOT_TESTABLE)}
    text = [f"{len(chains)} benchmark chain(s). Selected point per family: the largest VLA-call reduction that "
            f"keeps >= 95 % of VLA-only success (paper §4.1 reports its points so); 'none >= 95 %' when no "
            f"fraction does. Base policy: the scripted privileged-state teacher or a learned visuomotor base "
            f"(\"Base policies\" below) standing in for the VLA.",
            "Findings: " + ", ".join(f"{n} {s}" for s, n in counts.items()) + "."]
    out = [{"title": "Main results across benchmarks", "text": text,
            "tables": [table("main", "Main table: benchmark x base policy (success, retention vs VLA-only, "
                             "call reduction; all tasks of the chain pooled)", rows, MAIN, keys)],
            "figures": figure or []},
           {"title": "Base policies",
            "text": "The VLA of each chain: a scripted privileged-state teacher (plans on an exact simulator copy; "
                    "the reference), or a learned visuomotor base that sees only the two camera views, the "
                    "proprioception and the task, behaviour-cloned on teacher demonstrations (ulap/learned). "
                    "Training cost: train_samples = training examples x epochs, the same on every machine; its "
                    "wall time is a measurement of one machine, so it lives in the base artifact's volatile "
                    "timing.json and `ulap status` (README, Timings).",
            "tables": [table("bases", "Base policy per chain: size beside ULAP's, training, VLA-only success per "
                             "suite", base_rows(chains), BASES, keys)]},
           {"title": "The paper's findings beside ours",
            "tables": [table("findings", "Paper finding, its number, ours, and whether it reproduces here",
                             found, FINDINGS, keys)]}]
    longer = longer_rows(chains)
    if longer and len({r["scenes"] for r in longer}) > 1:
        out.append({"title": "Longer open-loop chunks vs local prediction, with and without disturbances (paper App. F)",
                    "text": "Static scenes never make a privileged plan stale, so executing longer chunks costs nothing "
                            "there; seeded pushes and actuation noise (benchmark.disturbances) make the stale tail "
                            "of a long chunk miss. Each H' row sits beside the single-predictor point with the "
                            "smallest call reduction at least as large.",
                    "tables": [table("longer_scenes", "VLA-only with H' actions per call vs VLA-ULAP, disturbed and "
                                     "static scenes", longer, LONGER, keys)]})
    robot = real_robot_rows(chains)
    if robot:
        out.append({"title": "SO-101 in the paper's real-robot protocol (App. \"Real robot\")",
                    "text": "Train placements (ID) vs held-out placements (OOD); rho = 0.75; single vs ensemble; "
                            "R = 1 - mean VLA calls per successful episode / VLA-only's (the paper's formula); time "
                            f"and energy per successful episode under the {REAL_ROBOT_PROFILE} profile.",
                    "tables": [table("real_robot", "Real-robot style evaluation on SO-101", robot, REAL_ROBOT, keys)]})
    return out
