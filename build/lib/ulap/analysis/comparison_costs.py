"""Costs of the prior-method comparison (paper App. B "Successful-episode inference costs", its
prior-methods comparison figure): each local path priced with its own device profile, all sharing one VLA device.

T_i = N_V t_V + N_L t_L as in `ulap.analysis.costs`; for ACT, N_L counts ACT queries priced with the paper's
A6000 ACT figure (24.503 ms / 2.7668 J per query, App. B); for SP-VLA, N_L counts extrapolated actions and t_L is the
paper's per-action cost (0.176 ms on the A6000, App. B); for standalone RT-Cache N_V = 0 (the paper
prints no per-retrieval cost: "local costs are task- and chunk-specific"). ULAP rows are priced with the
device of their member count (`CostProfile.local_for`): the paper's A6000 ULAP figure is the single
predictor's, so ensemble rows stay unpriced under it.
"""
from __future__ import annotations

from typing import Iterable, Mapping

from ulap.analysis.costs import CostProfile, CostTableError, cost_rows
from ulap.analysis.summary import PRIOR_METHODS

LOCAL_PATH = {"single": "ulap", "ensemble": "ulap", "risk": "ulap", "risk_ensemble": "ulap", "act": "act",
              "sp_vla": "sp_vla", "rt_cache": "rt_cache"}
LOCAL_UNIT = {"ulap": "call", "act": "call", "sp_vla": "action", "rt_cache": "call"}   # one local invocation
OWN_LOCAL_PATH = PRIOR_METHODS  # families whose local path is not ULAP


def check_comparison_profiles(profiles: Mapping[str, CostProfile], where: str = "costs.comparison_profiles") -> None:
    """Known local paths, matching per-invocation units, one shared VLA device (one-line errors)."""
    vla = set()
    for path, prof in profiles.items():
        if path not in LOCAL_UNIT:
            raise CostTableError(f"{where}: unknown local path {path!r} (expected one of {', '.join(LOCAL_UNIT)})")
        for dev in (prof.local, prof.local_ensemble):
            if dev is not None and dev.per != LOCAL_UNIT[path]:
                raise CostTableError(f"{where}.{path}: profile '{prof.name}' prices its local device "
                                     f"'{dev.name}' per {dev.per}, expected per {LOCAL_UNIT[path]}")
        vla.add(prof.vla)
    if len(vla) > 1:
        raise CostTableError(f"{where}: the profiles use different VLA devices "
                             f"({', '.join(sorted(v.name for v in vla))}); the comparison needs one VLA-only reference")


def comparison_cost_rows(rows: Iterable[Mapping], profiles: Mapping[str, CostProfile]) -> list[dict]:
    """COSTS_COLUMNS rows: per local path (ulap, act, sp_vla, rt_cache) with conditions in `rows`, the
    VLA-only reference and that path's conditions priced with profiles[path]."""
    check_comparison_profiles(profiles)
    rows = list(rows)
    out = []
    for path in LOCAL_UNIT:
        if path not in profiles:
            continue
        mine = [r for r in rows if LOCAL_PATH.get(str(r.get("family", ""))) == path]
        if not mine:
            continue
        out += cost_rows([r for r in rows if r.get("family") == "vla_only"] + mine, profiles[path])
    return out
