"""Variants against the base manifest (paper App. "Ablation studies"): one frontier table, the paper's
finding beside ours, and the recomputation check of every printed number.

For each variant and predictor family present in both evaluations, per local fraction rho: success of
the base and of the variant on the SAME (task, init_id) pairs, each one's VLA-call reduction relative to
its own VLA-only condition (1 - sum C / sum C_VLA-only over all paired episodes, failures included,
paper App. B), the discordant counts (base_wins = base succeeded and variant failed, variant_wins the
reverse), the two-sided exact McNemar p-value and the Holm-adjusted one across the fractions of that
variant and family, as the paper does for the backbone-scale ablation ("two-sided exact McNemar
tests, Holm correction across the nine fractions; all adjusted p > 0.71").
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from fractions import Fraction
from typing import Iterable, Mapping

from ulap.analysis.stats import discordant_counts, holm, mcnemar_exact
from ulap.analysis.summary import RETENTION_BAR, parse_episode
from ulap.control.schedulers import format_fraction
from ulap.io.tables import Table
from ulap.report.figures.variants import build_variants
from ulap.report.render import format_value, parse_markdown_tables
from ulap.report.tables import table

FAMILIES = ("single", "ensemble")
ALPHA = 0.05
RETAINED = Fraction(str(RETENTION_BAR))     # exactly 95/100
FRONTIER_ID, FINDINGS_ID, CLIFF_ID = "variants_frontier", "variants_findings", "variants_cliff"

# Ablation topics, each one comparison figure (paper App. "Ablation studies": input ablations, token
# grid, backbone scale); a variant belongs to the topic that owns every key it overrides.
TOPICS = (("inputs", "Input ablations", ("train.model.state_mlp", "train.model.history")),
          ("token_grid", "Spatial visual-token resolution", ("encode.grid",)),
          ("backbone", "Vision-backbone scale", ("encode.encoder",)),
          ("budget", "Training budget", ("train.epochs", "train.warmup_epochs")))

VARIANTS = Table("variants.csv", (
    ("variant", "str"), ("family", "str"), ("rho", "str"), ("condition", "str"), ("episodes", "int"),
    ("base_successes", "int"), ("variant_successes", "int"), ("base_success_rate", "float"),
    ("variant_success_rate", "float"), ("base_call_reduction", "float?"), ("variant_call_reduction", "float?"),
    ("base_wins", "int"), ("variant_wins", "int"), ("mcnemar_p", "float"), ("holm_p", "float")))
FINDINGS = Table("variants_findings.csv", (
    ("variant", "str"), ("overrides", "str"), ("paper", "str"), ("fractions", "int"), ("base_higher", "int"),
    ("variant_higher", "int"), ("significant", "int"), ("min_holm_p", "float?"), ("ours", "str"),
    ("verdict", "str")))

CLIFF = Table("variants_cliff.csv", (
    ("variant", "str"), ("family", "str"), ("overrides", "str"), ("episodes", "int"),
    ("vla_only_success_rate", "float"), ("fractions", "int"), ("held_to", "str"),
    ("held_call_reduction", "float?"), ("cliff_rho", "str"), ("cliff_success_rate", "float?"),
    ("cliff_retention", "float?")))

FRONTIER_SPEC = [("variant", "text"), ("family", "text"), ("rho", "text"), ("episodes", "int"),
                 ("base_success_rate", "percent:1"), ("variant_success_rate", "percent:1"),
                 ("base_call_reduction", "percent:1"), ("variant_call_reduction", "percent:1"),
                 ("base_wins", "int"), ("variant_wins", "int"), ("mcnemar_p", "sci:2"), ("holm_p", "sci:2")]
FINDINGS_SPEC = [("variant", "text"), ("overrides", "text"), ("paper", "text"), ("fractions", "int"),
                 ("base_higher", "int"), ("variant_higher", "int"), ("significant", "int"),
                 ("min_holm_p", "sci:2"), ("ours", "text"), ("verdict", "text")]
CLIFF_SPEC = [("variant", "text"), ("family", "text"), ("overrides", "text"), ("episodes", "int"),
              ("vla_only_success_rate", "percent:1"), ("fractions", "int"), ("held_to", "text"),
              ("held_call_reduction", "percent:1"), ("cliff_rho", "text"), ("cliff_success_rate", "percent:1"),
              ("cliff_retention", "percent:1")]
VERIFIED_CLIFF = [c for c, _ in CLIFF_SPEC if c not in ("variant", "family", "overrides")]
VERIFIED_FRONTIER = [c for c, f in FRONTIER_SPEC if f != "text"]
VERIFIED_FINDINGS = ("fractions", "base_higher", "variant_higher", "significant", "min_holm_p")


# ---- the paper's findings (App. "Ablation studies"), keyed by the override a variant makes ----------
def _paper(key: str, value, base: Mapping) -> dict | None:
    """The paper's statement for one override (None: the paper reports no such ablation)."""
    if key == "train.model.state_mlp" and value is False:
        return {"rule": "base_higher", "text": "Removing the state MLP lowers success at all but the smallest local "
                "fraction (App. Ablation studies, input ablations on GR00T N1.7)"}
    if key == "train.model.history" and value is False:
        return {"rule": "history", "text": "With moderate VLA-call reduction (<= 50%) action history yields higher "
                "success; its benefit reverses under aggressive bypass (App. Ablation studies, input ablations)"}
    if key == "encode.grid" and base.get("encode.grid") == 7 and value in (1, 14):
        n = {1: "eight of nine settings", 14: "all nine settings"}[value]
        return {"rule": "base_higher", "text": f"7x7 achieves at least as much call reduction and higher success "
                f"than {value}x{value} at {n} (App. Ablation studies, spatial visual-token resolution)"}
    if key == "encode.encoder" and value != base.get("encode.encoder"):
        return {"rule": "no_difference", "text": "A larger frozen backbone (Theia-Small for Tiny) yields no "
                "statistically significant success difference at any fraction: exact McNemar, Holm across "
                "fractions, all adjusted p > 0.71 (App. Ablation studies, vision-backbone scale)"}
    return None


