"""Closed-loop evaluation conditions (paper App. B "Metrics"; §4.5 for the delayed ones).

A condition fixes the scheduler, the local predictor (none, one member, the ensemble), the executed
horizon and the VLA delay. Every condition runs the same eval initial states with the same seeds
(paired, paper App. B).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from ulap.control.schedulers import format_fraction, parse_fraction


@dataclass(frozen=True)
class Condition:
    name: str
    family: str                 # vla_only | single | ensemble | risk | risk_ensemble | sp_vla | rt_cache |
                                # longer_chunk | latency_vla_only | latency_ulap
    kind: str                   # scheduler: vla_only | fixed | credit; sp_vla | rt_cache (own rules)
    exec_horizon: int
    rho: str = ""               # requested local fraction (exact text, e.g. "0.3" or "2/3")
    members: int = 0            # ULAP members used; 0 = no local predictor
    delay_steps: int = 0        # VLA delay in control steps (paper §4.5)

    def to_dict(self) -> dict:
        return asdict(self)


def hybrid_conditions(ev: dict, horizon: int, members: int) -> list[Condition]:
    """VLA-only, fixed rho per predictor family, risk-aware (credit) and longer VLA chunks (App. E).

    Risk-aware conditions (family `risk`) run the credit scheduler on the SINGLE predictor, the one the
    fixed `single` conditions use: paper App. D compares the two schedulers on the same predictor
    ("Both schedulers use the same predictor and matched evaluation episodes"). `risk_ensemble`
    (ev["risk_ensemble"], beyond the paper) runs the credit scheduler on the K-member ensemble, to be
    compared with the fixed `ensemble` conditions. Both cover rho < 1 only (App. D: 0.2-0.9)."""
    rhos = [format_fraction(parse_fraction(r)) for r in ev["fractions"]]
    out = [Condition("vla_only", "vla_only", "vla_only", horizon)]
    if "single" in ev["families"]:
        out += [Condition(f"single_rho{r}", "single", "fixed", horizon, r, 1) for r in rhos]
    if "ensemble" in ev["families"] and members > 1:
        out += [Condition(f"ensemble_rho{r}", "ensemble", "fixed", horizon, r, members) for r in rhos]
    if ev.get("risk_aware"):
        out += [Condition(f"risk_rho{r}", "risk", "credit", horizon, r, 1) for r in rhos if r != "1.0"]
    if ev.get("risk_ensemble") and members > 1:
        out += [Condition(f"risk_ensemble_rho{r}", "risk_ensemble", "credit", horizon, r, members)
                for r in rhos if r != "1.0"]
    return out


def longer_chunk_conditions(ev: dict) -> list[Condition]:
    """App. E: the VLA alone, executing H' actions of each chunk."""
    return [Condition(f"longer_chunk_H{h}", "longer_chunk", "vla_only", h) for h in ev.get("longer_chunks", [])]


def latency_conditions(lat: dict, members: int) -> list[Condition]:
    """§4.5: VLA-only vs VLA-ULAP at rho under a k-step VLA delay (local delay 0)."""
    r, k, n = format_fraction(parse_fraction(lat["rho"])), int(lat["delay_steps"]), int(lat["exec_horizon"])
    return [Condition(f"latency_vla_only_k{k}", "latency_vla_only", "vla_only", n, "", 0, k),
            Condition(f"latency_ulap_rho{r}_k{k}", "latency_ulap", "fixed", n, r, members, k)]
