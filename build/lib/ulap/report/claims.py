"""Claims ledger audit: recompute the paper's printed numbers from their printed primitives.

A ledger (TOML, floats read as Decimal) has `[[claim]]` entries: id, where, reported (as printed: "64.6%",
"45.3--77.3%", "11.0 and 15.5 pp", "nine", or for bounds ">=0", "~50%"), formula, and optional text, kind,
inputs (name = number, or name = {claim = "ID"}: that claim's printed value), derived (ordered
name = "expression"), require, tolerance (for "~"), expect ("match" | "mismatch" | "discrepancy"),
discrepancy and note. Formulas use a small exact (Fraction) language parsed with `ast`, never eval:
+ - * / **int, numbers, names, tuples, min max sum mean round abs ceil floor.
  printed   in value and interval claims, the claim's OWN printed value(s) are bound as `printed` (single
            value) and `printed_1`, `printed_2`, ... (every value): a claim that checks its own number
            (e.g. "is a whole number of episodes") reads it from `reported`, never from a copy in
            `inputs`, so corrupting the printed value corrupts the check too (reserved names).
  require   an expression (or tuple) over inputs/derived that must be exactly zero, at the printed
            reference values: a side condition of the claim (e.g. "the back-solved count is the only
            one consistent with the printed values"); nonzero gives MISMATCH.
  value     result rounded to the printed decimals (half-up or half-even) equals the printed value: PASS,
            naming the rule, or MISMATCH. With references the formula runs at every corner of their
            rounding intervals and the predicted range must meet the printed interval (joint check).
  interval  formula gives (lo, hi) implied by the text: CONSISTENT if the printed interval meets it.
  bound     every result element satisfies the printed relation: CONSISTENT or MISMATCH.
expect = "mismatch" marks a genuine inconsistency in the paper: KNOWN-MISMATCH, not a failure; if it then
recomputes fine it is UNEXPECTED-PASS (a failure: the ledger is stale).
expect = "discrepancy" marks a printed value that our reconstruction does not reproduce and whose source
we cannot decide (e.g. an architecture layout the paper leaves open): the `discrepancy` field is an
expression (may use `printed`) that must be exactly zero, stating how the printed value departs from the
recomputed one (e.g. by a whole number of 192-D vectors). It is KNOWN-DISCREPANCY (shown, not a failure)
when the check fails and the departure is as recorded, MISMATCH when the departure differs (the printed
value or the ledger changed), UNEXPECTED-PASS when the check passes.

    ulap claims [--ledger FILE] [--out claims.md]     exit 1 on any failure, 2 on a bad ledger
"""
from __future__ import annotations

import ast
import itertools
import math
import operator
import re
import tomllib
from dataclasses import dataclass
from decimal import Decimal
from fractions import Fraction
from pathlib import Path
from typing import Mapping, Sequence

DEFAULT_LEDGER = Path(__file__).resolve().parent / "claims_ledger.toml"
CLAIM_FIELDS = {"id", "where", "text", "reported", "kind", "formula", "inputs", "derived", "require", "tolerance",
                "expect", "discrepancy", "note"}
REQUIRED = ("id", "where", "reported", "formula")
KINDS = ("value", "interval", "bound")
EXPECTS = ("match", "mismatch", "discrepancy")
OK_STATUSES = ("PASS", "CONSISTENT", "KNOWN-MISMATCH", "KNOWN-DISCREPANCY")
PRINTED = "printed"   # reserved: a value/interval claim's own printed value(s), printed_1, printed_2, ...
WORDS = {w: i for i, w in enumerate("zero one two three four five six seven eight nine ten eleven twelve".split())}
RELATIONS = {">=": operator.ge, "<=": operator.le, ">": operator.gt, "<": operator.lt, "==": operator.eq}


class LedgerError(ValueError):
    """A malformed ledger entry or formula (one line: file, claim id, field)."""