def topic(overrides: Mapping) -> tuple[str, str]:
    """(name, title) of the ablation topic owning every overridden key; ("other", ...) otherwise."""
    keys = set(overrides)
    for name, title, owned in TOPICS:
        if keys and keys <= set(owned):
            return name, title
    return "other", "Other variants"


def _overrides_text(overrides: Mapping) -> str:
    def show(v):
        return "true" if v is True else "false" if v is False else repr(v) if isinstance(v, str) else str(v)
    return ", ".join(f"{k} = {show(v)}" for k, v in sorted(overrides.items())) or "(none)"


# ---- episodes -> comparison --------------------------------------------------------------------
def _conditions(rows: Iterable[Mapping], where: str) -> dict[str, dict[tuple, dict]]:
    out: dict[str, dict[tuple, dict]] = defaultdict(dict)
    for i, r in enumerate(rows):
        ep = parse_episode(r, f"{where}: episode row {i + 1}")
        key = (ep["task"], ep["init_id"])
        if key in out[ep["condition"]]:
            raise ValueError(f"{where}: condition {ep['condition']}: duplicate episode {key}")
        out[ep["condition"]][key] = ep
    return dict(out)


def _vla_only(conds: dict, where: str) -> dict[tuple, dict]:
    refs = [c for c, eps in conds.items() if next(iter(eps.values()))["family"] == "vla_only"]
    if len(refs) != 1:
        raise ValueError(f"{where}: expected exactly one vla_only condition, found {len(refs)}")
    return conds[refs[0]]


def _reduction(eps: Iterable[dict], ref: Mapping[tuple, dict], keys) -> float | None:
    calls = sum(e["vla_calls"] for e in eps)
    ref_calls = sum(ref[k]["vla_calls"] for k in keys)
    return float(1 - Fraction(calls, ref_calls)) if ref_calls else None


