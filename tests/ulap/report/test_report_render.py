"""Report renderer: formats, HTML/Markdown content, Markdown round trip, headless Chromium.

Table values and figure rows here are SYNTHETIC TEST DATA, not results.
"""
import base64
import re
import shutil
import subprocess

import pytest

from ulap.report.figures import build_frontier
from ulap.report.render import (
    format_value,
    parse_markdown_tables,
    parse_value,
    render_report,
)


def synthetic_rows():
    """SYNTHETIC summary rows for one task: VLA-only plus three single-predictor points."""
    rows = [{"condition": "vla_only", "family": "vla_only", "rho": "", "task": "ALL",
             "success_rate": "0.93", "call_reduction": "0"}]
    for rho, sr in ((0.25, 0.925), (0.5, 0.9), (0.75, 0.86)):
        rows.append({"condition": f"single_rho{rho}", "family": "single", "rho": str(rho),
                     "task": "ALL", "success_rate": str(sr), "call_reduction": str(0.9 * rho)})
    return rows


def make_sections(fig_dir):
    build_frontier(synthetic_rows(), fig_dir, per_task=False)
    return [
        {"title": "Frontier <fixed schedule>", "text": "Synthetic | data & <b>not</b> results.\n\n"
         "Second paragraph.",
         "tables": [{"caption": "Per condition <synthetic> | ALL",
                     "columns": ["condition", "success", "retention", "call reduction", "holm_p"],
                     "rows": [{"condition": "vla_only", "success": 0.93, "retention": 1.0,
                               "call reduction": 0.0, "holm_p": None},
                              {"condition": "single|rho0.5", "success": "0.9",
                               "retention": 0.9 / 0.93, "call reduction": 0.45,
                               "holm_p": 0.000123}],
                     "source_keys": ["evaluate/summary.csv#3f2a"],
                     "formats": {"success": "percent:2", "retention": "percent:1",
                                 "call reduction": "percent:1", "holm_p": "sci:2"}}],
         "figures": [{"caption": "Success vs call reduction", "png": fig_dir / "frontier.png",
                      "svg": fig_dir / "frontier.svg", "source_keys": ["figures/frontier#9c1d"]}]},
        {"title": "Costs",
         "tables": [{"caption": "Cost per successful episode", "columns": ["condition", "calls",
                                                                           "time (s)", "gain"],
                     "rows": [["vla_only", 1088 / 63, 4.99, 0.0], ["ensemble", 359 / 70, 1.75,
                                                                   0.0275]],
                     "source_keys": ["costs/costs.csv#aa", "evaluate/episodes.csv#bb"],
                     "formats": {"calls": "fixed:2", "time (s)": "fixed:3", "gain": "pp:2"}}]},
    ]


@pytest.mark.parametrize("value, fmt, printed", [
    (0.5125, "percent:1", "51.3%"),        # half-up on the decimal repr
    (0.95, "percent:1", "95.0%"),
    (-1e-6, "percent:1", "0.0%"),          # never '-0.0%'
    (1088 / 63, "fixed:2", "17.27"),       # paper real-robot: 1088 calls / 63 successes
    (359 / 70, "fixed:2", "5.13"),
    (0.0275, "pp:2", "+2.75 pp"),
    (-0.01, "pp:1", "-1.0 pp"),
    ("12", "int", "12"),
    (0.000123, "sci:2", "1.23e-04"),
    (None, "fixed:1", "n/a"),
    ("", "percent:1", "n/a"),
    (float("nan"), "pct:1", "n/a"),
    (64.6, "pct:1", "64.6%"),
    ("a<b", "text", "a<b"),
])
def test_format_value(value, fmt, printed):
    assert format_value(value, fmt) == printed


def test_parse_value_inverts_format():
    for value, fmt in ((0.951, "percent:1"), (0.0275, "pp:2"), (17.27, "fixed:2")):
        assert parse_value(format_value(value, fmt), fmt) == pytest.approx(value, abs=1e-3)
    assert parse_value("n/a", "percent:1") is None


def test_html_and_markdown_content(tmp_path):
    out = tmp_path / "report"
    paths = render_report("Synthetic <report>", make_sections(tmp_path / "figs"), out)
    assert [p.name for p in paths] == ["index.html", "report.md", "frontier.png"]
    page = (out / "index.html").read_text()
    assert page.count("<table") == 2 and "<caption>Table 1. Per condition &lt;synthetic&gt; | ALL" \
        in page
    assert "<b>not</b>" not in page and "&lt;b&gt;not&lt;/b&gt;" in page      # text escaped
    assert "<h2>Frontier &lt;fixed schedule&gt;</h2>" in page
    for key in ("evaluate/summary.csv#3f2a", "figures/frontier#9c1d", "costs/costs.csv#aa",
                "evaluate/episodes.csv#bb"):
        assert f"<code>{key}</code>" in page
    assert '<td class="num">96.8%</td>' in page and '<td class="num">90.00%</td>' in page
    # self-contained: the figure is inline, nothing is loaded from elsewhere
    m = re.search(r'<img alt="Success vs call reduction" width="(\d+)" '
                  r'src="data:image/png;base64,([A-Za-z0-9+/=]+)">', page)
    assert m and base64.b64decode(m.group(2)) == (tmp_path / "figs" / "frontier.png").read_bytes()
    assert not re.search(r'(src|href)="(?!data:|#)', page) and "<link" not in page
    md = (out / "report.md").read_text()
    assert "![Figure 1. Success vs call reduction](figures/frontier.png)" in md
    assert (out / "figures" / "frontier.png").read_bytes() == \
        (tmp_path / "figs" / "frontier.png").read_bytes()
    assert "## Frontier \\<fixed schedule\\>" in md


