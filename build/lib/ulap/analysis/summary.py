"""Summary tables and consistency checks for `evaluate` per-episode rows (paper App. B "Metrics",
App. D/E statistics; column contracts in the project's shared schemas).

Every number is recomputed from integer counts: success rate = successes / episodes with a Wilson 95 %
interval; retention = success rate / the reference's success rate on the same (task, init_id) pairs;
call reduction = 1 - sum C / sum C_reference over all paired episodes incl. failures (App. B);
exact McNemar vs the reference (mcnemar_b = condition succeeded and reference failed, mcnemar_c =
the reverse) with Holm across the conditions of one family for each task (App. D/E).
The reference of `latency_ulap` is the `latency_vla_only` condition with the same delay_steps; of
every other family it is the single `vla_only` condition. Reference rows leave the McNemar fields empty.
Missing values are '' so rows can go straight to csv.DictWriter.
"""
from __future__ import annotations

from collections import defaultdict
from fractions import Fraction
from typing import Iterable, Mapping, Sequence

from ulap.analysis.stats import holm, mcnemar_exact, wilson_interval
from ulap.control.schedulers import ScheduleMismatch, check_schedule, format_fraction
from ulap.io.tables import COMPARE, EPISODES, LATENCY, LONGER_CHUNK, SUMMARY

EPISODE_COLUMNS = EPISODES.names
SUMMARY_COLUMNS = SUMMARY.names
COMPARE_COLUMNS = COMPARE.names
LATENCY_COLUMNS = LATENCY.names
LONGER_CHUNK_COLUMNS = LONGER_CHUNK.names
FAMILIES = ["vla_only", "single", "ensemble", "risk", "risk_ensemble", "act", "sp_vla", "rt_cache", "longer_chunk",
            "latency_vla_only", "latency_ulap"]
CREDIT_FAMILIES = ("risk", "risk_ensemble")  # App. D credit scheduler: ULAP runs at every post-initial boundary
REFERENCE_FAMILIES = ("vla_only", "latency_vla_only")   # the base policy alone: what the others are measured against
PRIOR_METHODS = ("act", "sp_vla", "rt_cache")   # the paper's comparison methods (§4.2), each with its own local path
# scheduler that must reproduce each family's decision string; None = not replayable (own trigger rule)
FAMILY_SCHEDULER = {"vla_only": "vla_only", "longer_chunk": "vla_only", "latency_vla_only": "vla_only",
                    "single": "fixed", "ensemble": "fixed", "latency_ulap": "fixed", "risk": "credit", "risk_ensemble": "credit",
                    "act": "fixed", "sp_vla": None, "rt_cache": None}   # ACT: ULAP's fixed scheduler (App. B)
ALL = "ALL"
TOLERANCE = 1e-12
RETENTION_BAR = 0.95   # the paper's green band: >= 95 % of VLA-only success retained (§4.1, App. B)
_INTS = ("success", "steps", "vla_calls", "local_calls", "decisions", "infra_failure", "risk_evals")
_OPTIONAL_INTS = ("members", "delay_steps", "exec_horizon", "seed")
_META = ("family", "rho", "members", "delay_steps", "exec_horizon")


def _int(value, field: str, optional: bool = False):
    if optional and (value is None or value == ""):
        return None
    if isinstance(value, bool) or isinstance(value, float):
        value = int(value) if float(value).is_integer() else value
    try:
        return int(value) if isinstance(value, int) else int(str(value).strip())
    except ValueError:
        raise ValueError(f"{field}: expected an integer, got {value!r}") from None


def _rho(value):
    if value is None or value == "":
        return None
    try:
        rho = Fraction(repr(value)) if isinstance(value, float) else Fraction(str(value).strip())
    except (ValueError, ZeroDivisionError):
        raise ValueError(f"rho: expected a number in [0, 1], got {value!r}") from None
    if not 0 <= rho <= 1:
        raise ValueError(f"rho: expected a number in [0, 1], got {value!r}")
    return rho