def compare(base_rows, variant_rows, variant: str) -> list[dict]:
    """VARIANTS rows of one variant: per family in both and rho in both, paired on (task, init_id)."""
    base, var = _conditions(base_rows, "base"), _conditions(variant_rows, f"variant {variant}")
    base_ref, var_ref = _vla_only(base, "base"), _vla_only(var, f"variant {variant}")
    out = []
    for cond in sorted(set(base) & set(var)):
        first = next(iter(base[cond].values()))
        if first["family"] not in FAMILIES or first["rho"] is None:
            continue
        b, v = base[cond], var[cond]
        if set(b) != set(v):
            raise ValueError(f"variant {variant}: condition {cond} ran {len(v)} episodes, the base {len(b)}, "
                             f"{len(set(b) ^ set(v))} unpaired; a variant must keep the evaluation initial states")
        for ref, name in ((base_ref, "base"), (var_ref, f"variant {variant}")):
            if not set(b) <= set(ref):
                raise ValueError(f"{name}: condition {cond} has episodes without a vla_only counterpart")
        keys = sorted(b)
        wins, losses = discordant_counts([b[k]["success"] for k in keys], [v[k]["success"] for k in keys])
        n = len(keys)
        out.append({"variant": variant, "family": first["family"], "rho": format_fraction(first["rho"]),
                    "condition": cond, "episodes": n,
                    "base_successes": sum(b[k]["success"] for k in keys),
                    "variant_successes": sum(v[k]["success"] for k in keys),
                    "base_success_rate": float(Fraction(sum(b[k]["success"] for k in keys), n)),
                    "variant_success_rate": float(Fraction(sum(v[k]["success"] for k in keys), n)),
                    "base_call_reduction": _reduction(b.values(), base_ref, keys),
                    "variant_call_reduction": _reduction(v.values(), var_ref, keys),
                    "base_wins": wins, "variant_wins": losses, "mcnemar_p": mcnemar_exact(wins, losses)})
    out.sort(key=lambda r: (FAMILIES.index(r["family"]), Fraction(r["rho"])))
    for fam in FAMILIES:
        mine = [r for r in out if r["family"] == fam]
        for r, adj in zip(mine, holm([r["mcnemar_p"] for r in mine])):
            r["holm_p"] = adj
    return out


def cliffs(episodes: Mapping[str, list[dict]], overrides: Mapping[str, Mapping]) -> list[dict]:
    """CLIFF rows, the base ("") first: per instance and family, how far the local fraction can rise before
    success falls below 95 % of that instance's own VLA-only success. held_to = the largest evaluated rho
    at which it and every smaller one retain >= 95 %; cliff = the first that does not ("none"). Nothing
    without a variant to compare (a latency-only manifest has no VLA-only grid at all)."""
    if len(episodes) < 2:
        return []
    out = []
    for variant, rows in episodes.items():
        conds = _conditions(rows, f"variant {variant}" if variant else "base")
        ref = _vla_only(conds, f"variant {variant}" if variant else "base")
        ref_success, ref_calls = Fraction(sum(e["success"] for e in ref.values()), len(ref)), \
            sum(e["vla_calls"] for e in ref.values())
        by_family: dict[str, list] = defaultdict(list)
        for cond, eps in conds.items():
            first = next(iter(eps.values()))
            if first["family"] in FAMILIES and first["rho"] is not None:
                if set(eps) != set(ref):
                    raise ValueError(f"variant {variant or '(base)'}: condition {cond} is not on the VLA-only "
                                     f"condition's initial states")
                by_family[first["family"]].append((first["rho"], eps))
        for fam in sorted(by_family, key=FAMILIES.index):
            held, cliff = None, None
            for rho, eps in sorted(by_family[fam], key=lambda t: t[0]):
                success = Fraction(sum(e["success"] for e in eps.values()), len(eps))
                if ref_success and success / ref_success < RETAINED:
                    cliff = (rho, success, success / ref_success)
                    break
                held = (rho, eps)
            calls = sum(e["vla_calls"] for e in held[1].values()) if held else None
            out.append({"variant": variant or "(base)", "family": fam,
                        "overrides": _overrides_text(overrides.get(variant, {})), "episodes": len(ref),
                        "vla_only_success_rate": float(ref_success), "fractions": len(by_family[fam]),
                        "held_to": format_fraction(held[0]) if held else "none",
                        "held_call_reduction": float(1 - Fraction(calls, ref_calls)) if held and ref_calls else None,
                        "cliff_rho": format_fraction(cliff[0]) if cliff else "none",
                        "cliff_success_rate": float(cliff[1]) if cliff else None,
                        "cliff_retention": float(cliff[2]) if cliff else None})
    return out


