"""Render a report as one self-contained index.html plus report.md with the same tables.

sections: list of plain dicts
  {"title": str, "text": str | [str],
   "tables": [{"caption", "columns", "rows", "source_keys", "formats": {column: fmt}}],
   "figures": [{"caption", "png", "svg", "source_keys", "png_scale" (default 2)}]}
rows are dicts keyed by column or lists in column order. Formats (format_value):
  text | int | fixed:N | percent:N (fraction shown x100 with '%') | pct:N (already percent)
  | pp:N (fraction difference shown x100, signed, ' pp') | sci:N
Numbers round half-up on their shortest decimal repr, so '0.5125' -> percent:1 -> '51.3%'.
Missing values (None, '', NaN) print as 'n/a'. parse_markdown_tables re-reads report.md
so that every derived number can be re-verified against the per-episode artifacts.
"""
from __future__ import annotations

import base64
import html
import math
import re
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path

MISSING = "n/a"
NUMERIC = ("int", "fixed", "percent", "pct", "pp", "sci")
CSS = """body{font-family:'Liberation Sans',Arial,Helvetica,sans-serif;margin:2em auto;max-width:1100px;
color:#222;line-height:1.45;padding:0 1em}h1{font-size:1.7em}h2{margin-top:1.8em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:1em 0 .3em;font-size:.92em}caption{text-align:left;font-weight:bold;
padding-bottom:.4em}th,td{border:1px solid #ccc;padding:.25em .6em}th{background:#f3f3f3}td.num{text-align:right;
font-variant-numeric:tabular-nums}.source{color:#666;font-size:.82em;margin:.2em 0 1.4em}
figure{margin:1.2em 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.92em;margin-top:.3em}nav li{margin:.1em 0}code{font-size:.95em}
.wide{overflow-x:auto;max-width:100%}"""


def _fmt_parts(fmt: str) -> tuple[str, int]:
    kind, _, digits = str(fmt).partition(":")
    if kind not in NUMERIC + ("text",):
        raise ValueError(f"unknown format {fmt!r}, expected text|int|fixed:N|percent:N|pct:N|pp:N|sci:N")
    if kind in ("text", "int"):
        if digits:
            raise ValueError(f"format {fmt!r} takes no digits")
        return kind, 0
    if not digits.isdigit():
        raise ValueError(f"format {fmt!r} needs a digit count, e.g. {kind}:1")
    return kind, int(digits)


def _round(value: float, digits: int, scale: int = 1) -> str:
    d = Decimal(repr(float(value))) * scale
    out = d.quantize(Decimal(1).scaleb(-digits), rounding=ROUND_HALF_UP)
    if out == 0:
        out = abs(out)          # never print '-0.0'
    return f"{out:f}"


def format_value(value, fmt: str = "text") -> str:
    """One table cell as printed (see module docstring for the formats)."""
    kind, digits = _fmt_parts(fmt)
    if value is None or (isinstance(value, str) and value.strip() == ""):
        return MISSING
    if kind == "text":
        return str(value)
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"value {value!r} is not a number (format {fmt!r})") from None
    if math.isnan(x):
        return MISSING
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    if kind == "int":
        return _round(x, 0)
    if kind == "fixed":
        return _round(x, digits)
    if kind == "percent":
        return _round(x, digits, 100) + "%"
    if kind == "pct":
        return _round(x, digits) + "%"
    if kind == "pp":
        s = _round(x, digits, 100)
        return ("+" + s if not s.startswith("-") else s) + " pp"
    return f"{x:.{digits}e}"


def parse_value(cell: str, fmt: str) -> float | None:
    """Inverse of format_value (up to rounding): '95.0%' with percent:1 -> 0.95."""
    kind, _ = _fmt_parts(fmt)
    cell = cell.strip()
    if cell == MISSING:
        return None
    if kind == "text":
        raise ValueError(f"cell {cell!r} has format 'text', not a number")
    body = cell.removesuffix(" pp").removesuffix("%").lstrip("+")
    try:
        x = float(body)
    except ValueError:
        raise ValueError(f"cell {cell!r} is not a {fmt} number") from None
    return x / 100.0 if kind in ("percent", "pp") else x