def parse_episode(row: Mapping, where: str = "row") -> dict:
    """Typed copy of one episodes.csv row (strings or typed values); one-line ValueError on bad fields."""
    missing = [c for c in EPISODE_COLUMNS if c not in row]
    if missing:
        raise ValueError(f"{where}: missing columns {missing}")
    try:
        out = {"task": str(row["task"]), "init_id": str(row["init_id"]), "condition": str(row["condition"]),
               "family": str(row["family"]), "rho": _rho(row["rho"]), "schedule": str(row["schedule"])}
        out.update({f: _int(row[f], f) for f in _INTS})
        out.update({f: _int(row[f], f, optional=True) for f in _OPTIONAL_INTS})
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    if out["family"] not in FAMILIES:
        raise ValueError(f"{where}: family: expected one of {FAMILIES}, got {out['family']!r}")
    for f in ("success", "infra_failure"):
        if out[f] not in (0, 1):
            raise ValueError(f"{where}: {f}: expected 0 or 1, got {out[f]}")
    return out


def _group(episodes: Iterable[dict]) -> dict[str, dict[tuple, dict]]:
    """condition -> {(task, init_id): episode}; duplicates and inconsistent condition metadata raise."""
    out: dict[str, dict[tuple, dict]] = defaultdict(dict)
    for ep in episodes:
        cond = out[ep["condition"]]
        key = (ep["task"], ep["init_id"])
        if key in cond:
            raise ValueError(f"condition {ep['condition']}: duplicate episode task={key[0]} init_id={key[1]}")
        if cond:
            first = next(iter(cond.values()))
            for f in _META:
                if ep[f] != first[f]:
                    raise ValueError(f"condition {ep['condition']}: {f} is both {first[f]} and {ep[f]}")
        cond[key] = ep
    return dict(out)


def _sort_key(cond: str, eps: dict) -> tuple:
    ep = next(iter(eps.values()))
    return (FAMILIES.index(ep["family"]), ep["delay_steps"] or 0, ep["rho"] or 0, ep["members"] or 0,
            ep["exec_horizon"] or 0, cond)


def _reference(cond: str, groups: dict) -> str:
    ep = next(iter(groups[cond].values()))
    if ep["family"] in REFERENCE_FAMILIES:
        return cond
    want = "latency_vla_only" if ep["family"] == "latency_ulap" else "vla_only"
    found = [c for c, eps in groups.items() if next(iter(eps.values()))["family"] == want
             and (want == "vla_only" or next(iter(eps.values()))["delay_steps"] == ep["delay_steps"])]
    if len(found) != 1:
        raise ValueError(f"condition {cond}: expected exactly one {want} reference condition"
                         f"{' with delay_steps=' + str(ep['delay_steps']) if want != 'vla_only' else ''}, "
                         f"found {len(found)}")
    return found[0]


def _paired(cond: str, eps: dict, ref: str, ref_eps: dict, task=None) -> list[tuple[dict, dict]]:
    """(episode, reference episode) pairs for one task or (task=None) all tasks of `cond`."""
    tasks = sorted({t for t, _ in eps}) if task is None else [task]
    pairs = []
    for t in tasks:
        mine = {k for k in eps if k[0] == t}
        theirs = {k for k in ref_eps if k[0] == t}
        if mine != theirs:
            raise ValueError(f"condition {cond} vs {ref}: task {t} has {len(mine)} episodes, the reference "
                             f"{len(theirs)}, {len(mine ^ theirs)} unpaired")
        pairs += [(eps[k], ref_eps[k]) for k in sorted(mine)]
    return pairs


def _ratio(num: int, den: int):
    return float(Fraction(num, den)) if den else ""


def _stats_row(pairs: list[tuple[dict, dict]], is_reference: bool) -> dict:
    n = len(pairs)
    succ = sum(e["success"] for e, _ in pairs)
    ref_succ = sum(r["success"] for _, r in pairs)
    calls = sum(e["vla_calls"] for e, _ in pairs)
    ref_calls = sum(r["vla_calls"] for _, r in pairs)
    low, high = wilson_interval(succ, n)
    row = {"episodes": n, "successes": succ, "success_rate": _ratio(succ, n), "wilson_low": low,
           "wilson_high": high, "retention": _ratio(succ, ref_succ), "vla_calls": calls,
           "vla_calls_baseline": ref_calls, "call_reduction": float(1 - Fraction(calls, ref_calls)) if ref_calls
           else "", "mcnemar_b": "", "mcnemar_c": "", "mcnemar_p": "", "holm_p": ""}
    if not is_reference:
        b = sum(e["success"] == 1 and r["success"] == 0 for e, r in pairs)
        c = sum(e["success"] == 0 and r["success"] == 1 for e, r in pairs)
        row.update(mcnemar_b=b, mcnemar_c=c, mcnemar_p=mcnemar_exact(b, c))
    return row