def vla_only_identical(base_rows, variant_rows) -> bool:
    """The base policy alone does not depend on the predictor: its episodes should match exactly."""
    cols = ("task", "init_id", "success", "steps", "vla_calls", "decisions", "schedule")
    pick = lambda rows: sorted(tuple(str(r[c]) for c in cols) for r in rows if r["family"] == "vla_only")  # noqa: E731
    return pick(base_rows) == pick(variant_rows)


def finding(variant: str, overrides: Mapping, rows: list[dict], base_params: Mapping) -> dict:
    """FINDINGS row: the paper's statement for the variant's override and the verdict from `rows`."""
    matched = [(k, p) for k, p in ((k, _paper(k, v, base_params)) for k, v in sorted(overrides.items())) if p]
    n = len(rows)
    higher = sum(r["base_success_rate"] > r["variant_success_rate"] for r in rows)
    lower = sum(r["base_success_rate"] < r["variant_success_rate"] for r in rows)
    sig = [r for r in rows if r["holm_p"] < ALPHA]
    min_p = min((r["holm_p"] for r in rows), default=None)
    out = {"variant": variant, "overrides": _overrides_text(overrides), "fractions": n, "base_higher": higher,
           "variant_higher": lower, "significant": len(sig), "min_holm_p": min_p}
    p_text = "n/a" if min_p is None else format_value(min_p, "sci:2")
    ours = (f"base higher at {higher} of {n} fraction(s), variant higher at {lower}; "
            f"{len(sig)} Holm-adjusted p < {ALPHA} (min {p_text})")
    if not rows:
        return {**out, "paper": matched[0][1]["text"] if len(matched) == 1 else "-", "ours": "no shared conditions",
                "verdict": "no data"}
    if len(matched) != 1:
        why = "no such ablation in the paper" if not matched else "several paper ablations combined"
        return {**out, "paper": f"- ({why})", "ours": ours, "verdict": "no paper counterpart"}
    paper = matched[0][1]
    base_sig = sum(r["base_wins"] > r["variant_wins"] for r in sig)
    var_sig = len(sig) - base_sig
    if paper["rule"] == "no_difference":
        verdict = ("agrees: no significant difference" if not sig else
                   f"disagrees: significant at {len(sig)} fraction(s)")
    elif paper["rule"] == "base_higher":
        if var_sig:
            verdict = f"disagrees: variant significantly better at {var_sig} fraction(s)"
        elif higher * 2 > n:
            verdict = "agrees" + (f", significant at {base_sig} fraction(s)" if base_sig else
                                  " in direction, not significant")
        elif lower * 2 > n:
            verdict = "disagrees in direction" + ("" if sig else ", not significant")
        else:
            verdict = f"inconclusive: base higher at {higher}, variant higher at {lower} of {n} fraction(s)"
    else:   # history: base higher where the base removes <= 50 % of calls, variant higher beyond
        moderate = [r for r in rows if (r["base_call_reduction"] or 0) <= 0.5]
        aggressive = [r for r in rows if (r["base_call_reduction"] or 0) > 0.5]

        def lean(part, want_base):     # +1 the paper's direction, -1 the opposite, 0 no majority / no rows
            b = sum(r["base_success_rate"] > r["variant_success_rate"] for r in part)
            v = sum(r["base_success_rate"] < r["variant_success_rate"] for r in part)
            sign = (2 * b > len(part)) - (2 * v > len(part)) if part else 0
            return sign if want_base else -sign

        mod, agg = lean(moderate, True), lean(aggressive, False)
        word = {1: "yes", 0: "no direction", -1: "no"}
        parts = (f"history helps at <= 50% reduction: {word[mod]} ({len(moderate)} fraction(s)); "
                 f"reverses beyond: {word[agg]} ({len(aggressive)} fraction(s))")
        head = ("agrees" if mod == agg == 1 else "partly agrees" if 1 in (mod, agg) else
                "inconclusive" if mod == agg == 0 else "disagrees")
        verdict = f"{head} in direction ({parts})" + ("" if sig else ", not significant")
    return {**out, "paper": paper["text"], "ours": ours, "verdict": verdict}


