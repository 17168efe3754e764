"""Inference cost per successful episode (paper App. B "Successful-episode inference costs" and the
real-robot "A6000--Jetson cost model").

For each successful episode i: T_i = N_V,i t_V + N_L,i t_L and E_i = N_V,i e_V + N_L,i e_L, averaged over
the condition's successful episodes; reductions are 1 - cost / cost of the reference condition.

The local path is priced per family: rows whose local path runs one ULAP member (single, risk) with the
profile's single-predictor device `local`, rows running K >= 2 members (ensemble, risk_ensemble,
latency_ulap with K members) with its `local_ensemble` device, which must have been measured with
exactly K members (App. 'Real robot x GR00T N1.7', the measured Jetson Orin Nano costs table prints both, 19.73 ms / 0.1140 J single and
20.72 ms / 0.1221 J for the two-member ensemble). A profile with no figure for a row's member count
does not price that row (`unpriced_conditions`) rather than price it with another path's figure.

N_L also counts the ULAP passes the risk-aware (credit) scheduler runs at VLA decisions for its risk
score (paper App. D: "ULAP computes the risk embedding at every post-initial boundary"; the episodes
column `risk_evals`): local-path work that executes no chunk, priced as one local call each,
T_i = N_V t_V + (N_L + N_R) t_L and likewise E_i (our reading: the App. B formula counts "local-path
invocations", and these are invocations).

Device tables live in device_costs.toml (beside this module) with their sources. `profile_latency` measures a callable
the way the paper profiles a path: warm-up calls, then timed blocks.
"""
from __future__ import annotations

import statistics
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

from ulap.io.tables import COSTS

COSTS_COLUMNS = COSTS.names
DEFAULT_TABLE = Path(__file__).resolve().parent / "device_costs.toml"


class CostTableError(ValueError):
    """A cost table or episode row is malformed (one line, naming the file/row and key)."""


@dataclass(frozen=True)
class DeviceCost:
    """Mean cost of one invocation of a path on one device."""
    name: str
    time_s: float
    energy_j: float | None = None        # None: not measured
    per: str = "call"                    # "call" or "action" (SP-VLA extrapolated action)
    source: str = ""
    members: int | None = None           # ULAP members the path runs (None: not a ULAP path, e.g. ACT)


@dataclass(frozen=True)
class CostProfile:
    """A VLA device paired with local-path devices (paper: GR00T on A6000 + ULAP on Jetson): `local` for
    rows whose local path runs one ULAP member or is not ULAP (ACT, SP-VLA, RT-Cache), `local_ensemble`
    for rows running `local_ensemble.members` >= 2 members (None: this profile has no ensemble figure)."""
    name: str
    vla: DeviceCost
    local: DeviceCost
    source: str = ""
    local_ensemble: DeviceCost | None = None

    def local_for(self, members: int) -> DeviceCost | None:
        """The device pricing the local path of a row with `members` ULAP members, or None if unmeasured."""
        if members <= 1:
            return self.local
        ens = self.local_ensemble
        return ens if ens is not None and ens.members == members else None


def _device(path: str, name: str, entry: Mapping) -> DeviceCost:
    where = f"{path}: device '{name}'"
    if not isinstance(entry, Mapping):
        raise CostTableError(f"{where}: expected a table")
    unknown = set(entry) - {"time_ms", "energy_j", "per", "source", "note", "members"}
    if unknown:
        raise CostTableError(f"{where}: unknown key '{sorted(unknown)[0]}'")
    for key in ("time_ms", "source"):
        if key not in entry:
            raise CostTableError(f"{where}: missing key '{key}'")
    t, e = entry["time_ms"], entry.get("energy_j")
    if isinstance(t, bool) or not isinstance(t, (int, float)) or t <= 0:
        raise CostTableError(f"{where} key 'time_ms': expected a positive number, got {t!r}")
    if e is not None and (isinstance(e, bool) or not isinstance(e, (int, float)) or e < 0):
        raise CostTableError(f"{where} key 'energy_j': expected a non-negative number, got {e!r}")
    per = entry.get("per", "call")
    if per not in ("call", "action"):
        raise CostTableError(f"{where} key 'per': expected 'call' or 'action', got {per!r}")
    m = entry.get("members")
    if m is not None and (isinstance(m, bool) or not isinstance(m, int) or m < 1):
        raise CostTableError(f"{where} key 'members': expected an integer >= 1 (ULAP members the path runs), got {m!r}")
    return DeviceCost(name, float(t) / 1000.0, None if e is None else float(e), per, str(entry["source"]), m)