def _check_keys(keys, where: str) -> list[str]:
    if keys is None:
        return []
    if isinstance(keys, str):
        keys = [keys]
    out = []
    for k in keys:
        k = str(k)
        if not k or "`" in k or "\n" in k:
            raise ValueError(f"{where}: source key {k!r} must be non-empty, without backticks/newlines")
        out.append(k)
    return out


def _table_cells(table: dict, where: str) -> tuple[list[str], list[list[str]], list[bool]]:
    """Validated (columns, formatted rows, numeric flags) for one table dict."""
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a dict with caption/columns/rows")
    columns = [str(c) for c in table.get("columns") or []]
    if not columns:
        raise ValueError(f"{where}: field 'columns' is empty")
    formats = table.get("formats") or {}
    for col in formats:
        if str(col) not in columns:
            raise ValueError(f"{where}: format given for unknown column {col!r}")
    fmts = [str(formats.get(c, "text")) for c in columns]
    for c, f in zip(columns, fmts):
        try:
            _fmt_parts(f)
        except ValueError as exc:
            raise ValueError(f"{where}: column {c!r}: {exc}") from None
    rows = table.get("rows")
    if rows is None or isinstance(rows, (str, dict)):
        raise ValueError(f"{where}: field 'rows' must be a list")
    out = []
    for i, row in enumerate(rows):
        if isinstance(row, dict):
            missing = [c for c in columns if c not in row]
            if missing:
                raise ValueError(f"{where}: row {i} lacks column {missing[0]!r}")
            values = [row[c] for c in columns]
        else:
            values = list(row)
            if len(values) != len(columns):
                raise ValueError(f"{where}: row {i} has {len(values)} cells, expected {len(columns)}")
        try:
            out.append([format_value(v, f) for v, f in zip(values, fmts)])
        except ValueError as exc:
            raise ValueError(f"{where}: row {i}: {exc}") from None
    numeric = [_fmt_parts(f)[0] in NUMERIC for f in fmts]
    return columns, out, numeric


def _paragraphs(text) -> list[str]:
    if text is None:
        return []
    if isinstance(text, str):
        text = re.split(r"\n\s*\n", text)
    return [" ".join(str(p).split()) for p in text if str(p).strip()]


MD_ESCAPE = re.compile(r"([\\|<>])")      # so text cannot open a table cell or raw HTML
MD_UNESCAPE = re.compile(r"\\([\\|<>])")


def _md_text(s: str) -> str:
    return MD_ESCAPE.sub(r"\\\1", s)


def _md_cell(s: str) -> str:
    return _md_text(" ".join(s.split()))


def _prepare(sections, out_dir: Path) -> list[dict]:
    """Validate sections, format tables, copy figures to out_dir/figures."""
    if not isinstance(sections, (list, tuple)):
        raise ValueError("report: 'sections' must be a list of dicts")
    prepared, copied, t_no, f_no, ids = [], {}, 0, 0, set()
    for si, sec in enumerate(sections):
        where = f"report section {si + 1}"
        if not isinstance(sec, dict) or not str(sec.get("title") or "").strip():
            raise ValueError(f"{where}: expected a dict with a non-empty 'title'")
        where += f" ({sec['title']!r})"
        tables, figures = [], []
        for ti, table in enumerate(sec.get("tables") or []):
            t_no += 1
            tw = f"{where} table {ti + 1}"
            columns, rows, numeric = _table_cells(table, tw)
            table_id = str(table.get("id") or f"table{t_no}")
            if not TABLE_ID.match(table_id) or table_id in ids:
                raise ValueError(f"{tw}: id {table_id!r} must be unique and match {TABLE_ID.pattern}")
            ids.add(table_id)
            tables.append({"no": t_no, "id": table_id, "caption": " ".join(str(table.get("caption") or "").split()),
                           "columns": columns, "rows": rows, "numeric": numeric,
                           "keys": _check_keys(table.get("source_keys"), tw)})
        for fi, fig in enumerate(sec.get("figures") or []):
            f_no += 1
            fw = f"{where} figure {fi + 1}"
            if not isinstance(fig, dict):
                raise ValueError(f"{fw}: expected a dict with caption/png/svg/source_keys")
            paths = {k: Path(fig[k]) for k in ("png", "svg") if fig.get(k)}
            if not paths:
                raise ValueError(f"{fw}: field 'png' or 'svg' is required")
            for k, p in paths.items():
                if not p.is_file():
                    raise ValueError(f"{fw}: field '{k}' file {str(p)!r} does not exist")
            src = paths.get("png") or paths["svg"]
            rel = f"figures/{fig.get('prefix', '')}{src.name}"   # prefix: one chain's figures among several
            data = src.read_bytes()
            if rel in copied and copied[rel] != data:
                raise ValueError(f"{fw}: two different figures are both named {src.name!r}")
            copied[rel] = data
            figures.append({"no": f_no, "caption": " ".join(str(fig.get("caption") or "").split()),
                            "rel": rel, "data": data, "png": "png" in paths,
                            "width": _display_width(data, fig.get("png_scale", 2.0), fw)
                            if "png" in paths else None,
                            "keys": _check_keys(fig.get("source_keys"), fw)})
        prepared.append({"title": str(sec["title"]).strip(), "text": _paragraphs(sec.get("text")),
                         "tables": tables, "figures": figures})
    for rel, data in sorted(copied.items()):
        dest = out_dir / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        if not dest.is_file() or dest.read_bytes() != data:
            dest.write_bytes(data)
    return prepared