def topic_figures(frontier: list[dict], base_rows: list[dict], overrides: Mapping[str, Mapping],
                  keys: Mapping[str, str], out_dir) -> list[dict]:
    """One comparison figure per ablation topic (paper App. "Ablation studies": inputs, token grid,
    backbone; here also the training budget), as render_report figure entries; none without rows."""
    by_topic: dict[tuple[str, str], list[str]] = {}
    for variant, over in overrides.items():
        by_topic.setdefault(topic(over), []).append(variant)
    out = []
    for (name, title), members in by_topic.items():
        rows = [r for r in frontier if r["variant"] in members]
        if not rows:
            continue
        refs = [r for r in base_rows if r["family"] == "vla_only"]    # compare() found exactly one
        build_variants(rows, sum(int(r["success"]) for r in refs) / len(refs), out_dir, name=f"variants_{name}",
                       title=title)
        out.append({"caption": f"{title}: {', '.join(members)} (one colour each) against the base (orange) over "
                               "the local fractions; star and dashed line: the base's VLA-only success; green/amber: "
                               ">= 95 % / 90-95 % retention.",
                    "png": str(Path(out_dir) / f"variants_{name}.png"),
                    "svg": str(Path(out_dir) / f"variants_{name}.svg"),
                    "source_keys": [keys[v] for v in ["", *members]]})
    return out


# ---- the report --------------------------------------------------------------------------------
def sections(manifest: str, frontier: list[dict], findings: list[dict], keys: dict[str, str],
             identical: dict[str, bool], figures: list[dict], cliff: list[dict] = ()) -> list[dict]:
    """render.render_report sections: the frontier comparison (one figure per ablation topic), the
    findings, and where success falls off per variant (keys: variant -> key16)."""
    if not keys or len(keys) == 1:
        return [{"title": "Variants", "text": f"Manifest {manifest} declares no [variants.*]: nothing to compare.",
                 "tables": [table(FRONTIER_ID, "Base vs variant per local fraction", [], FRONTIER_SPEC,
                                  list(keys.values()))]}]
    same = [v for v, ok in identical.items() if ok]
    differ = [v for v, ok in identical.items() if not ok]
    notes = [f"Manifest {manifest}: the base manifest against {len(keys) - 1} variant(s), each on the same "
             f"(task, initial state) pairs. Success rates and VLA-call reductions (1 - sum C / sum C_VLA-only over "
             f"all paired episodes, failures included; each against its own VLA-only condition); base_wins = "
             f"the base succeeded and the variant failed, variant_wins the reverse; two-sided exact McNemar, "
             f"Holm across the fractions of each variant and family (paper App. Ablation studies).",
             "VLA-only episodes identical to the base's in: " + (", ".join(same) or "none")
             + (f"; different in: {', '.join(differ)}" if differ else "") + "."]
    return [{"title": "Variants vs the base: success and VLA-call reduction per local fraction", "text": notes,
             "tables": [table(FRONTIER_ID, "Base vs variant per local fraction", frontier, FRONTIER_SPEC,
                              list(keys.values()))], "figures": list(figures)},
            {"title": "Where success falls off",
             "text": ["Per instance and family: held_to is the largest local fraction up to which every "
                      "evaluated fraction keeps >= 95 % of the instance's own VLA-only success, with the VLA-call "
                      "reduction there; cliff_rho is the first fraction that does not, with its success and "
                      "retention (success / VLA-only success). For a training-budget sweep this is where the "
                      "cliff moves with the epochs."],
             "tables": [table(CLIFF_ID, "Retention >= 95 % per instance and family", list(cliff), CLIFF_SPEC,
                              list(keys.values()))]},
            {"title": "The paper's ablation findings beside ours",
             "text": ["Verdicts: direction = which success rate is higher at most fractions; significance = "
                      f"Holm-adjusted McNemar p < {ALPHA}. With tens of episodes per fraction a direction "
                      "without significance is weak evidence either way."],
             "tables": [table(FINDINGS_ID, "Paper vs this run, per variant", findings, FINDINGS_SPEC,
                              list(keys.values()))]}]


