"""Shared helpers for the figure builders: row parsing, family styles, offline rendering.

Figures are Vega-Lite specs rendered with vl-convert (bundled JS and fonts, no network).
Data is always embedded inline and external URLs are refused (allowed_base_urls=[]). vl-convert builds
its font database once per process from the system's fontconfig folders plus its bundled fonts, and a
system face of the bundled family wins (installing Debian's fonts-liberation changed every PNG here,
the SVGs stayed the same); the first render therefore builds it under fonts.conf, whose only folder
does not exist, so PNGs depend on no system font.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

VL_VERSION = "5.21"          # pinned so that a vl-convert upgrade cannot silently change output
FONT = "Liberation Sans"     # bundled inside vl-convert (the only fonts the renderer sees: fonts.conf)
FONTCONFIG = Path(__file__).with_name("fonts.conf")
PNG_SCALE = 2.0

# Paper Fig. "ulap-fixed-suites": orange circles = single predictor, raspberry squares = ensemble.
STAR = ("M0,-1L0.2351,-0.3236L0.9511,-0.309L0.3804,0.1236L0.5878,0.809L0,0.4"
        "L-0.5878,0.809L-0.3804,0.1236L-0.9511,-0.309L-0.2351,-0.3236Z")
FAMILY_STYLE = {  # family: (legend label, colour, shape)
    "vla_only": ("VLA only", "#222222", STAR),
    "single": ("VLA-ULAP single", "#F28C28", "circle"),
    "ensemble": ("VLA-ULAP ensemble", "#C2185B", "square"),
    "risk": ("VLA-ULAP risk-routed", "#1B9E9E", "diamond"),
    "risk_ensemble": ("VLA-ULAP ensemble risk-routed", "#0B5D5D", "diamond"),
    "act": ("ACT", "#2E7D32", "cross"),
    "sp_vla": ("SP-VLA", "#6A51A3", "triangle-up"),
    "rt_cache": ("RT-Cache", "#8C6D31", "triangle-down"),
    "longer_chunk": ("VLA only, longer H", "#3B75AF", "cross"),
    "latency_vla_only": ("VLA only (delayed)", "#7F7F7F", "circle"),
    "latency_ulap": ("VLA-ULAP (delayed)", "#F28C28", "circle"),
}
GREEN = "#4CAF50"   # >= 95 % retention band (paper: "Green and amber bands")
AMBER = "#FFB300"   # 90-95 % retention band

BASE_CONFIG = {
    "font": FONT,
    "background": "white",
    "view": {"stroke": "#bbbbbb"},
    "axis": {"labelFontSize": 12, "titleFontSize": 13, "gridColor": "#e6e6e6"},
    "legend": {"labelFontSize": 12, "titleFontSize": 12, "orient": "bottom", "columns": 4,
               "symbolOpacity": 1},
    "title": {"fontSize": 15, "anchor": "start"},
    "header": {"labelFontSize": 13},
}


def style(family: str) -> tuple[str, str, str]:
    """(label, colour, shape) for a family; unknown families get a neutral grey circle."""
    return FAMILY_STYLE.get(family, (family, "#555555", "circle"))


def require_rows(rows, table: str) -> list[dict]:
    """Rows as a list of dicts, or a one-line ValueError naming the table."""
    if rows is None or isinstance(rows, (str, bytes, dict)):
        raise ValueError(f"{table}: expected a list of row dicts, got {type(rows).__name__}")
    rows = list(rows)
    if not rows:
        raise ValueError(f"{table}: no rows")
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise ValueError(f"{table}: row {i} is {type(row).__name__}, expected a dict")
    return rows


def text(row: dict, field: str, table: str, i: int) -> str:
    """A non-empty string field."""
    if field not in row:
        raise ValueError(f"{table}: row {i} has no field '{field}'")
    value = row[field]
    if value is None or str(value).strip() == "":
        raise ValueError(f"{table}: row {i} field '{field}' is empty, expected a value")
    return str(value).strip()


def number(row: dict, field: str, table: str, i: int, *, optional: bool = False,
           lo: float | None = None, hi: float | None = None) -> float | None:
    """A finite float from a number or csv string; None for an empty optional field."""
    if field not in row:
        if optional:
            return None
        raise ValueError(f"{table}: row {i} has no field '{field}'")
    value = row[field]
    if value is None or (isinstance(value, str) and value.strip() == ""):
        if optional:
            return None
        raise ValueError(f"{table}: row {i} field '{field}' is empty, expected a number")
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{table}: row {i} field '{field}' is {value!r}, expected a number") from None
    if not math.isfinite(out):
        raise ValueError(f"{table}: row {i} field '{field}' is {value!r}, expected a finite number")
    if (lo is not None and out < lo) or (hi is not None and out > hi):
        raise ValueError(f"{table}: row {i} field '{field}' is {value!r}, expected a value in "
                         f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]")
    return out


def pct(x: float) -> float:
    """Fraction -> percent, rounded so specs stay short and stable."""
    return round(100.0 * x, 6)


def rho_label(rho: float | None) -> str:
    """Point label: the requested local fraction rho (paper §3), e.g. '0.5'."""
    if rho is None:
        return ""
    out = f"{rho:.3f}".rstrip("0")
    return out + "0" if out.endswith(".") else out


_FONTS_READY: list = []


def _converter():
    """vl_convert, its font database built from its bundled fonts only (once per process); the process's
    FONTCONFIG_FILE is restored after, so nothing else (a browser, another library) is affected."""
    import vl_convert as vlc

    if not _FONTS_READY:
        old = os.environ.get("FONTCONFIG_FILE")
        os.environ["FONTCONFIG_FILE"] = str(FONTCONFIG)
        try:
            vlc.vegalite_to_png({"mark": "text", "encoding": {"text": {"value": "Aa"}}}, vl_version=VL_VERSION,
                                allowed_base_urls=[])
        finally:
            if old is None:
                os.environ.pop("FONTCONFIG_FILE", None)
            else:
                os.environ["FONTCONFIG_FILE"] = old
        _FONTS_READY.append(True)
    return vlc


def render(spec: dict) -> tuple[str, str, bytes]:
    """Spec -> (json text, svg text, png bytes), offline and deterministic."""
    vlc = _converter()

    spec_json = json.dumps(spec, indent=2, sort_keys=True, ensure_ascii=False) + "\n"
    try:
        svg = vlc.vegalite_to_svg(spec, vl_version=VL_VERSION, allowed_base_urls=[])
        png = vlc.vegalite_to_png(spec, vl_version=VL_VERSION, scale=PNG_SCALE, allowed_base_urls=[])
    except ValueError as exc:  # vl-convert reports JS errors as multi-line ValueErrors
        first = str(exc).strip().splitlines()
        raise ValueError(f"figure render failed: {' '.join(first[:2])}") from None
    return spec_json, svg, png


def write_figure(spec: dict, out_dir, stem: str) -> list[Path]:
    """Write <stem>.vl.json, <stem>.svg and <stem>.png into out_dir; return the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spec_json, svg, png = render(spec)
    paths = [out / f"{stem}.vl.json", out / f"{stem}.svg", out / f"{stem}.png"]
    paths[0].write_text(spec_json, encoding="utf-8")
    paths[1].write_text(svg, encoding="utf-8")
    paths[2].write_bytes(png)
    return paths


def top_spec(title: str, body: dict, *, description: str) -> dict:
    """Wrap a chart body with the shared config; no $schema or other URL (offline)."""
    return {"title": title, "description": description, "config": BASE_CONFIG, **body}