@dataclass(frozen=True)
class ClaimResult:
    id: str
    status: str          # PASS, MISMATCH, CONSISTENT, KNOWN-MISMATCH, KNOWN-DISCREPANCY, UNEXPECTED-PASS
    reported: str
    recomputed: str
    rule: str            # half-up, half-even, both, interval, bound
    where: str = ""
    note: str = ""

    @property
    def ok(self) -> bool:
        return self.status in OK_STATUSES

    def line(self) -> str:
        return (f"{self.status:<15} {self.id}: reported {self.reported}, recomputed {self.recomputed} "
                f"[{self.rule}]" + (f" ({self.where})" if self.where else ""))


# ---------------------------------------------------------------- numbers as printed
_NUM = re.compile(r"^([+-]?(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?)\s*([A-Za-z%]*)$")


def _element(text: str) -> tuple[Decimal, str]:
    s = text.strip()
    word = re.match(r"^([a-z]+)\s*([A-Za-z%]*)$", s)
    if word and word.group(1) in WORDS:
        return Decimal(WORDS[word.group(1)]), word.group(2)
    m = _NUM.match(s)
    if not m:
        raise ValueError(f"cannot read a printed number from {text!r}")
    return Decimal(m.group(1).replace(",", "")), m.group(2)


def parse_reported(text: str) -> tuple[list[Decimal], str]:
    """Printed numbers (a single value, a range 'a--b', or a list 'a, b, or c') and the unit."""
    s = text.strip().lstrip("~\u2248").strip()
    parts = re.split(r"\s*(?:--|\u2013|\u2014)\s*", s)
    if len(parts) == 1:
        parts = re.split(r",\s+(?:or\s+|and\s+)?|\s+(?:or|and)\s+", s)
    elems = [_element(p) for p in parts]
    return [v for v, _ in elems], elems[-1][1]


def parse_bound(text: str) -> tuple[str, Decimal]:
    m = re.match(r"^\s*(>=|<=|==|>|<|~|\u2265|\u2264)\s*(.+)$", text)
    if not m:
        raise ValueError(f"expected a relation (>=, >, <=, <, ==, ~) and a number, got {text!r}")
    rel = {"\u2265": ">=", "\u2264": "<="}.get(m.group(1), m.group(1))
    return rel, _element(m.group(2))[0]


def decimals(d: Decimal) -> int:
    return max(0, -d.as_tuple().exponent)


def _meets(lo: Fraction, hi: Fraction, printed: Decimal) -> bool:
    """Does [lo, hi] overlap the printed value's rounding interval (+- half a unit in the last place)?
    Strictly: ranges recomputed from referenced printed values end at those values' rounding
    boundaries, which belong to the neighbouring printed value, so merely touching is no overlap."""
    h = Fraction(1, 2) / Fraction(10) ** decimals(printed)
    return lo < Fraction(printed) + h and hi > Fraction(printed) - h


def half_up(v: Fraction, nd: int) -> Fraction:
    q = Fraction(10) ** nd
    n = math.floor(abs(v) * q + Fraction(1, 2))
    return (n if v >= 0 else -n) / q


def half_even(v: Fraction, nd: int) -> Fraction:
    return Fraction(round(v, nd))


def fmt(v: Fraction, nd: int, least: int = 0) -> str:
    """v with up to nd decimals (half-up): fewer when exact, but at least `least`."""
    for k in range(least, nd + 1):
        if (v * 10 ** k).denominator == 1:
            nd = k
            break
    n = int(half_up(v, nd) * 10 ** nd)
    digits = str(abs(n)).rjust(nd + 1, "0")
    body = digits if nd == 0 else f"{digits[:-nd]}.{digits[-nd:]}"
    return ("-" if n < 0 else "") + body


def to_fraction(x) -> Fraction:
    if isinstance(x, bool) or not isinstance(x, (int, float, Decimal, Fraction)):
        raise TypeError(f"expected a number, got {x!r}")
    return Fraction(repr(x)) if isinstance(x, float) else Fraction(x)


# ---------------------------------------------------------------- safe expressions
# round() is Python's (half-even at exact ties; used for back-solving whole counts)
FUNCS = {"min": min, "max": max, "sum": lambda *xs: sum(xs, Fraction(0)), "mean": lambda *xs: sum(xs, Fraction(0)) / len(xs),
         "round": lambda x, nd=0: Fraction(round(x, int(nd))), "abs": abs,
         "ceil": lambda x: Fraction(math.ceil(x)), "floor": lambda x: Fraction(math.floor(x))}
_OPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv,
        ast.Pow: operator.pow}


def compile_expr(text: str, names: set[str]) -> ast.Expression:
    """Parse and whitelist an expression; raises ValueError naming the offending part."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError("expected a non-empty expression string")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ValueError(f"syntax error in {text!r}: {exc.msg}") from None
    called = {id(n.func) for n in ast.walk(tree) if isinstance(n, ast.Call)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Name):
            if node.id not in names and id(node) not in called:
                raise ValueError(f"unknown primitive '{node.id}' in {text!r}")
        elif isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in FUNCS or node.keywords:
                raise ValueError(f"only {', '.join(sorted(FUNCS))} may be called, in {text!r}")
        elif isinstance(node, ast.BinOp):
            if type(node.op) not in _OPS:
                raise ValueError(f"operator {type(node.op).__name__} not allowed in {text!r}")
            if isinstance(node.op, ast.Pow) and not (isinstance(node.right, ast.Constant)
                                                     and type(node.right.value) is int and abs(node.right.value) <= 12):
                raise ValueError(f"'**' needs a small integer constant exponent, in {text!r}")
        elif isinstance(node, ast.UnaryOp):
            if not isinstance(node.op, (ast.USub, ast.UAdd)):
                raise ValueError(f"operator {type(node.op).__name__} not allowed in {text!r}")
        elif isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise ValueError(f"constant {node.value!r} not allowed in {text!r}")
        elif not isinstance(node, (ast.Expression, ast.Tuple, ast.List, ast.Load, ast.operator, ast.unaryop)):
            raise ValueError(f"{type(node).__name__} not allowed in {text!r}")
    return tree


def eval_expr(node: ast.AST, env: Mapping[str, object]):
    """Evaluate a compiled expression exactly; scalars are Fractions, tuples stay tuples."""
    if isinstance(node, ast.Expression):
        return eval_expr(node.body, env)
    if isinstance(node, ast.Constant):
        return to_fraction(node.value)
    if isinstance(node, ast.Name):
        return env[node.id]
    if isinstance(node, (ast.Tuple, ast.List)):
        return tuple(eval_expr(e, env) for e in node.elts)
    if isinstance(node, ast.UnaryOp):
        v = _scalar(eval_expr(node.operand, env))
        return -v if isinstance(node.op, ast.USub) else v
    if isinstance(node, ast.BinOp):
        a, b = _scalar(eval_expr(node.left, env)), _scalar(eval_expr(node.right, env))
        if isinstance(node.op, ast.Div) and b == 0:
            raise ValueError("division by zero")
        return _OPS[type(node.op)](a, b)
    if isinstance(node, ast.Call):
        args = [eval_expr(a, env) for a in node.args]
        if len(args) == 1 and isinstance(args[0], tuple) and node.func.id in ("min", "max", "sum", "mean"):
            args = list(args[0])
        if not args or any(isinstance(a, tuple) for a in args):
            raise ValueError(f"{node.func.id}() needs numbers")
        return to_fraction(FUNCS[node.func.id](*args))
    raise ValueError(f"{type(node).__name__} not allowed")


def _scalar(v):
    if isinstance(v, tuple):
        raise ValueError("a tuple where a number is needed")
    return v


# ---------------------------------------------------------------- ledger
def load_ledger(path: str | Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f, parse_float=Decimal)
    except FileNotFoundError:
        raise LedgerError(f"{path}: ledger not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise LedgerError(f"{path}: malformed TOML: {exc}") from None


def _claims(ledger: Mapping, source: str) -> list[dict]:
    claims = ledger.get("claim")
    if not isinstance(claims, list) or not claims:
        raise LedgerError(f"{source}: expected a non-empty [[claim]] array")
    seen, out = set(), []
    for i, c in enumerate(claims):
        cid = c.get("id", f"#{i + 1}") if isinstance(c, dict) else f"#{i + 1}"
        if not isinstance(c, dict):
            raise LedgerError(f"{source}: claim {cid}: expected a table")
        for f in REQUIRED:
            if not isinstance(c.get(f), str) or not c[f].strip():
                raise LedgerError(f"{source}: claim '{cid}' field '{f}': missing or not a non-empty string")
        extra = set(c) - CLAIM_FIELDS
        if extra:
            raise LedgerError(f"{source}: claim '{cid}' field '{sorted(extra)[0]}': unknown field")
        if not re.fullmatch(r"[a-z0-9_]+", cid) or cid in seen:
            raise LedgerError(f"{source}: claim '{cid}' field 'id': must be unique lowercase [a-z0-9_]+")
        seen.add(cid)
        if c.get("kind", "value") not in KINDS:
            raise LedgerError(f"{source}: claim '{cid}' field 'kind': expected one of {', '.join(KINDS)}")
        if c.get("expect", "match") not in EXPECTS:
            raise LedgerError(f"{source}: claim '{cid}' field 'expect': expected one of {', '.join(EXPECTS)}")
        if (c.get("expect") == "discrepancy") != ("discrepancy" in c):
            raise LedgerError(f"{source}: claim '{cid}' field 'discrepancy': required with (and only with) "
                              f"expect = \"discrepancy\"")
        for f in ("require", "discrepancy"):
            if f in c and (not isinstance(c[f], str) or not c[f].strip()):
                raise LedgerError(f"{source}: claim '{cid}' field '{f}': expected an expression string")
        out.append(c)
    return out


def _printed(claims: list[dict], source: str) -> dict[str, list[Decimal]]:
    out = {}
    for c in claims:
        if c.get("kind", "value") == "bound":
            continue
        try:
            out[c["id"]] = parse_reported(c["reported"])[0]
        except ValueError as exc:
            raise LedgerError(f"{source}: claim '{c['id']}' field 'reported': {exc}") from None
    return out


def _bindings(c: dict, printed: dict, err) -> tuple[dict, dict]:
    """(exact inputs, referenced inputs as (lo, printed, hi)) for one claim."""
    fixed, refs = {}, {}
    inputs = c.get("inputs", {})
    if not isinstance(inputs, dict):
        err("inputs", "expected a table")
    for name, v in inputs.items():
        if not re.fullmatch(r"[A-Za-z_]\w*", name) or name in FUNCS:
            err("inputs", f"bad input name '{name}'")
        if re.fullmatch(PRINTED + r"(_\d+)?", name):
            err("inputs", f"'{name}' is reserved for the claim's own printed value")
        if isinstance(v, dict):
            ref = v.get("claim")
            if set(v) != {"claim"} or ref not in printed or ref == c["id"] or len(printed[ref]) != 1:
                err("inputs", f"'{name}' must be {{claim = ID}} naming another single-valued value/interval claim")
            if len(refs) == 8:
                err("inputs", "at most 8 {claim = ID} references per claim")
            p = printed[ref][0]
            h = Fraction(1, 2) / Fraction(10) ** decimals(p)
            refs[name] = (Fraction(p) - h, Fraction(p), Fraction(p) + h)
        else:
            try:
                fixed[name] = to_fraction(v)
            except (TypeError, ValueError, OverflowError):
                err("inputs", f"'{name}' = {v!r}: expected a number or {{claim = ID}}")
    if c.get("kind", "value") != "bound" and c["id"] in printed:
        own = printed[c["id"]]
        if len(own) == 1:
            fixed[PRINTED] = Fraction(own[0])
        fixed.update({f"{PRINTED}_{k}": Fraction(v) for k, v in enumerate(own, 1)})
    return fixed, refs


def _evaluate(c: dict, fixed: dict, refs: dict, err) -> tuple[list[tuple], dict]:
    """Formula values (as tuples) at the printed reference values first, then at every corner; and the
    `require` / `discrepancy` expressions' values (tuples) at the printed reference values."""
    names = set(fixed) | set(refs)
    derived = c.get("derived", {})
    if not isinstance(derived, dict):
        err("derived", "expected a table of name = \"expression\"")
    steps = []
    for name, text in derived.items():
        if not re.fullmatch(r"[A-Za-z_]\w*", name) or name in FUNCS or name in names:
            err(f"derived.{name}", "bad or repeated name")
        try:
            steps.append((name, compile_expr(text, names)))
        except ValueError as exc:
            err(f"derived.{name}", str(exc))
        names.add(name)
    try:
        formula = compile_expr(c["formula"], names)
    except ValueError as exc:
        err("formula", str(exc))
    extras = {}
    for f in ("require", "discrepancy"):
        if f in c:
            try:
                extras[f] = compile_expr(c[f], names)
            except ValueError as exc:
                err(f, str(exc))
    combos = [tuple(r[1] for r in refs.values())]
    combos += list(itertools.product(*[(r[0], r[2]) for r in refs.values()])) if refs else []
    results, side = [], {}
    for i, combo in enumerate(combos):
        env = dict(fixed, **dict(zip(refs, combo)))
        field = "formula"
        try:
            for name, tree in steps:
                field = f"derived.{name}"
                env[name] = eval_expr(tree, env)
            field = "formula"
            v = eval_expr(formula, env)
            if i == 0:
                for field, tree in extras.items():
                    x = eval_expr(tree, env)
                    side[field] = x if isinstance(x, tuple) else (x,)
        except (ValueError, ArithmeticError, TypeError) as exc:
            err(field, str(exc))
        v = v if isinstance(v, tuple) else (v,)
        if not v or any(isinstance(x, tuple) for x in v):
            err("formula", "must give a number or a flat tuple of numbers")
        results.append(v)
    for field, x in side.items():
        if not x or any(isinstance(e, tuple) for e in x):
            err(field, "must give a number or a flat tuple of numbers")
    return results, side