def _apply_holm(rows: list[dict], group_fields: Sequence[str]) -> None:
    groups = defaultdict(list)
    for row in rows:
        if row["mcnemar_p"] != "":
            groups[tuple(row[f] for f in group_fields)].append(row)
    for members in groups.values():
        for row, adj in zip(members, holm([r["mcnemar_p"] for r in members])):
            row["holm_p"] = adj


def _parse_all(rows: Iterable[Mapping]) -> dict:
    return _group(parse_episode(r, f"episode row {i + 1}") for i, r in enumerate(rows))


def summarize(rows: Iterable[Mapping]) -> list[dict]:
    """summary.csv rows (SUMMARY_COLUMNS): one per condition and task, plus task 'ALL'."""
    groups = _parse_all(rows)
    out = []
    for cond in sorted(groups, key=lambda c: _sort_key(c, groups[c])):
        eps, ref = groups[cond], _reference(cond, groups)
        ep = next(iter(eps.values()))
        head = {"condition": cond, "family": ep["family"], "rho": "" if ep["rho"] is None else
                format_fraction(ep["rho"]), "members": "" if ep["members"] is None else ep["members"]}
        for task in sorted({t for t, _ in eps}) + [ALL]:
            pairs = _paired(cond, eps, ref, groups[ref], None if task == ALL else task)
            out.append({**head, "task": task, **_stats_row(pairs, ref == cond)})
    _apply_holm(out, ("family", "task"))
    return out


def paired_comparisons(rows: Iterable[Mapping], family_a: str = "single",
                       family_b: str = "ensemble") -> list[dict]:
    """COMPARE_COLUMNS rows: family_a vs family_b at each shared rho, per task and ALL; a_wins = a
    succeeded and b failed; Holm across the fractions of each task (App. E)."""
    groups = _parse_all(rows)
    by_family = defaultdict(list)
    for cond in sorted(groups, key=lambda c: _sort_key(c, groups[c])):
        by_family[next(iter(groups[cond].values()))["family"]].append(cond)
    out = []
    for ca in by_family[family_a]:
        rho = next(iter(groups[ca].values()))["rho"]
        for cb in [c for c in by_family[family_b] if next(iter(groups[c].values()))["rho"] == rho]:
            for task in sorted({t for t, _ in groups[ca]}) + [ALL]:
                pairs = _paired(cb, groups[cb], ca, groups[ca], None if task == ALL else task)
                a_wins = sum(a["success"] == 1 and b["success"] == 0 for b, a in pairs)
                b_wins = sum(a["success"] == 0 and b["success"] == 1 for b, a in pairs)
                out.append({"family_a": family_a, "family_b": family_b,
                            "rho": "" if rho is None else format_fraction(rho), "task": task,
                            "condition_a": ca, "condition_b": cb, "episodes": len(pairs),
                            "successes_a": sum(a["success"] for _, a in pairs),
                            "successes_b": sum(b["success"] for b, _ in pairs), "a_wins": a_wins,
                            "b_wins": b_wins, "mcnemar_p": mcnemar_exact(a_wins, b_wins), "holm_p": ""})
    _apply_holm(out, ("family_a", "family_b", "task"))
    return out


# compare.csv: single vs ensemble (App. B "Ensemble results"), and each fixed-schedule family vs the
# risk-aware (credit) family on the SAME predictor (App. D: "Both schedulers use the same predictor")
COMPARISON_PAIRS = (("single", "ensemble"), ("single", "risk"), ("ensemble", "risk_ensemble"))


def all_comparisons(rows: Iterable[Mapping]) -> list[dict]:
    """compare.csv rows: `paired_comparisons` for every pair of COMPARISON_PAIRS present in `rows`."""
    rows = list(rows)
    out = []
    for a, b in COMPARISON_PAIRS:
        out += paired_comparisons(rows, a, b)
    return out


