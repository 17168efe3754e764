"""`variants` stage (gathers every variant's `evaluate`): the base manifest against each variant on one
frontier table with exact McNemar + Holm per fraction, one figure per ablation topic, where success
falls below 95 % retention per variant, and the paper's ablation findings beside ours (paper App. "Ablation studies"). Every printed number is re-read from report.md and
recomputed from the episode rows; any difference fails the stage. Exported as variants.html /
variants.md next to the main report."""
from __future__ import annotations

from ulap.io.tables import EPISODES
from ulap.report.render import parse_markdown_tables, render_report
from ulap.report.variants import (CLIFF, FINDINGS, VARIANTS, cliffs, compare, finding, sections, topic_figures,
                                  verify, vla_only_identical)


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
    VARIANTS.write(ctx.output("variants.csv"), frontier)
    FINDINGS.write(ctx.output("variants_findings.csv"), findings)
    CLIFF.write(ctx.output("variants_cliff.csv"), cliff)
    keys = {v: a.content_id for v, a in instances.items()}
    overrides = {v: ctx.variant_overrides.get(v, {}) for v in instances if v}
    figures = topic_figures(frontier, episodes[""], overrides, keys, ctx.output_dir("figures"))
    ctx.count("figures", len(figures))
    render_report(ctx.params["report"]["title"] + ": variants",
                  sections(ctx.manifest.name, frontier, findings, keys, identical, figures, cliff), ctx.out)
    md = ctx.output("report.md").read_text()
    problems = verify(md, episodes)
    ctx.require("variant numbers recomputed from episodes", not problems, "; ".join(problems[:3]))
    ctx.count("variants", len(instances) - 1)
    ctx.count("rows", len(frontier))
    ctx.count("tables", len(parse_markdown_tables(md)))