def _check_value(results, values, has_refs, err) -> tuple[bool, str, str]:
    if len(values) == 1 and len(results[0]) > 1:  # one printed value stated for several cases ("on both tasks")
        values = values * len(results[0])
    if any(len(r) != len(values) for r in results):
        err("formula", f"gives {len(results[0])} value(s), the printed value has {len(values)}")
    shown, rules, ok = [], set(), True
    for k, p in enumerate(values):
        nd, rp = decimals(p), Fraction(p)
        if has_refs:
            lo, hi = min(r[k] for r in results), max(r[k] for r in results)
            ok &= _meets(lo, hi, p)
            shown.append(f"[{fmt(lo, nd + 2, nd)}, {fmt(hi, nd + 2, nd)}]")
            rules.add("interval")
            continue
        v = results[0][k]
        up, even = half_up(v, nd) == rp, half_even(v, nd) == rp
        ok &= up or even
        rules.add("both" if up and even else "half-up" if up else "half-even" if even else "none")
        shown.append(fmt(v, nd + 3, nd) + ("" if (v * 10 ** (nd + 3)).denominator == 1 else "..."))
    rule = "both" if rules == {"both"} else "/".join(sorted(rules - {"both"})) or "both"
    return ok, ", ".join(shown), rule


def _audit_one(c: dict, printed: dict, source: str) -> ClaimResult:
    cid, kind = c["id"], c.get("kind", "value")

    def err(field, what):
        raise LedgerError(f"{source}: claim '{cid}' field '{field}': {what}")

    fixed, refs = _bindings(c, printed, err)
    results, side = _evaluate(c, fixed, refs, err)
    if kind == "value":
        ok, shown, rule = _check_value(results, printed[cid], bool(refs), err)
    elif kind == "interval":
        if len(printed[cid]) != 1 or any(len(r) != 2 for r in results):
            err("formula", "an interval claim needs one printed value and a formula giving (lo, hi)")
        p, nd = printed[cid][0], decimals(printed[cid][0])
        lo, hi = min(min(r) for r in results), max(max(r) for r in results)
        ok, shown, rule = _meets(lo, hi, p), f"[{fmt(lo, nd + 2, nd)}, {fmt(hi, nd + 2, nd)}]", "interval"
    else:
        if refs:
            err("inputs", "bound claims take numbers only, not {claim = ID}")
        try:
            rel, bound = parse_bound(c["reported"])
        except ValueError as exc:
            err("reported", str(exc))
        b = Fraction(bound)
        if rel == "~":
            tol = c.get("tolerance")
            if isinstance(tol, bool) or not isinstance(tol, (int, float, Decimal)) or tol <= 0 or b == 0:
                err("tolerance", "a '~' bound needs a positive relative tolerance and a non-zero number")
            ok = all(abs(v / b - 1) <= to_fraction(tol) for v in results[0])
        else:
            ok = all(RELATIONS[rel](v, b) for v in results[0])
        shown, rule = ", ".join(fmt(v, decimals(bound) + 3) for v in results[0]), "bound"
    if "require" in side and any(x != 0 for x in side["require"]):
        ok = False
        shown += "; require not zero: " + ", ".join(fmt(x, 3) for x in side["require"])
    expect = c.get("expect", "match")
    if expect == "mismatch":
        status = "UNEXPECTED-PASS" if ok else "KNOWN-MISMATCH"
    elif expect == "discrepancy":
        as_recorded = all(x == 0 for x in side["discrepancy"])
        status = "UNEXPECTED-PASS" if ok else "KNOWN-DISCREPANCY" if as_recorded else "MISMATCH"
        if not ok and not as_recorded:
            shown += "; departure not as recorded: " + ", ".join(fmt(x, 3) for x in side["discrepancy"])
    else:
        status = ("CONSISTENT" if kind != "value" else "PASS") if ok else "MISMATCH"
    return ClaimResult(cid, status, c["reported"], shown, rule, c["where"], str(c.get("note", "")))