def load_cost_table(path: str | Path = DEFAULT_TABLE) -> tuple[dict[str, DeviceCost], dict[str, CostProfile]]:
    """Read devices and profiles from a costs TOML; every profile must name listed devices."""
    path = str(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise CostTableError(f"{path}: cost table not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise CostTableError(f"{path}: malformed TOML: {exc}") from None
    devices = {n: _device(path, n, d) for n, d in data.get("device", {}).items()}
    profiles = {}
    for name, entry in data.get("profile", {}).items():
        unknown = set(entry) - {"vla", "local", "local_ensemble", "source"}
        if unknown:
            raise CostTableError(f"{path}: profile '{name}': unknown key '{sorted(unknown)[0]}'")
        for key in ("vla", "local", "local_ensemble"):
            if key not in entry:
                if key == "local_ensemble":
                    continue
                raise CostTableError(f"{path}: profile '{name}': missing key '{key}'")
            if entry[key] not in devices:
                raise CostTableError(f"{path}: profile '{name}' key '{key}': unknown device "
                                     f"'{entry[key]}' (devices: {', '.join(sorted(devices))})")
        local, ens = devices[entry["local"]], devices.get(entry.get("local_ensemble", ""))
        if local.members is not None and local.members != 1:
            raise CostTableError(f"{path}: profile '{name}' key 'local': device '{local.name}' runs {local.members} "
                                 f"members, expected the single predictor (members = 1) or a non-ULAP path")
        if ens is not None and (ens.members is None or ens.members < 2):
            raise CostTableError(f"{path}: profile '{name}' key 'local_ensemble': device '{ens.name}' runs "
                                 f"{ens.members or 1} member(s), expected an ensemble (members >= 2)")
        profiles[name] = CostProfile(name, devices[entry["vla"]], local, str(entry.get("source", "")), ens)
    return devices, profiles


def measured_profile(measured: Mapping, members: int) -> CostProfile:
    """This machine's profile from the costs stage's measured.json (`ulap.jobs.profile.measure`):
    'vla' the base policy's act, 'ulap_1' the single-predictor local path, 'ulap_K' the K-member one;
    mean seconds per call, no energy (not measured here)."""
    def mean(key: str) -> float:
        if key not in measured or "mean" not in measured[key]:
            raise CostTableError(f"measured.json: missing '{key}' (expected keys vla, ulap_1"
                                 f"{f', ulap_{members}' if members > 1 else ''})")
        return float(measured[key]["mean"])
    source = "measured in this stage (warm-up, then timed blocks)"
    ens = (DeviceCost(f"ulap_{members}_this_machine", mean(f"ulap_{members}"), source=source,
                      members=members) if members > 1 else None)
    return CostProfile("this_machine", DeviceCost("base_policy_this_machine", mean("vla"), source=source),
                       DeviceCost("ulap_1_this_machine", mean("ulap_1"), source=source, members=1), source, ens)


def measured_act_profile(measured: Mapping) -> CostProfile:
    """This machine's ACT comparison profile ('this_machine_act'): measured.json's 'vla' with 'act' (ACT's local
    path: the current views encoded, one z = 0 pass); mean seconds per call, no energy."""
    for key in ("vla", "act"):
        if key not in measured or "mean" not in measured[key]:
            raise CostTableError(f"measured.json: missing '{key}' (expected keys vla and act)")
    source = "measured in this stage (warm-up, then timed blocks)"
    return CostProfile("this_machine_act", DeviceCost("base_policy_this_machine", float(measured["vla"]["mean"]),
                                                      source=source),
                       DeviceCost("act_this_machine", float(measured["act"]["mean"]), source=source), source)


def episode_cost(vla_calls: float, local_calls: float, profile: CostProfile, members: int = 1,
                 risk_evals: float = 0) -> tuple[float, float | None]:
    """(T_i seconds, E_i joules or None) for one episode (App. B), the local path priced with the device of
    its member count and the risk-only ULAP passes (App. D) counted as local calls."""
    dev = profile.local_for(members)
    if dev is None:
        raise CostTableError(f"profile '{profile.name}': no local-path figure for {members} ULAP members")
    n_local = local_calls + risk_evals
    t = vla_calls * profile.vla.time_s + n_local * dev.time_s
    known = profile.vla.energy_j is not None and dev.energy_j is not None
    e = vla_calls * profile.vla.energy_j + n_local * dev.energy_j if known else None
    return t, e


def reduction(value: float | None, baseline: float | None) -> float | None:
    """1 - value / baseline, or None when either is unknown or the baseline is zero."""
    if value is None or baseline is None or baseline == 0:
        return None
    return 1.0 - value / baseline




def _int(row: Mapping, key: str, idx: int) -> int:
    try:
        return int(row[key])
    except KeyError:
        raise CostTableError(f"episode row {idx}: missing column '{key}'") from None
    except (TypeError, ValueError):
        raise CostTableError(f"episode row {idx}: column '{key}' = {row[key]!r}, expected an integer") from None


def condition_costs(rows: Iterable[Mapping], profile: CostProfile) -> dict[str, dict]:
    """Per condition (first-appearance order): successes, mean counts and mean T_i/E_i over successes.

    Rows follow the `episodes.csv` contract (members and risk_evals included); infra_failure rows are
    skipped (only valid trials count). `priced` is False where the profile cannot price the condition's
    member count (see `unpriced_conditions`; its costs are then None); `local_device` names the device
    pricing its local-path invocations ('' when its successes have none, e.g. VLA-only).
    """
    acc: dict[str, dict] = {}
    for idx, row in enumerate(rows):
        if "infra_failure" in row and _int(row, "infra_failure", idx):
            continue
        cond = row.get("condition")
        if not cond:
            raise CostTableError(f"episode row {idx}: missing column 'condition'")
        members = _int(row, "members", idx)
        a = acc.setdefault(cond, {"condition": cond, "family": row.get("family", ""), "rho": row.get("rho", ""),
                                  "delay_steps": row.get("delay_steps", ""), "members": members,
                                  "n": 0, "v": 0, "l": 0, "r": 0})
        if members != a["members"]:
            raise CostTableError(f"episode row {idx}: condition {cond} has members {members}, earlier rows {a['members']}")
        risk_evals = _int(row, "risk_evals", idx)
        if not _int(row, "success", idx):
            continue
        a["n"] += 1
        a["v"] += _int(row, "vla_calls", idx)
        a["l"] += _int(row, "local_calls", idx)
        a["r"] += risk_evals
    out = {}
    for cond, a in acc.items():
        n, dev = a["n"], profile.local_for(a["members"])
        nv, nl, nr = (a["v"] / n, a["l"] / n, a["r"] / n) if n else (None, None, None)
        # mean of T_i equals T at the mean counts because T_i is linear in the counts
        t, e = episode_cost(nv, nl, profile, a["members"], nr) if n and dev is not None else (None, None)
        out[cond] = {"condition": cond, "family": a["family"], "rho": a["rho"], "delay_steps": a["delay_steps"],
                     "members": a["members"], "priced": dev is not None,
                     "local_device": dev.name if dev is not None and a["l"] + a["r"] > 0 else "",
                     "successes": n, "vla_calls_per_success": nv, "local_calls_per_success": nl,
                     "risk_evals_per_success": nr, "time_per_success_s": t, "energy_per_success_j": e}
    return out


def unpriced_conditions(rows: Iterable[Mapping], profile: CostProfile) -> list[str]:
    """Conditions whose local path the profile has no figure for (e.g. an ensemble under a profile that
    measured only the single predictor); `cost_rows` leaves them out."""
    return [c for c, v in condition_costs(rows, profile).items() if not v["priced"]]


def _baseline_of(c: dict, by_cond: dict[str, dict], baseline: str) -> dict | None:
    """The reference: latency_ulap -> latency_vla_only with the same delay_steps; else `baseline`."""
    if c["family"] in ("latency_ulap", "latency_vla_only"):
        for other in by_cond.values():
            if other["family"] == "latency_vla_only" and str(other["delay_steps"]) == str(c["delay_steps"]):
                return other
        return None
    return by_cond.get(baseline)


def cost_rows(rows: Iterable[Mapping], profile: CostProfile, baseline: str = "vla_only") -> list[dict]:
    """`costs.csv` rows (COSTS_COLUMNS) for one profile; unknown values are ''."""
    by_cond = {c: v for c, v in condition_costs(rows, profile).items() if v["priced"]}
    out = []
    for c in by_cond.values():
        ref = _baseline_of(c, by_cond, baseline)
        tr = reduction(c["time_per_success_s"], ref and ref["time_per_success_s"])
        er = reduction(c["energy_per_success_j"], ref and ref["energy_per_success_j"])
        row = {k: c.get(k) for k in COSTS_COLUMNS}
        row.update(profile=profile.name, time_reduction=tr, energy_reduction=er)
        out.append({k: ("" if v is None else v) for k, v in row.items()})
    return out


def _quantile(sorted_xs: Sequence[float], q: float) -> float:
    """Linear-interpolation quantile (numpy's default method)."""
    pos = (len(sorted_xs) - 1) * q
    lo = int(pos)
    hi = min(lo + 1, len(sorted_xs) - 1)
    return sorted_xs[lo] + (sorted_xs[hi] - sorted_xs[lo]) * (pos - lo)


def profile_latency(fn: Callable[[], object], warmup: int, blocks: int, calls_per_block: int,
                    clock: Callable[[], float] = time.perf_counter) -> dict:
    """Warm-up calls, then `blocks` timed blocks of single calls (App. B: 300 warm-up calls, then blocks).

    Returns seconds: mean, p50, p90 over all timed calls, n, and the per-block means (the paper keeps
    the stable final blocks for SP-VLA).
    """
    for name, v, least in (("warmup", warmup, 0), ("blocks", blocks, 1), ("calls_per_block", calls_per_block, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < least:
            raise ValueError(f"profile_latency: {name} = {v!r}, expected an integer >= {least}")
    for _ in range(warmup):
        fn()
    times, block_means = [], []
    for _ in range(blocks):
        block = []
        for _ in range(calls_per_block):
            t0 = clock()
            fn()
            block.append(clock() - t0)
        block_means.append(statistics.fmean(block))
        times.extend(block)
    xs = sorted(times)
    return {"mean": statistics.fmean(times), "p50": _quantile(xs, 0.5), "p90": _quantile(xs, 0.9),
            "n": len(times), "block_means": block_means}
