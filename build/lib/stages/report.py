"""`report` stage (gathers every [benchmarks.NAME] chain): reports/<manifest>/index.html (self-contained)
and report.md. It opens with one screen: the main table across benchmarks, the main frontier figure
and the paper's findings beside ours; then one part per benchmark chain; then the claims audit.

Every derived number printed in the main, real-robot, frontier, per-suite, per-task, latency and
baseline tables is re-read from report.md and recomputed from the per-episode rows of that chain's
`evaluate`; any difference fails the stage.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from ulap.io.tables import COMPARE, COSTS, EPISODES, LATENCY, LONGER_CHUNK, SUMMARY
from ulap.report.figures import build_benchmarks_frontier
from ulap.report.overview import Chain, chain_label, opening_sections, verify_overview
from ulap.report.render import parse_markdown_tables, render_report
from ulap.report.sections import claims_section, sections
from ulap.report.verify import verify



class _Inputs:
    """One chain's upstream artifacts as `ulap.report.sections.ReportInputs` (claims: the shared one)."""

    def __init__(self, ctx, chain: str):
        self.ctx, self.chain = ctx, chain

    def _art(self, stage: str):
        return self.ctx.input(stage) if stage == "claims" else self.ctx.instances(stage)[self.chain]

    def file(self, stage: str, rel: str) -> Path:
        return self._art(stage).file(rel)

    def has(self, stage: str, rel: str) -> bool:
        return rel in self._art(stage).files

    def key(self, stage: str) -> str:
        return self._art(stage).content_id


def run(ctx):
    chains, parts = [], []
    for name, ev in ctx.instances("evaluate").items():
        bench = json.loads(ev.file("benchmark.json").read_text())
        chains.append(Chain(name=name, label=chain_label(name, bench), bench=bench,
                            episodes=EPISODES.read(ev.file("episodes.csv")),
                            compare=COMPARE.read(ev.file("compare.csv")),
                            longer=LONGER_CHUNK.read(ev.file("longer_chunk.csv")),
                            costs=COSTS.read(ctx.instances("costs")[name].file("costs.csv"))))
    labels = [c.label for c in chains]
    ctx.require("one label per chain", len(set(labels)) == len(labels), f"duplicate chain labels {labels}")
    latency = {c.name: LATENCY.read(ctx.instances("evaluate")[c.name].file("latency.csv")) for c in chains}
    keys = [ctx.instances("evaluate")[c.name].content_id for c in chains]
    summaries = {c.label: SUMMARY.read(ctx.instances("evaluate")[c.name].file("summary.csv")) for c in chains}
    paths = build_benchmarks_frontier(summaries, ctx.output_dir("figures"))
    figure = [{"caption": "Success rate vs VLA-call reduction per benchmark chain (all tasks pooled); star and "
                          "dashed line: VLA-only; green/amber: >= 95 % / 90-95 % retention.",
               "png": str(p), "svg": str(p.with_suffix(".svg")), "source_keys": keys}
              for p in paths if p.suffix == ".png"]
    parts += opening_sections(chains, latency, figure, keys)
    for c in chains:
        parts += sections(_Inputs(ctx, c.name), ctx.manifest.name, c.bench.get("policy", ""),
                          label=c.label if len(chains) > 1 else "", prefix=c.prefix, claims=False)
    parts.append(claims_section(_Inputs(ctx, "")))
    render_report(ctx.params["report"]["title"], parts, ctx.out)
    shutil.copyfile(ctx.input("claims").file("claims.md"), ctx.output("claims.md"))
    md = ctx.output("report.md").read_text()
    problems = verify_overview(md, chains)
    for c in chains:
        problems += verify(md, c.episodes, prefix=c.prefix, suite_of=c.bench["suite_of"])
    ctx.require("report numbers recomputed from episodes", not problems, "; ".join(problems[:3]))
    ctx.count("tables", len(parse_markdown_tables(md)))
    ctx.count("chains", len(chains))