def latency_table(rows: Iterable[Mapping]) -> list[dict]:
    """latency.csv rows (LATENCY_COLUMNS), pooled over tasks; mcnemar_p vs latency_vla_only at the same delay."""
    rows = list(rows)
    summary = [r for r in summarize(rows) if r["task"] == ALL and r["family"] in ("latency_vla_only", "latency_ulap")]
    groups = _parse_all(rows)
    out = []
    for r in summary:
        delay = next(iter(groups[r["condition"]].values()))["delay_steps"]
        out.append({"condition": r["condition"], "delay_steps": "" if delay is None else delay,
                    **{c: r[c] for c in LATENCY_COLUMNS[2:]}})
    return out


def longer_chunk_table(rows: Iterable[Mapping]) -> list[dict]:
    """longer_chunk.csv rows (LONGER_CHUNK_COLUMNS): the vla_only reference on the longer-chunk episodes,
    then each longer_chunk condition; call_reduction is relative to VLA-only at the standard horizon (App. F)."""
    groups = _parse_all(rows)
    conds = [c for c in sorted(groups, key=lambda c: _sort_key(c, groups[c]))
             if next(iter(groups[c].values()))["family"] == "longer_chunk"]
    if not conds:
        return []
    ref = _reference(conds[0], groups)
    keys = set(groups[conds[0]])
    for c in conds:
        if set(groups[c]) != keys:
            raise ValueError(f"condition {c}: expected the same episodes as {conds[0]}")
    out = []
    for cond in [ref] + conds:
        pairs = _paired(cond, {k: groups[cond][k] for k in keys}, ref, groups[ref])
        stats = _stats_row(pairs, cond == ref)
        horizon = pairs[0][0]["exec_horizon"]
        out.append({"condition": cond, "exec_horizon": "" if horizon is None else horizon,
                    **{c: stats[c] for c in LONGER_CHUNK_COLUMNS[2:]}})
    return out


# ---- consistency checks of the evaluate stage ----

_MAX_PER_CHECK = 20


class _Failures(list):
    """Failure messages, at most _MAX_PER_CHECK per check name (then one "... more" line)."""

    def __init__(self):
        super().__init__()
        self.counts = defaultdict(int)

    def add(self, check: str, message: str) -> None:
        self.counts[check] += 1
        if self.counts[check] <= _MAX_PER_CHECK:
            self.append(f"{check}: {message}")

    def finish(self) -> list[str]:
        more = [f"{c}: ... and {n - _MAX_PER_CHECK} more failures" for c, n in self.counts.items()
                if n > _MAX_PER_CHECK]
        return list(self) + more


def _same(expected, found, column: str) -> bool:
    if expected == "":
        return found is None or found == ""
    try:
        if column == "rho":
            return _rho(found) == _rho(expected)
        if isinstance(expected, str):
            return str(found) == expected
        if isinstance(expected, int):
            return _int(found, column) == expected
        value = float(found)
        return value == expected or abs(value - expected) <= TOLERANCE
    except (TypeError, ValueError):
        return False


def _compare_table(fails: _Failures, check: str, expected: list[dict], found: Iterable[Mapping],
                   key_fields: Sequence[str], columns: Sequence[str]) -> None:
    found_by_key = {}
    for i, row in enumerate(found):
        key = tuple(str(row.get(f, "")) for f in key_fields)
        if key in found_by_key:
            fails.add(check, f"duplicate row {'/'.join(key)}")
        found_by_key[key] = row
    exp_by_key = {tuple(str(r[f]) for f in key_fields): r for r in expected}
    for key in sorted(set(exp_by_key) - set(found_by_key)):
        fails.add(check, f"row {'/'.join(key)} expected, not found")
    for key in sorted(set(found_by_key) - set(exp_by_key)):
        fails.add(check, f"row {'/'.join(key)} found, not expected")
    for key in sorted(set(exp_by_key) & set(found_by_key)):
        for col in columns:
            exp, got = exp_by_key[key][col], found_by_key[key].get(col)
            if not _same(exp, got, col):
                fails.add(check, f"{'/'.join(key)} {col} expected {exp!r}, found {got!r}")


def _expected_for(spec, cond: str, family: str):
    if isinstance(spec, Mapping):
        return spec.get(cond, spec.get(family))
    return spec


