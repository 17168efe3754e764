"""`variants` stage (gathers every variant's `evaluate`): the base manifest against each variant on one
frontier table with exact McNemar + Holm per fraction, one figure per ablation topic, where success
falls below 95 % retention per variant, and the paper's ablation findings beside ours (paper App. "Ablation studies"). Every printed number is re-read from report.md and
recomputed from the episode rows; any difference fails the stage. Exported as variants.html /
variants.md next to the main report."""
from __future__ import annotations

from ulap.io.tables import EPISODES
from ulap.report.figures.variants import build_variants
from ulap.report.render import parse_markdown_tables, render_report
from ulap.report.variants import (CLIFF, FINDINGS, VARIANTS, cliffs, compare, finding, sections, topic, verify,
                                  vla_only_identical)


def run(ctx):
    instances = ctx.instances("evaluate")
    episodes = {v: EPISODES.read(a.file("episodes.csv")) for v, a in instances.items()}
    base_params = {k: ctx.params["encode"][k.split(".")[1]] for k in ("encode.grid", "encode.encoder")}
    frontier, findings, identical = [], [], {}
    for variant in [v for v in instances if v]:
        rows = compare(episodes[""], episodes[variant], variant)
        frontier += rows
        for fam in sorted({r["family"] for r in rows}):
            mine = [r for r in rows if r["family"] == fam]
            findings.append(dict(finding(variant, ctx.variant_overrides.get(variant, {}), mine, base_params),
                                 variant=variant if len(rows) == len(mine) else f"{variant} ({fam})"))
        if not rows:
            findings.append(finding(variant, ctx.variant_overrides.get(variant, {}), [], base_params))
        identical[variant] = vla_only_identical(episodes[""], episodes[variant])
        ctx.count(f"vla_only_identical/{variant}", identical[variant])
        ctx.require(f"{variant}: compared on the base's initial states", bool(rows),
                    f"variant {variant} shares no fixed-fraction condition with the base")
    cliff = cliffs(episodes, ctx.variant_overrides)
    VARIANTS.write(ctx.out / "variants.csv", frontier)
    FINDINGS.write(ctx.out / "variants_findings.csv", findings)
    CLIFF.write(ctx.out / "variants_cliff.csv", cliff)
    refs = [r for r in episodes[""] if r["family"] == "vla_only"]
    baseline = sum(r["success"] for r in refs) / len(refs)
    figures, by_topic = [], {}
    for variant in [v for v in instances if v]:
        by_topic.setdefault(topic(ctx.variant_overrides.get(variant, {})), []).append(variant)
    for (name, title), members in by_topic.items():
        rows = [r for r in frontier if r["variant"] in members]
        if not rows:
            continue
        build_variants(rows, baseline, ctx.out / "figures", name=f"variants_{name}", title=title)
        figures.append({"caption": f"{title}: {', '.join(members)} (one colour each) against the base (orange) "
                                   "over the local fractions; star and dashed line: the base's VLA-only success; "
                                   "green/amber: >= 95 % / 90-95 % retention.",
                        "png": str(ctx.out / "figures" / f"variants_{name}.png"),
                        "svg": str(ctx.out / "figures" / f"variants_{name}.svg"),
                        "source_keys": [instances[v].key[:16] for v in ["", *members]]})
    ctx.count("figures", len(figures))
    keys = {v: a.key[:16] for v, a in instances.items()}
    render_report(ctx.params["report"]["title"] + ": variants",
                  sections(ctx.manifest.name, frontier, findings, keys, identical, figures, cliff), ctx.out)
    md = (ctx.out / "report.md").read_text()
    problems = verify(md, episodes)
    ctx.require("variant numbers recomputed from episodes", not problems, "; ".join(problems[:3]))
    ctx.count("variants", len(instances) - 1)
    ctx.count("rows", len(frontier))
    ctx.count("tables", len(parse_markdown_tables(md)))