def _display_width(png: bytes, scale, where: str) -> int:
    """CSS width of a PNG drawn at `scale` device pixels per CSS pixel (figures use 2)."""
    if png[:8] != b"\x89PNG\r\n\x1a\n" or len(png) < 24:
        raise ValueError(f"{where}: field 'png' is not a PNG file")
    try:
        scale = float(scale)
    except (TypeError, ValueError):
        scale = 0.0
    if not scale > 0:
        raise ValueError(f"{where}: field 'png_scale' must be a positive number")
    return max(1, round(int.from_bytes(png[16:20], "big") / scale))


def _html_keys(keys: list[str]) -> str:
    if not keys:
        return ""
    inner = ", ".join(f"<code>{html.escape(k)}</code>" for k in keys)
    return f'<p class="source">Source: {inner}</p>\n'


def _html(title: str, prepared: list[dict]) -> str:
    e = html.escape
    out = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
           f"<title>{e(title)}</title>", f"<style>{CSS}</style>", "</head>", "<body>",
           f"<h1>{e(title)}</h1>", "<nav><ul>"]
    out += [f'<li><a href="#s{i + 1}">{e(s["title"])}</a></li>' for i, s in enumerate(prepared)]
    out.append("</ul></nav>")
    for i, sec in enumerate(prepared):
        out.append(f'<section id="s{i + 1}">\n<h2>{e(sec["title"])}</h2>')
        out += [f"<p>{e(p)}</p>" for p in sec["text"]]
        for t in sec["tables"]:
            out.append(f'<div class="wide"><table id="{t["id"]}">\n<caption>Table {t["no"]}. {e(t["caption"])}'
                       "</caption>\n<thead><tr>"
                       + "".join(f"<th>{e(c)}</th>" for c in t["columns"]) + "</tr></thead>\n<tbody>")
            for row in t["rows"]:
                out.append("<tr>" + "".join(
                    f'<td class="num">{e(v)}</td>' if num else f"<td>{e(v)}</td>"
                    for v, num in zip(row, t["numeric"])) + "</tr>")
            out.append("</tbody>\n</table></div>\n" + _html_keys(t["keys"]).rstrip("\n"))
        for f in sec["figures"]:
            mime = "image/png" if f["png"] else "image/svg+xml"
            b64 = base64.b64encode(f["data"]).decode("ascii")
            width = f' width="{f["width"]}"' if f["width"] else ""
            out.append(f'<figure id="figure{f["no"]}">\n<img alt="{e(f["caption"])}"{width} '
                       f'src="data:{mime};base64,{b64}">\n<figcaption>Figure {f["no"]}. '
                       f'{e(f["caption"])}</figcaption>\n' + _html_keys(f["keys"]) + "</figure>")
        out.append("</section>")
    out += ["</body>", "</html>", ""]
    return "\n".join(out)