# ---- verification (house style: ulap/report/verify.py) -----------------------------------------
def recompute(episodes: dict[str, list[dict]]) -> dict[tuple, dict]:
    """(variant, family, rho) -> every number of the frontier table, straight from the episode rows of the
    base ("") and each variant, by a separate path from `compare`."""
    def groups(rows):
        out = defaultdict(dict)
        for r in rows:
            out[(r["family"], str(r["rho"]))][(r["task"], r["init_id"])] = r
        return out

    base = groups(episodes[""])
    truth = {}
    for variant, rows in episodes.items():
        if not variant:
            continue
        var = groups(rows)
        bref = next(g for (f, _), g in base.items() if f == "vla_only")
        vref = next(g for (f, _), g in var.items() if f == "vla_only")
        per_family = defaultdict(list)
        for (fam, rho), b in base.items():
            if fam not in FAMILIES or (fam, rho) not in var:
                continue
            v = var[(fam, rho)]
            keys = sorted(b)
            bs = [int(b[k]["success"]) for k in keys]
            vs = [int(v[k]["success"]) for k in keys]
            wins = sum(x == 1 and y == 0 for x, y in zip(bs, vs))
            losses = sum(x == 0 and y == 1 for x, y in zip(bs, vs))
            cb, cv = sum(int(b[k]["vla_calls"]) for k in keys), sum(int(v[k]["vla_calls"]) for k in keys)
            rb, rv = sum(int(bref[k]["vla_calls"]) for k in keys), sum(int(vref[k]["vla_calls"]) for k in keys)
            row = {"episodes": len(keys), "base_success_rate": sum(bs) / len(keys),
                   "variant_success_rate": sum(vs) / len(keys),
                   "base_call_reduction": 1 - cb / rb if rb else None,
                   "variant_call_reduction": 1 - cv / rv if rv else None,
                   "base_wins": wins, "variant_wins": losses, "mcnemar_p": mcnemar_exact(wins, losses)}
            truth[(variant, fam, format_fraction(Fraction(rho)))] = row
            per_family[fam].append(row)
        for rows_ in per_family.values():
            for row, adj in zip(rows_, holm([r["mcnemar_p"] for r in rows_])):
                row["holm_p"] = adj
    return truth


def recompute_cliffs(episodes: dict[str, list[dict]]) -> dict[tuple, dict]:
    """(variant label, family) -> every number of the cliff table, in integer arithmetic from the rows."""
    truth = {}
    for variant, rows in episodes.items():
        ref = [r for r in rows if r["family"] == "vla_only"]
        n_ref, s_ref, c_ref = len(ref), sum(int(r["success"]) for r in ref), sum(int(r["vla_calls"]) for r in ref)
        per = defaultdict(lambda: defaultdict(list))
        for r in rows:
            if r["family"] in FAMILIES and str(r["rho"]) not in ("", "None"):
                per[r["family"]][Fraction(str(r["rho"]))].append(r)
        for fam, by_rho in per.items():
            held = cliff = None
            for rho in sorted(by_rho):
                eps = by_rho[rho]
                s = sum(int(r["success"]) for r in eps)
                if 100 * s * n_ref < 95 * s_ref * len(eps):        # s/n < 0.95 * s_ref/n_ref
                    cliff = (rho, s / len(eps), (s * n_ref) / (len(eps) * s_ref))
                    break
                held = (rho, sum(int(r["vla_calls"]) for r in eps))
            truth[(variant or "(base)", fam)] = {
                "episodes": n_ref, "vla_only_success_rate": s_ref / n_ref if n_ref else None,
                "fractions": len(by_rho), "held_to": format_fraction(held[0]) if held else "none",
                "held_call_reduction": 1 - held[1] / c_ref if held and c_ref else None,
                "cliff_rho": format_fraction(cliff[0]) if cliff else "none",
                "cliff_success_rate": cliff[1] if cliff else None, "cliff_retention": cliff[2] if cliff else None}
    return truth