def _check_grid(fails, groups, expected_tasks, expected_inits) -> None:
    check = "episodes per condition"
    for cond, eps in sorted(groups.items()):
        family = next(iter(eps.values()))["family"]
        tasks, inits = _expected_for(expected_tasks, cond, family), _expected_for(expected_inits, cond, family)
        if tasks is None or inits is None:
            fails.add(check, f"{cond}: no expected tasks/initial states given for family {family}")
            continue
        tasks = sorted(set(map(str, tasks)))
        n_inits = inits if isinstance(inits, int) else len(set(inits))
        found_tasks = sorted({t for t, _ in eps})
        if found_tasks != tasks:
            fails.add(check, f"{cond}: expected tasks {tasks}, found {found_tasks}")
        if len(eps) != len(tasks) * n_inits:
            fails.add(check, f"{cond}: expected {len(tasks)} tasks x {n_inits} initial states = "
                             f"{len(tasks) * n_inits} episodes, found {len(eps)}")
        for task in tasks:
            ids = {i for t, i in eps if t == task}
            if isinstance(inits, int):
                if len(ids) != inits:
                    fails.add(check, f"{cond}/{task}: expected {inits} initial states, found {len(ids)}")
            elif ids != set(map(str, inits)):
                missing, extra = sorted(set(map(str, inits)) - ids), sorted(ids - set(map(str, inits)))
                fails.add(check, f"{cond}/{task}: initial states missing {missing}, unexpected {extra}")


def _check_episode(fails, ep, risks, allow_infra_failures) -> None:
    name = f"{ep['condition']}/{ep['task']}/{ep['init_id']}"
    sched = ep["schedule"]
    if ep["vla_calls"] + ep["local_calls"] != ep["decisions"]:
        fails.add("calls add up", f"{name}: vla_calls + local_calls expected decisions={ep['decisions']}, "
                                  f"found {ep['vla_calls']} + {ep['local_calls']}")
    if len(sched) != ep["decisions"] or sched.count("V") != ep["vla_calls"] or sched.count("L") != ep["local_calls"]:
        fails.add("calls add up", f"{name}: schedule {sched!r} expected {ep['decisions']} decisions, "
                                  f"{ep['vla_calls']} V, {ep['local_calls']} L")
    # App. D: the credit scheduler runs ULAP at every post-initial boundary; at the ones that then call
    # the VLA that pass serves the risk only (risk_evals, local-path work the cost model prices)
    want = sched[1:].count("V") if ep["family"] in CREDIT_FAMILIES else 0
    if ep["risk_evals"] != want:
        fails.add("risk evaluations", f"{name}: risk_evals expected {want} (post-initial VLA decisions of a "
                                      f"credit schedule, else 0), found {ep['risk_evals']}")
    if ep["infra_failure"] and not allow_infra_failures:
        fails.add("infra failures", f"{name}: expected infra_failure 0, found 1")
    kind = FAMILY_SCHEDULER[ep["family"]]
    if kind is None:
        return
    try:
        if kind != "vla_only" and ep["rho"] is None:
            raise ValueError(f"rho: expected a local fraction for family {ep['family']}, found none")
        key = (ep["condition"], ep["task"], ep["init_id"])
        check_schedule(sched, ep["rho"], kind, risks.get(key) if risks and kind == "credit" else None)
    except (ScheduleMismatch, ValueError) as exc:
        fails.add("schedule replay", f"{name}: {exc}")