def _md(title: str, prepared: list[dict]) -> str:
    out = [f"# {_md_text(title)}", ""]
    for sec in prepared:
        out += [f"## {_md_text(sec['title'])}", ""]
        for p in sec["text"]:
            out += [_md_text(p), ""]
        for t in sec["tables"]:
            out += [f"<!-- table:{t['id']} -->", f"**Table {t['no']}.** {_md_text(t['caption'])}", ""]
            out.append("| " + " | ".join(_md_cell(c) for c in t["columns"]) + " |")
            out.append("|" + "|".join("---:" if n else "---" for n in t["numeric"]) + "|")
            out += ["| " + " | ".join(_md_cell(v) for v in row) + " |" for row in t["rows"]]
            out.append("")
            if t["keys"]:
                out += ["Source: " + ", ".join(f"`{k}`" for k in t["keys"]), ""]
        for f in sec["figures"]:
            alt = f["caption"].replace("[", "(").replace("]", ")")
            out += [f"![Figure {f['no']}. {alt}]({f['rel']})", "",
                    f"*Figure {f['no']}.* {_md_text(f['caption'])}", ""]
            if f["keys"]:
                out += ["Source: " + ", ".join(f"`{k}`" for k in f["keys"]), ""]
    return "\n".join(out).rstrip("\n") + "\n"


def render_report(title: str, sections, out_dir) -> list[Path]:
    """Write out_dir/index.html, out_dir/report.md and out_dir/figures/*; return the paths."""
    if not str(title or "").strip():
        raise ValueError("report: 'title' is empty")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prepared = _prepare(sections, out)
    paths = [out / "index.html", out / "report.md"]
    paths[0].write_text(_html(str(title), prepared), encoding="utf-8")
    paths[1].write_text(_md(str(title), prepared), encoding="utf-8")
    figs = sorted({f["rel"] for s in prepared for f in s["figures"]})
    return paths + [out / rel for rel in figs]


def _split_row(line: str) -> list[str]:
    """Cells of one Markdown table row, undoing _md_cell's backslash escapes."""
    body = line.strip()
    body = body[1:] if body.startswith("|") else body
    cells, cur, i = [], [], 0
    while i < len(body):
        ch = body[i]
        if ch == "\\" and i + 1 < len(body) and body[i + 1] in "\\|<>":
            cur.append(body[i + 1])
            i += 2
            continue
        if ch == "|":
            cells.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
        i += 1
    if "".join(cur).strip():
        cells.append("".join(cur).strip())
    return cells


SEPARATOR = re.compile(r"^\|(\s*:?-{3,}:?\s*\|)+\s*$")
CAPTION = re.compile(r"^\*\*Table (\d+)\.\*\* ?(.*)$")
TABLE_ID = re.compile(r"^[a-z][a-z0-9_]*(\.[a-z][a-z0-9_]*)?$")   # "frontier", or "metaworld.frontier" for a chain
ID_LINE = re.compile(r"^<!-- table:([a-z][a-z0-9_]*(?:\.[a-z][a-z0-9_]*)?) -->$")


def parse_markdown_tables(md_text: str) -> list[dict]:
    """Tables of a report.md: [{"number", "id", "caption", "columns", "rows", "source_keys"}].

    Cells are strings exactly as printed; use parse_value(cell, fmt) to read numbers."""
    lines = md_text.splitlines()
    tables, i = [], 0
    while i < len(lines) - 1:
        if not (lines[i].lstrip().startswith("|") and SEPARATOR.match(lines[i + 1].strip())):
            i += 1
            continue
        columns = _split_row(lines[i])
        j = i - 1
        while j >= 0 and not lines[j].strip():
            j -= 1
        m = CAPTION.match(lines[j].strip()) if j >= 0 else None
        idm = ID_LINE.match(lines[j - 1].strip()) if m and j >= 1 else None
        rows, k = [], i + 2
        while k < len(lines) and lines[k].lstrip().startswith("|"):
            rows.append(_split_row(lines[k]))
            k += 1
        n = k
        while n < len(lines) and not lines[n].strip():
            n += 1
        keys = re.findall(r"`([^`]*)`", lines[n]) if n < len(lines) and \
            lines[n].startswith("Source: ") else []
        caption = MD_UNESCAPE.sub(r"\1", m.group(2)) if m else ""
        tables.append({"number": int(m.group(1)) if m else None, "id": idm.group(1) if idm else None,
                       "caption": caption,
                       "columns": columns, "rows": rows, "source_keys": keys})
        i = k
    return tables
