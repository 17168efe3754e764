"""The CSV tables the stages exchange, each defined once: its columns, their types and its parser.

Written with the csv module (no pandas): fixed columns, floats as their shortest round-trip text,
None as ''. Reading gives typed rows; a malformed cell is a one-line ValueError naming the file,
the row (1 = first data row) and the column.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

# column types: str | int | float | int? | float? (? = may be empty, read as None)
_PARSE = {"str": str, "int": int, "float": float}


@dataclass(frozen=True)
class Table:
    name: str                          # file name inside its artifact, e.g. "summary.csv"
    columns: tuple[tuple[str, str], ...]

    @property
    def names(self) -> list[str]:
        return [c for c, _ in self.columns]

    def write(self, path: Path, rows: Iterable[Mapping], extra: Iterable[str] = ()) -> None:
        """Rows as dicts; every column must be present (extras raise). `extra`: columns beyond the schema."""
        write_csv(path, self.names + list(extra), rows)

    def read(self, path: Path) -> list[dict]:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            missing = [c for c in self.names if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"{path}: missing column(s) {', '.join(missing)} (table {self.name})")
            return [self.parse_row(r, f"{path}: row {i}") for i, r in enumerate(reader, 1)]

    def parse_row(self, row: Mapping, where: str) -> dict:
        out = dict(row)
        for col, kind in self.columns:
            out[col] = _cell(row.get(col), kind, f"{where}: column '{col}'")
        return out


def _cell(value, kind: str, where: str):
    optional = kind.endswith("?")
    base = kind.rstrip("?")
    if value is None or value == "":
        if optional:
            return None
        if base == "str":
            return ""
        raise ValueError(f"{where}: expected {base}, got an empty cell")
    if not isinstance(value, str):
        return _PARSE[base](value)
    try:
        return _PARSE[base](value) if base != "int" else int(value.strip())
    except ValueError:
        raise ValueError(f"{where}: expected {base}, got {value!r}") from None


def _t(name: str, spec: str) -> Table:
    """Table from 'col:type col:type ...' (type defaults to str)."""
    cols = []
    for item in spec.split():
        col, _, kind = item.partition(":")
        cols.append((col, kind or "str"))
    return Table(name, tuple(cols))


# collect
COLLECT_EPISODES = _t("episodes.csv", "task split init_id index:int seed:int success:int steps:int decisions:int "
                      "policy_calls:int frames:int infra_retries:int file")
# audit
AUDIT = _t("audit.csv", "task train:int eval:int min_linf:float nearest_train nearest_eval")
# encode
FEATURES = _t("features.csv", "task init_id file frames:int steps:int")
# evaluate
EPISODES = _t("episodes.csv", "task init_id condition family rho members:int? delay_steps:int? exec_horizon:int? "
              "seed:int? success:int steps:int vla_calls:int local_calls:int decisions:int schedule infra_failure:int "
              "risk_evals:int")
EPISODES_EXTRA = ("infra_retries", "risks")
SUMMARY = _t("summary.csv", "condition family rho members:int? task episodes:int successes:int success_rate:float? "
             "wilson_low:float? wilson_high:float? retention:float? vla_calls:int vla_calls_baseline:int? "
             "call_reduction:float? mcnemar_b:int? mcnemar_c:int? mcnemar_p:float? holm_p:float?")
COMPARE = _t("compare.csv", "family_a family_b rho task condition_a condition_b episodes:int successes_a:int "
             "successes_b:int a_wins:int b_wins:int mcnemar_p:float? holm_p:float?")
LATENCY = _t("latency.csv", "condition delay_steps:int episodes:int successes:int success_rate:float? "
             "wilson_low:float? wilson_high:float? mcnemar_p:float?")
LONGER_CHUNK = _t("longer_chunk.csv", "condition exec_horizon:int episodes:int successes:int success_rate:float? "
                  "vla_calls:int call_reduction:float?")
TIMING = _t("timing.csv", "task init_id condition vla_calls:int vla_ms_total:float local_calls:int "
            "local_ms_total:float risk_evals:int risk_ms_total:float sim_ms:float render_ms:float decide_ms:float total_ms:float")
TIME_BREAKDOWN = _t("time_breakdown.csv", "family episodes:int total_ms:float ms_per_episode:float "
                    + " ".join(f"{k}_ms:float {k}_share:float?" for k in ("sim", "render", "vla", "local", "other")))
# replay
REPLAY = _t("replay.csv", "signal fraction rmse_reduction_pct:float?")
REPLAY_DETAILS = _t("replay_details.csv", "signal fraction task rmse_candidate:float? rmse_fixed:float? "
                    "rmse_reduction_pct:float? retained_decisions:int decisions:int episodes:int")
# plan
PLAN = _t("plan.csv", "task robots:int condition weight:float task_success:float task_calls_per_s:float")
# costs
COSTS = _t("costs.csv", "condition family rho profile local_device successes:int vla_calls_per_success:float? "
           "local_calls_per_success:float? risk_evals_per_success:float? time_per_success_s:float? "
           "energy_per_success_j:float? "
           "time_reduction:float? energy_reduction:float?")
COMPARISON_COSTS = Table("comparison_costs.csv", COSTS.columns)
# claims
CLAIMS = _t("claims.csv", "id status reported recomputed rule where note")


def write_csv(path: Path, columns: list[str], rows: Iterable[Mapping]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="raise", lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k, "")) for k in columns})


def read_csv(path: Path, required: list[str] | None = None) -> list[dict]:
    """Untyped rows (strings) of a CSV outside the schemas above (e.g. a user's power trace)."""
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = [c for c in (required or []) if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(missing)}")
        return list(reader)


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)  # shortest round-trip text: re-reading gives the same float
    if isinstance(v, bool):
        return int(v)
    return v