def test_markdown_tables_round_trip(tmp_path):
    render_report("R", make_sections(tmp_path / "figs"), tmp_path)
    tables = parse_markdown_tables((tmp_path / "report.md").read_text())
    assert [t["number"] for t in tables] == [1, 2]
    first, second = tables
    assert first["caption"] == "Per condition <synthetic> | ALL"
    assert first["columns"] == ["condition", "success", "retention", "call reduction", "holm_p"]
    assert first["rows"] == [["vla_only", "93.00%", "100.0%", "0.0%", "n/a"],
                             ["single|rho0.5", "90.00%", "96.8%", "45.0%", "1.23e-04"]]
    assert first["source_keys"] == ["evaluate/summary.csv#3f2a"]
    assert second["rows"][1] == ["ensemble", "5.13", "1.750", "+2.75 pp"]
    assert second["source_keys"] == ["costs/costs.csv#aa", "evaluate/episodes.csv#bb"]
    # the re-verification a report stage does: recompute, format, compare exactly
    assert format_value(0.9 / 0.93, "percent:1") == first["rows"][1][2]


def test_render_is_deterministic(tmp_path):
    sections = make_sections(tmp_path / "figs")
    a = render_report("R", sections, tmp_path / "a")
    b = render_report("R", sections, tmp_path / "b")
    for x, y in zip(a, b):
        assert x.read_bytes() == y.read_bytes()


def test_bad_sections_give_one_line_errors(tmp_path):
    good = make_sections(tmp_path / "figs")
    cases = []
    s = [dict(good[1])]
    s[0]["tables"] = [dict(good[1]["tables"][0], formats={"calls": "percent:x"})]
    cases.append((s, "column 'calls': format 'percent:x' needs a digit count"))
    s = [dict(good[1], tables=[dict(good[1]["tables"][0], rows=[["a", 1]])])]
    cases.append((s, "table 1: row 0 has 2 cells, expected 4"))
    s = [dict(good[1], tables=[dict(good[1]["tables"][0], rows=[["a", "x", 1, 2]])])]
    cases.append((s, "row 0: value 'x' is not a number (format 'fixed:2')"))
    s = [dict(good[0], figures=[{"caption": "c", "png": tmp_path / "missing.png"}])]
    cases.append((s, "figure 1: field 'png' file"))
    cases.append(([{"text": "no title"}], "report section 1: expected a dict with a non-empty"))
    cases.append(("nope", "report: 'sections' must be a list"))
    for sections, message in cases:
        with pytest.raises(ValueError) as info:
            render_report("R", sections, tmp_path / "bad")
        assert message in str(info.value) and "\n" not in str(info.value), str(info.value)


CHROMIUM = shutil.which("chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.mark.skipif(CHROMIUM is None, reason="Debian 'chromium' is not on PATH (CI installs it)")
def test_headless_chromium_shows_tables_and_figure(tmp_path):
    from PIL import Image  # Pillow is installed with robosuite

    out = tmp_path / "report"
    render_report("Synthetic report", make_sections(tmp_path / "figs"), out)
    url = (out / "index.html").resolve().as_uri()
    shot = tmp_path / "shot.png"
    subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile1'}",
                    f"--screenshot={shot}", "--window-size=1200,1600", url],
                   check=True, capture_output=True, timeout=120)
    image = Image.open(shot).convert("RGB")
    assert image.size == (1200, 1600)
    colours = image.getcolors(maxcolors=1 << 20) or []
    assert len(colours) > 50                              # not a blank page
    greenish = sum(n for n, (r, g, b) in colours if g > r + 12 and g > b + 8)
    assert greenish > 5000                                # the >= 95 % retention band is drawn
    dom = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile2'}",
                          "--dump-dom", url], check=True, capture_output=True, text=True,
                         timeout=120).stdout
    assert dom.count("<table") == 2
    assert "Table 1. Per condition &lt;synthetic&gt; | ALL" in dom
    assert "Table 2. Cost per successful episode" in dom
    assert "<td class=\"num\">+2.75 pp</td>" in dom


@pytest.mark.skipif(CHROMIUM is None, reason="Debian 'chromium' is not on PATH (CI installs it)")
@pytest.mark.parametrize("width", [1280, 2200])
def test_a_wide_table_scrolls_inside_the_page_in_chromium(tmp_path, width):
    columns = [f"column {i} with a long header" for i in range(30)]
    sections = [{"title": "Wide", "tables": [{"caption": "Thirty columns", "columns": columns,
                                             "rows": [[f"value {i}" for i in range(30)]], "source_keys": []}]}]
    out = tmp_path / "report"
    render_report("Wide report", sections, out)
    page = out / "probe.html"   # the report plus a probe that writes the layout into the DOM
    probe = ("<script>document.body.setAttribute('data-page', document.documentElement.scrollWidth);"
             "var w = document.querySelector('.wide'); document.body.setAttribute('data-box', w.clientWidth);"
             "document.body.setAttribute('data-table', w.scrollWidth);</script></body>")
    page.write_text((out / "index.html").read_text().replace("</body>", probe))
    dom = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", f"--window-size={width},900",
                          "--dump-dom", page.resolve().as_uri()], check=True, capture_output=True, text=True,
                         timeout=120).stdout
    got = {k: int(v) for k, v in re.findall(r'data-(page|box|table)="(\d+)"', dom)}
    assert got["table"] > got["box"]          # the table is wider than its box ...
    assert got["page"] <= width               # ... and scrolls inside it: the page itself does not overflow
