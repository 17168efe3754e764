"""Figure PNGs do not depend on the system's fonts: the renderer's font database holds vl-convert's
bundled fonts only (ulap/report/figures/fonts.conf). Rendered once as this machine is, once with every
system font folder hidden, byte for byte. (On a machine with Debian's fonts-liberation installed, the
renderer used to pick the system face and every PNG changed.)"""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
SCRIPT = """
import hashlib
from ulap.report.figures.common import render, top_spec
spec = top_spec("Retention vs call reduction (rho >= 0.5)", {
    "data": {"values": [{"x": 0.2, "y": 0.9, "f": "single"}, {"x": 0.6, "y": 0.7, "f": "ensemble"}]},
    "mark": {"type": "point", "tooltip": True},
    "encoding": {"x": {"field": "x", "type": "quantitative", "title": "call reduction ρ ≥ 0.5"},
                 "y": {"field": "y", "type": "quantitative", "title": "success"}, "color": {"field": "f"}}},
    description="font test")
_, svg, png = render(spec)
print(hashlib.sha256(png).hexdigest(), hashlib.sha256(svg.encode()).hexdigest())
"""


def rendered(env: dict) -> list[str]:
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=120, check=True)
    return out.stdout.split()


def test_pngs_are_the_same_with_and_without_the_systems_fonts(tmp_path):
    (tmp_path / "home").mkdir()
    hidden = tmp_path / "no-fonts.conf"
    hidden.write_text('<?xml version="1.0"?>\n<fontconfig><dir>/nonexistent/fonts</dir></fontconfig>\n')
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    as_is = rendered(env)
    without = rendered(dict(env, FONTCONFIG_FILE=str(hidden), HOME=str(tmp_path / "home"),
                            XDG_DATA_HOME=str(tmp_path / "home")))
    assert as_is == without and len(as_is) == 2


def test_the_renderer_leaves_fontconfig_as_it_found_it():
    from ulap.report.figures.common import render, top_spec

    before = os.environ.get("FONTCONFIG_FILE")
    render(top_spec("t", {"data": {"values": [{"x": 1}]}, "mark": "point",
                          "encoding": {"x": {"field": "x", "type": "quantitative"}}}, description="d"))
    assert os.environ.get("FONTCONFIG_FILE") == before