def audit(ledger: Mapping, source: str = "<ledger>") -> list[ClaimResult]:
    """Recompute every claim of a parsed ledger; raises LedgerError on a malformed entry."""
    claims = _claims(ledger, source)
    printed = _printed(claims, source)
    return [_audit_one(c, printed, source) for c in claims]


def check_derived(name: str, reported_str: str, value, where: str = "") -> ClaimResult:
    """Check one derived number (or tuple) against its printed string, e.g. a report table cell."""
    values, _ = parse_reported(reported_str)
    vals = tuple(value) if isinstance(value, (tuple, list)) else (value,)
    result = (tuple(Fraction(v) if isinstance(v, float) else to_fraction(v) for v in vals),)

    def err(field, what):
        raise ValueError(f"check_derived '{name}': {what}")

    ok, shown, rule = _check_value(result, values, False, err)
    return ClaimResult(name, "PASS" if ok else "MISMATCH", reported_str, shown, rule, where)


def summary(results: Sequence[ClaimResult]) -> str:
    """'108 claims: 87 PASS, 21 CONSISTENT'."""
    counts = {s: sum(r.status == s for r in results) for s in dict.fromkeys(r.status for r in results)}
    return f"{len(results)} claims: " + ", ".join(f"{n} {s}" for s, n in counts.items())