def verify(md_text: str, episodes: dict[str, list[dict]]) -> list[str]:
    """Every derived number of the frontier, findings and cliff tables of report.md, recomputed from episodes."""
    truth = recompute(episodes)
    tables = {t["id"]: t for t in parse_markdown_tables(md_text)}
    problems, checked = [], 0
    if CLIFF_ID in tables:
        cliff, cfmt, seen = recompute_cliffs(episodes), dict(CLIFF_SPEC), set()
        for row in tables[CLIFF_ID]["rows"]:
            cell = dict(zip(tables[CLIFF_ID]["columns"], row))
            ident = (cell["variant"], cell["family"])
            seen.add(ident)
            if ident not in cliff:
                problems.append(f"table {CLIFF_ID}: row {'/'.join(ident)} has no episodes")
                continue
            for c in VERIFIED_CLIFF:
                checked += 1
                want = format_value(cliff[ident][c], cfmt[c])
                if cell[c] != want:
                    problems.append(f"table {CLIFF_ID}: {'/'.join(ident)} {c} printed {cell[c]}, recomputed {want}")
        problems += [f"table {CLIFF_ID}: row {'/'.join(i)} recomputed from episodes, not printed"
                     for i in sorted(set(cliff) - seen)]
    elif len(episodes) > 1:
        problems.append(f"report.md has no table with id {CLIFF_ID!r}")
    if FRONTIER_ID not in tables:
        return [f"report.md has no table with id {FRONTIER_ID!r}"]
    fmt = dict(FRONTIER_SPEC)
    printed = set()
    for row in tables[FRONTIER_ID]["rows"]:
        cell = dict(zip(tables[FRONTIER_ID]["columns"], row))
        ident = (cell["variant"], cell["family"], cell["rho"])
        printed.add(ident)
        want = truth.get(ident)
        if want is None:
            problems.append(f"table {FRONTIER_ID}: row {'/'.join(ident)} has no episodes")
            continue
        for c in VERIFIED_FRONTIER:
            checked += 1
            if cell[c] != format_value(want[c], fmt[c]):
                problems.append(f"table {FRONTIER_ID}: {'/'.join(ident)} {c} printed {cell[c]}, "
                                f"recomputed {format_value(want[c], fmt[c])}")
    for ident in sorted(set(truth) - printed):
        problems.append(f"table {FRONTIER_ID}: row {'/'.join(ident)} recomputed from episodes, not printed")
    if FINDINGS_ID in tables:
        ffmt = dict(FINDINGS_SPEC)
        for row in tables[FINDINGS_ID]["rows"]:
            cell = dict(zip(tables[FINDINGS_ID]["columns"], row))
            mine = [r for k, r in truth.items() if k[0] == cell["variant"]]
            want = {"fractions": len(mine),
                    "base_higher": sum(r["base_success_rate"] > r["variant_success_rate"] for r in mine),
                    "variant_higher": sum(r["base_success_rate"] < r["variant_success_rate"] for r in mine),
                    "significant": sum(r["holm_p"] < ALPHA for r in mine),
                    "min_holm_p": min((r["holm_p"] for r in mine), default=None)}
            for c in VERIFIED_FINDINGS:
                checked += 1
                if cell[c] != format_value(want[c], ffmt[c]):
                    problems.append(f"table {FINDINGS_ID}: {cell['variant']} {c} printed {cell[c]}, "
                                    f"recomputed {format_value(want[c], ffmt[c])}")
    elif len(episodes) > 1:
        problems.append(f"report.md has no table with id {FINDINGS_ID!r}")
    if not checked and len(episodes) > 1:
        problems.append("no derived numbers found to verify in report.md")
    return problems
