"""Claims ledger audit: the paper's ledger passes as printed, any corrupted printed value is caught,
bad ledgers give one-line errors, and rounding/joint-check semantics are exact."""
from __future__ import annotations

import re
from decimal import Decimal
from fractions import Fraction

import pytest

from ulap.cli.claims import cli_main
from ulap.report import claims
from ulap.report.claims import (
    DEFAULT_LEDGER,
    LedgerError,
    audit,
    check_derived,
    load_ledger,
    parse_reported,
)

LEDGER_TEXT = DEFAULT_LEDGER.read_text()
LEDGER = load_ledger(DEFAULT_LEDGER)
CLAIMS = {c["id"]: c for c in LEDGER["claim"]}
WORD_OF = {v: k for k, v in claims.WORDS.items()}
FLIP = {">=": "<", ">": "<=", "<=": ">", "<": ">=", "==": "<"}


def test_full_ledger_passes_as_printed(tmp_path, capsys):
    out = tmp_path / "claims.md"
    assert cli_main(["--ledger", str(DEFAULT_LEDGER), "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(CLAIMS) >= 40
    assert all(re.match(r"^(PASS|CONSISTENT|KNOWN-DISCREPANCY) ", line) for line in lines), \
        [l for l in lines if "MISMATCH" in l or "UNEXPECTED" in l]
    md = out.read_text()
    assert all(f"| {cid} |" in md for cid in CLAIMS)
    # the known discrepancy is shown (before the table), not hidden
    known = [l for l in lines if l.startswith("KNOWN-DISCREPANCY")]
    assert len(known) == 1 and "params_cosmos_from_layout" in known[0]
    assert md.index("params_cosmos_from_layout") < md.index("| Status |")


def test_ledger_covers_the_paper():
    kinds = {c.get("kind", "value") for c in CLAIMS.values()}
    assert kinds == {"value", "interval", "bound"}
    assert all(re.search(r"l\.\d+", c["where"]) for c in CLAIMS.values()), "every claim cites a line"
    joint = [c for c in CLAIMS.values() if any(isinstance(v, dict) for v in c.get("inputs", {}).values())]
    assert {"real_pp_energy_reduction", "real_gs_energy_reduction", "robocasa_ensemble_retention"} <= \
        {c["id"] for c in joint}
    assert "groot_suite_gains_mean" in CLAIMS and "params_trunk" in CLAIMS


def _corrupt(reported: str, kind: str) -> str:
    """A wrong printed value for one claim: flip a bound's relation, or move the first printed number."""
    if kind == "bound":
        rel, num = claims.parse_bound(reported)
        return f"~{num * 10 + 1}" if rel == "~" else f"{FLIP[rel]}{num}"
    m = re.search(r"(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?|[a-z]+", reported.lstrip("~"))
    tok = m.group(0)
    if tok in claims.WORDS:
        new = WORD_OF[claims.WORDS[tok] + 2]
    else:
        d = Decimal(tok.replace(",", ""))
        step = Decimal(1).scaleb(-claims.decimals(d))
        new = str((d * Decimal("1.5") + step).quantize(step))
    start = reported.index(tok)
    return reported[:start] + new + reported[start + len(tok):]


def _with_reported(text: str, cid: str, new: str) -> str:
    pat = re.compile(r'(id = "' + re.escape(cid) + r'"\n(?:(?!\[\[claim\]\]).*\n)*?reported = )"[^"\n]*"')
    out, n = pat.subn(lambda m: m.group(1) + '"' + new + '"', text, count=1)
    assert n == 1, cid
    return out


@pytest.mark.parametrize("cid", sorted(CLAIMS))
def test_corrupting_one_reported_value_is_caught(cid, tmp_path, capsys):
    c = CLAIMS[cid]
    bad = _corrupt(c["reported"], c.get("kind", "value"))
    assert bad != c["reported"]
    copy = tmp_path / "ledger.toml"
    copy.write_text(_with_reported(LEDGER_TEXT, cid, bad))
    assert cli_main(["--ledger", str(copy)]) == 1
    out = capsys.readouterr()
    assert re.search(rf"^MISMATCH +{cid}: reported {re.escape(bad)}", out.out, re.M), out.out
    assert cid in out.err


def _ledger(**claim) -> dict:
    base = {"id": "c1", "where": "§0 l.1", "reported": "50.0%", "formula": "100 * a / b", "inputs": {"a": 1, "b": 2}}
    base.update(claim)
    return {"claim": [{k: v for k, v in base.items() if v is not None}]}


@pytest.mark.parametrize("claim, field, what", [
    ({"formula": "100 * a / zzz"}, "formula", "unknown primitive 'zzz'"),
    ({"reported": None}, "reported", "missing"),
    ({"where": ""}, "where", "missing"),
    ({"fromula": "a"}, "fromula", "unknown field"),
    ({"kind": "vibes"}, "kind", "expected one of"),
    ({"formula": "__import__('os').system('true')"}, "formula", "may be called"),
    ({"formula": "a.real"}, "formula", "Attribute not allowed"),
    ({"formula": "(lambda: 1)()"}, "formula", "may be called"),
    ({"formula": "a < b"}, "formula", "Compare not allowed"),
    ({"formula": "a ** b"}, "formula", "integer constant exponent"),
    ({"formula": "a / (b - 2)"}, "formula", "division by zero"),
    ({"reported": "50.0 and 60.0%"}, "formula", "gives 1 value(s)"),
    ({"inputs": {"a": "1", "b": 2}}, "inputs", "expected a number"),
    ({"inputs": {"a": {"claim": "nope"}, "b": 2}}, "inputs", "naming another"),
    ({"reported": "fifty"}, "reported", "cannot read"),
    ({"kind": "bound", "reported": "about 3"}, "reported", "relation"),
    ({"kind": "bound", "reported": "~3"}, "tolerance", "tolerance"),
    ({"derived": {"x": "a +"}, "formula": "x"}, "derived.x", "syntax error"),
    ({"derived": {"a": "b"}, "formula": "a"}, "derived.a", "repeated name"),
    ({"formula": "min"}, "formula", "unknown primitive 'min'"),
    ({"formula": "((a, b), a)"}, "formula", "flat tuple"),
    ({"inputs": {"a": {"claim": "c1"}, "b": 2}}, "inputs", "naming another"),
    ({"inputs": {"a": float("nan"), "b": 2}}, "inputs", "expected a number"),
    ({"inputs": {"printed": 1, "b": 2}}, "inputs", "reserved for the claim's own printed value"),
    ({"expect": "discrepancy"}, "discrepancy", "required with (and only with)"),
    ({"discrepancy": "a - 1"}, "discrepancy", "required with (and only with)"),
    ({"require": "zzz"}, "require", "unknown primitive 'zzz'"),
    ({"expect": "maybe"}, "expect", "expected one of"),
])
def test_bad_entries_name_claim_and_field(claim, field, what):
    with pytest.raises(LedgerError) as exc:
        audit(_ledger(**claim), "L.toml")
    msg = str(exc.value)
    assert msg.startswith("L.toml: claim 'c1' field ") and f"'{field}'" in msg and what in msg, msg
    assert "\n" not in msg


def test_duplicate_ids_and_empty_ledger():
    led = _ledger()
    led["claim"].append(dict(led["claim"][0]))
    with pytest.raises(LedgerError, match="field 'id'"):
        audit(led, "L.toml")
    with pytest.raises(LedgerError, match="non-empty"):
        audit({}, "L.toml")


def test_cli_bad_files_exit_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[claim]]\nid = "x\n')
    assert cli_main(["--ledger", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "malformed TOML" in err and str(bad) in err and "\n" not in err
    assert cli_main(["--ledger", str(tmp_path / "missing.toml")]) == 2
    unknown = tmp_path / "unknown.toml"
    unknown.write_text(_with_formula(LEDGER_TEXT, "real_pp_call_reduction", "100 * (1 - u_calls / g_callz)"))
    assert cli_main(["--ledger", str(unknown)]) == 2
    err = capsys.readouterr().err.strip()
    assert "claim 'real_pp_call_reduction' field 'formula'" in err and "unknown primitive 'g_callz'" in err
    assert cli_main(["--bogus"]) == 2


def _with_formula(text: str, cid: str, formula: str) -> str:
    pat = re.compile(r'(id = "' + re.escape(cid) + r'"\n(?:(?!\[\[claim\]\]).*\n)*?formula = )"[^"\n]*"')
    return pat.sub(lambda m: m.group(1) + '"' + formula + '"', text, count=1)


def test_rounding_rules_are_exact_and_named():
    v = Fraction(465 * 100, 800)  # 58.125 exactly (App. E)
    assert check_derived("x", "58.13%", v).rule == "half-up"
    assert check_derived("x", "58.12%", v).rule == "half-even"
    r = check_derived("x", "58.14%", v)
    assert r.status == "MISMATCH" and "58.125" in r.line() and "58.14%" in r.line()
    assert check_derived("x", "64.88%", Fraction(519 * 100, 800)).rule == "both"
    assert check_derived("x", "0.12", 0.125).rule == "half-even"   # 0.125 is exact in binary
    assert check_derived("x", "17.27", 1088 / 63).ok
    assert check_derived("x", "70.3--71.9%", (70.303, 71.882)).ok
    assert not check_derived("x", "70.3--71.9%", (70.303, 71.95)).ok
    assert check_derived("x", "-0.22", Fraction(-22, 100)).ok


def test_parse_reported_forms():
    assert parse_reported("1,862,151") == ([Decimal(1862151)], "")
    assert parse_reported("11.0 and 15.5 pp") == ([Decimal("11.0"), Decimal("15.5")], "pp")
    assert parse_reported("2, 98, or 392")[0] == [2, 98, 392]
    assert parse_reported("45.3--77.3%") == ([Decimal("45.3"), Decimal("77.3")], "%")
    assert parse_reported("~7.4M") == ([Decimal("7.4")], "M")
    assert parse_reported("nine")[0] == [9]
    assert parse_reported("+11.0 pp")[0] == [Decimal("11.0")]
    with pytest.raises(ValueError):
        parse_reported("1,86,151")


def test_expected_mismatch_is_known_and_stale_expectation_fails(tmp_path):
    led = _ledger(reported="60.0%", expect="mismatch", note="paper typo")
    [r] = audit(led)
    assert r.status == "KNOWN-MISMATCH" and r.ok
    [r] = audit(_ledger(expect="mismatch"))
    assert r.status == "UNEXPECTED-PASS" and not r.ok


def test_joint_check_follows_the_referenced_printed_value():
    """The RoboCasa baseline is back-solved from 97.47 %; a different printed retention breaks 98.5 %."""
    led = load_ledger(DEFAULT_LEDGER)
    for c in led["claim"]:
        if c["id"] == "robocasa_single_retention_app":
            c["reported"] = "96.00%"
    by_id = {r.id: r for r in audit(led)}
    assert by_id["robocasa_single_retention_app"].status == "PASS"     # 769/801 = 96.005 %: attainable alone
    assert by_id["robocasa_ensemble_retention"].status == "MISMATCH"
    assert by_id["robocasa_rho06_retention"].status == "MISMATCH"


def test_energy_prediction_from_time_reduction_is_tight():
    """Back-solving local calls from 64.6 % predicts 70.06 % energy reduction: 70.1 passes, 70.0 does not."""
    led = load_ledger(DEFAULT_LEDGER)
    for c in led["claim"]:
        if c["id"] == "real_pp_energy_reduction":
            c["reported"] = "70.0%"
    by_id = {r.id: r for r in audit(led)}
    assert by_id["real_pp_energy_reduction"].status == "MISMATCH"


# ---------------------------------------------------------------- no claim that cannot fail
def _unit_steps(reported: str):
    """(token start, token, +1-unit replacement) for every printed number of `reported`."""
    out = []
    for m in re.finditer(r"(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?|[a-z]+", reported):
        tok = m.group(0)
        if tok in claims.WORDS:
            out.append((m.start(), tok, WORD_OF[claims.WORDS[tok] + 1]))
        elif tok[0].isdigit():
            d = Decimal(tok.replace(",", ""))
            step = Decimal(1).scaleb(-claims.decimals(d))
            new = d + step
            text = f"{new:,}" if "," in tok else str(new)
            out.append((m.start(), tok, text))
    return out


def _status_with(cid: str, reported: str) -> str:
    led = load_ledger(DEFAULT_LEDGER)
    for c in led["claim"]:
        if c["id"] == cid:
            c["reported"] = reported
    return {r.id: r for r in audit(led)}[cid].status


INTERVAL_WIDE = {"real_pp_time_reduction", "real_gs_time_reduction"}  # local calls per success not printed


@pytest.mark.parametrize("cid", sorted(CLAIMS))
def test_every_claim_fails_when_a_printed_value_moves_one_unit(cid):
    """A claim that cannot fail is impossible: moving ANY printed number of a value claim by one unit in its
    last printed digit makes that claim fail (its own value is read through `printed`, so count checks
    move with it); a bound claim fails when its relation is negated. Interval claims whose inputs only
    bound the value (INTERVAL_WIDE) must fail once the printed value leaves the interval, a few units on."""
    c = CLAIMS[cid]
    kind = c.get("kind", "value")
    if kind == "bound":
        assert _status_with(cid, _corrupt(c["reported"], kind)) == "MISMATCH"
        return
    steps = _unit_steps(c["reported"])
    assert steps, cid
    for start, tok, new in steps:
        moved = c["reported"][:start] + new + c["reported"][start + len(tok):]
        if cid in INTERVAL_WIDE:
            for _ in range(20):
                if _status_with(cid, moved) == "MISMATCH":
                    break
                start, tok, new = _unit_steps(moved)[0]
                moved = moved[:start] + new + moved[start + len(tok):]
            assert _status_with(cid, moved) == "MISMATCH", (cid, moved)
        else:
            assert _status_with(cid, moved) == "MISMATCH", (cid, moved)
    assert (kind == "interval" and c.get("expect") != "discrepancy") == (cid in INTERVAL_WIDE)


def test_no_identity_or_duplicate_claims():
    """A claim whose formula returns one of its inputs unchanged, equal to its printed value, checks nothing;
    two claims with the same formula and inputs check the same thing twice."""
    seen = {}
    for cid, c in CLAIMS.items():
        key = (c["formula"], repr(sorted(c.get("inputs", {}).items())), repr(sorted(c.get("derived", {}).items())))
        assert key not in seen, (cid, seen.get(key))
        seen[key] = cid
        name = c["formula"].strip()
        value = c.get("inputs", {}).get(name)
        if c.get("kind", "value") == "value" and isinstance(value, Decimal):
            assert parse_reported(c["reported"])[0] != [value], f"{cid}: formula copies input {name}"


def test_cosmos_count_is_a_known_discrepancy():
    """App. B l.1315 prints 2,118,791; the layout that reproduces the LIBERO-Safety and VLA-JEPA counts exactly
    gives 2,119,175 (one visual type embedding) to 2,119,367 (one per view). The printed count is 384 = 2 x 192
    below: shown as KNOWN-DISCREPANCY, and any other printed count is a MISMATCH."""
    by_id = {r.id: r for r in audit(LEDGER)}
    r = by_id["params_cosmos_from_layout"]
    assert r.status == "KNOWN-DISCREPANCY" and r.ok and r.recomputed == "[2119175, 2119367]"
    assert _status_with("params_cosmos_from_layout", "2,119,175") == "UNEXPECTED-PASS"
    assert _status_with("params_cosmos_from_layout", "2,118,790") == "MISMATCH"


def test_jepa_joint_check_gives_a_unique_baseline():
    """96.5 % and 97.5 % retention of 95.35 % and 96.30 % (2,000 episodes): only 1,976 VLA-only successes
    (98.80 %) reproduce both; the ledger's `require` proves the uniqueness."""
    c = CLAIMS["jepa_retention_joint"]
    assert c["inputs"]["base"] == 1976 and "require" in c
    n, single, ensemble = 2000, Fraction(9535, 100), Fraction(9630, 100)
    ok = [b for b in range(1, n + 1)
          if claims.half_up(100 * single / (Fraction(b) / 20), 1) == Fraction(965, 10)
          and claims.half_up(100 * ensemble / (Fraction(b) / 20), 1) == Fraction(975, 10)]
    assert ok == [1976]
    led = load_ledger(DEFAULT_LEDGER)
    for cl in led["claim"]:
        if cl["id"] == "jepa_retention_joint":
            cl["inputs"]["base"] = 1975
    assert {r.id: r for r in audit(led)}["jepa_retention_joint"].status == "MISMATCH"


def test_discrepancy_and_require_semantics():
    d = dict(kind="interval", reported="10", formula="(lo, lo + 2)", inputs={"lo": 12},
             expect="discrepancy", discrepancy="lo - printed - 2")
    [r] = audit(_ledger(**d))
    assert r.status == "KNOWN-DISCREPANCY" and r.ok
    [r] = audit(_ledger(**dict(d, reported="9")))
    assert r.status == "MISMATCH" and not r.ok and "departure not as recorded" in r.recomputed
    [r] = audit(_ledger(**dict(d, reported="13")))
    assert r.status == "UNEXPECTED-PASS" and not r.ok
    [r] = audit(_ledger(require="a - 1"))
    assert r.status == "PASS"
    [r] = audit(_ledger(require="(a - 1, b - 3)"))
    assert r.status == "MISMATCH" and "require not zero" in r.recomputed
    [r] = audit(_ledger(reported="50%", formula="100 * round(printed / 100 * b) / b", inputs={"b": 2}))
    assert r.status == "PASS"
    [r] = audit(_ledger(reported="60%", formula="100 * round(printed / 100 * b) / b", inputs={"b": 2}))
    assert r.status == "MISMATCH"   # 60 % of two episodes is not a whole number


# inputs that equal the claim's own printed value because they are ANOTHER printed occurrence of it
CROSS_OCCURRENCE = {("abs_sim_call_reduction_range", "jepa"), ("abs_sim_call_reduction_range", "calvin"),
                    ("abs_sim_retention_range", "groot"), ("abs_sim_retention_range", "robocasa"),
                    ("token_grid_visual", "views")}


def test_claims_read_their_own_printed_value_through_printed():
    """A count check that copies its own printed value into `inputs` passes whatever the paper prints once
    the copy is corrected along (e.g. 0.99 pp = round(178.2)/18,000 for any two-decimal value); such
    claims read `printed`, so the one-unit test above moves the check with the value."""
    for cid, c in CLAIMS.items():
        if c.get("kind", "value") == "bound":
            continue
        own = parse_reported(c["reported"])[0]
        for name, v in c.get("inputs", {}).items():
            if isinstance(v, (Decimal, int)) and Decimal(v) in own:
                assert (cid, name) in CROSS_OCCURRENCE, f"{cid}: input {name} = {v} copies its printed value"