def write_markdown(results: Sequence[ClaimResult], path: str | Path) -> None:
    """One table row per claim (status, printed and recomputed values, matched rounding rule, source)."""
    def cell(s: str) -> str:
        return str(s).replace("|", "\\|").replace("\n", " ")

    lines = ["# Claims audit", "", summary(results) + ". Rounding: the rule under which the recomputed value "
             "rounds to the printed one (decimal half-up, half-even, both; interval = joint/bounded check).", "",
             "| Status | Claim | Reported | Recomputed | Rounding | Where |", "|---|---|---|---|---|---|"]
    lines += [f"| {r.status} | {cell(r.id)} | {cell(r.reported)} | {cell(r.recomputed)} | {r.rule} | {cell(r.where)} |"
              for r in results]
    known = [r for r in results if r.status in ("KNOWN-DISCREPANCY", "KNOWN-MISMATCH")]
    if known:   # shown first, not buried in the table: printed numbers this audit does not reproduce
        lines[4:4] = ["Known discrepancies (printed values not reproduced; not failures):", ""] + \
            [f"- **{r.id}** ({r.status}): reported {cell(r.reported)}, recomputed {cell(r.recomputed)}. "
             f"{cell(r.note)}" for r in known] + [""]
    notes = [r for r in results if r.note]
    if notes:
        lines += ["", "## Notes", ""] + [f"- **{r.id}** ({r.status}): {cell(r.note)}" for r in notes]
    Path(path).write_text("\n".join(lines) + "\n")