def check_evaluation(rows: Sequence[Mapping], summary_rows: Iterable[Mapping], expected_tasks,
                     expected_inits, *, compare_rows: Iterable[Mapping] | None = None,
                     latency_rows: Iterable[Mapping] | None = None,
                     longer_chunk_rows: Iterable[Mapping] | None = None,
                     risks: Mapping[tuple, Sequence[float]] | None = None,
                     expected_conditions: Iterable[str] | None = None,
                     allow_infra_failures: bool = False) -> list[str]:
    """Failures of the evaluate-stage checks (empty list = all pass), each naming the check, expected
    and found values. expected_tasks: task ids, or a mapping condition-or-family -> task ids;
    expected_inits: a count or the init ids of every task, or such a mapping. Optional tables
    (single-vs-ensemble comparisons, latency, longer-chunk) are recomputed and compared too; risks maps
    (condition, task, init_id) to the risk scores of a credit-scheduled episode (without them the
    decision string is only checked to be attainable by the credit rule); expected_conditions, if
    given, must be exactly the conditions present."""
    rows = list(rows)
    fails = _Failures()
    episodes = []
    for i, row in enumerate(rows):
        try:
            episodes.append(parse_episode(row, f"episode row {i + 1}"))
        except ValueError as exc:
            fails.add("rows parse", str(exc))
    if fails:
        return fails.finish()
    try:
        groups = _group(episodes)
    except ValueError as exc:
        return [f"episode identity: {exc}"]
    if not groups:
        return ["episodes per condition: expected at least one episode row, found none"]
    if expected_conditions is not None and set(expected_conditions) != set(groups):
        fails.add("conditions", f"expected {sorted(set(expected_conditions))}, found {sorted(groups)}")
    _check_grid(fails, groups, expected_tasks, expected_inits)
    for ep in episodes:
        _check_episode(fails, ep, risks, allow_infra_failures)
    for cond, eps in sorted(groups.items()):
        try:
            ref = _reference(cond, groups)
            pairs = _paired(cond, eps, ref, groups[ref])
        except ValueError as exc:
            fails.add("pairing", str(exc))
            continue
        for ep, rep in pairs:
            if ep["seed"] is not None and rep["seed"] is not None and ep["seed"] != rep["seed"]:
                fails.add("pairing", f"{cond}/{ep['task']}/{ep['init_id']}: seed expected {rep['seed']} "
                                     f"(as in {ref}), found {ep['seed']}")
    if fails.counts.get("pairing"):
        return fails.finish()
    tables = [("summary matches rows", summarize, summary_rows, ("condition", "task"), SUMMARY_COLUMNS),
              ("comparison matches rows", all_comparisons, compare_rows, ("condition_a", "condition_b", "task"),
               COMPARE_COLUMNS),
              ("latency matches rows", latency_table, latency_rows, ("condition",), LATENCY_COLUMNS),
              ("longer-chunk matches rows", longer_chunk_table, longer_chunk_rows, ("condition",),
               LONGER_CHUNK_COLUMNS)]
    for check, build, found, key_fields, columns in tables:
        if found is None:
            continue
        try:
            _compare_table(fails, check, build(rows), found, key_fields, columns)
        except ValueError as exc:
            fails.add(check, str(exc))
    return fails.finish()


def compare_reruns(rows_a: Iterable[Mapping], rows_b: Iterable[Mapping],
                   families: Sequence[str] = ("vla_only",)) -> list[str]:
    """Differences between two runs' episode rows of the given families (rerun determinism check)."""
    fails = _Failures()
    runs = []
    for rows in (rows_a, rows_b):
        eps = [parse_episode(r, f"episode row {i + 1}") for i, r in enumerate(rows)]
        runs.append({(e["condition"], e["task"], e["init_id"]): e for e in eps if e["family"] in families})
    a, b = runs
    for key in sorted(set(a) ^ set(b)):
        fails.add("rerun identical", f"episode {'/'.join(key)} in only one run")
    for key in sorted(set(a) & set(b)):
        for col in EPISODE_COLUMNS:
            if a[key][col] != b[key][col]:
                fails.add("rerun identical", f"{'/'.join(key)} {col}: first run {a[key][col]!r}, "
                                             f"second {b[key][col]!r}")
    return fails.finish()


def summarize_suites(rows: Iterable[Mapping], suite_of: Mapping[str, str]) -> list[dict]:
    """summary.csv rows per suite (the `task` column holds the suite; paper: per-suite results, e.g.
    LIBERO's four suites): each suite's tasks pooled, paired with the same reference, Holm across
    the fractions of each suite. No 'ALL' rows (summary.csv has them)."""
    pooled = []
    for r in rows:
        if r["task"] not in suite_of:
            raise ValueError(f"episode row of task {r['task']!r}: no suite given for it")
        pooled.append({**r, "task": suite_of[r["task"]], "init_id": f"{r['task']}/{r['init_id']}"})
    out = [r for r in summarize(pooled) if r["task"] != ALL]
    _apply_holm(out, ("family", "task"))
    return out
