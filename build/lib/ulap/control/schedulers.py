"""Chunk-boundary schedulers: which decisions call the remote VLA ('V') and which the local ULAP ('L').

Fixed accumulator scheduler: paper §3 "Scheduling and closed-loop execution".
Credit-based risk-aware scheduler: paper App. D "Credit-based scheduling".
All arithmetic is exact (Fraction / integers), so rho = 0.1 steps never drift.
"""
from __future__ import annotations

import math
from fractions import Fraction
from typing import Sequence

VLA = "V"
LOCAL = "L"
KINDS = ("fixed", "credit", "vla_only")
DEFAULT_THRESHOLD = 0.8  # App. D: r_t >= 0.80 flags the highest 20 % of calibration distances
DEFAULT_GAMMA = 1.2  # App. D: gap factor gamma = 1.20


class ScheduleMismatch(ValueError):
    """A recorded decision string is not what the scheduler produces."""


def parse_fraction(text) -> Fraction:
    """Requested local fraction rho from "0.2", "2/3", a float, an int or a Fraction; must lie in (0, 1]."""
    try:
        if isinstance(text, Fraction):
            value = text
        elif isinstance(text, float):
            value = Fraction(repr(text))  # shortest decimal, so 0.1 means 1/10, not the binary double
        else:
            value = Fraction(str(text).strip())
    except (ValueError, ZeroDivisionError):
        raise ValueError(f"rho: expected a decimal or a fraction p/q in (0, 1], got {text!r}") from None
    if not 0 < value <= 1:
        raise ValueError(f"rho: expected a value in (0, 1], got {text!r}")
    return value


def format_fraction(value: Fraction) -> str:
    """Decimal text when the fraction terminates (1/2 -> "0.5", 1 -> "1.0"), else "p/q" (2/3)."""
    value = Fraction(value)
    den = value.denominator
    while den % 2 == 0:
        den //= 2
    while den % 5 == 0:
        den //= 5
    if den != 1:
        return f"{value.numerator}/{value.denominator}"
    digits = 1
    while (value * 10**digits).denominator != 1:
        digits += 1
    return f"{float(value):.{digits}f}"


class FixedScheduler:
    """§3: first decision is VLA; accumulator starts at rho, adds rho at each later boundary;
    at or above one -> local and subtract one, else VLA."""

    def __init__(self, rho):
        self.rho = parse_fraction(rho)
        self.acc: Fraction | None = None  # None until the initial VLA decision
        self.decisions = 0

    def next(self, risk=None) -> str:
        """Next decision ('V' or 'L'); `risk` is accepted for interface symmetry and ignored."""
        self.decisions += 1
        if self.acc is None:
            self.acc = self.rho  # starts at rho to account for the initial VLA chunk
            return VLA
        self.acc += self.rho
        if self.acc >= 1:
            self.acc -= 1
            return LOCAL
        return VLA


def _check_risk(risk, where: str) -> float:
    try:
        value = float(risk)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected a risk score in [0, 1], got {risk!r}") from None
    if not 0.0 <= value <= 1.0:  # also rejects NaN
        raise ValueError(f"{where}: expected a risk score in [0, 1], got {risk!r}")
    return value


class CreditScheduler:
    """App. D credit scheduler. rho = p/q, a = q - p, B_0 = a - 1, A_t = B_{t-1} + a;
    VLA when A_t >= q or E_t, E_t = (r_t >= threshold) and (A_t > 0) and (A_t - q >= q - G a),
    G = ceil(gamma / (1 - rho)); B_t = A_t - q V_t. The initial decision is VLA and outside the budget.
    At rho = 1 (a = 0) A_t stays at -1, so E_t never holds and G is not needed: all later decisions are local.
    A risk of None at a post-initial decision means "no score": no borrowing."""

    def __init__(self, rho, threshold: float = DEFAULT_THRESHOLD, gamma: float = DEFAULT_GAMMA):
        self.rho = parse_fraction(rho)
        if not (isinstance(threshold, (int, float, Fraction)) and not math.isnan(threshold)):
            raise ValueError(f"threshold: expected a number, got {threshold!r}")
        self.threshold = float(threshold)
        if not (isinstance(gamma, (int, float, Fraction)) and math.isfinite(gamma) and gamma > 0):
            raise ValueError(f"gamma: expected a positive number, got {gamma!r}")
        # exact decimal value, so G = ceil(1.2 / 0.1) is 12 (the float quotient 12.000000000000002 would give 13)
        gamma_q = gamma if isinstance(gamma, Fraction) else Fraction(repr(float(gamma)))
        self.gamma = float(gamma)
        self.p, self.q = self.rho.numerator, self.rho.denominator
        self.a = self.q - self.p
        # G = ceil(gamma / (1 - rho)), exact; irrelevant at rho = 1 (see class docstring)
        self.gap = math.ceil(gamma_q / (1 - self.rho)) if self.a > 0 else None
        self.balance = self.a - 1  # B_0
        self.started = False
        self.decisions = 0

    def can_borrow(self, credit: int) -> bool:
        """Budget part of E_t (everything except the risk test) for A_t = credit."""
        return self.gap is not None and credit > 0 and credit - self.q >= self.q - self.gap * self.a

    def next(self, risk=None) -> str:
        """Next decision; `risk` is r_t for a post-initial decision (ignored for the initial one)."""
        self.decisions += 1
        if not self.started:
            self.started = True
            return VLA
        credit = self.balance + self.a  # A_t
        risky = risk is not None and _check_risk(risk, f"risk at decision {self.decisions - 1}") >= self.threshold
        call = credit >= self.q or (risky and self.can_borrow(credit))
        self.balance = credit - self.q * call  # B_t
        return VLA if call else LOCAL


def fixed_schedule(rho, n: int) -> str:
    """Decision string of n decisions of the fixed scheduler."""
    n = check_count(n)
    sched = FixedScheduler(rho)
    return "".join(sched.next() for _ in range(n))


def credit_schedule(rho, risks: Sequence, threshold: float = DEFAULT_THRESHOLD,
                    gamma: float = DEFAULT_GAMMA) -> str:
    """Initial VLA decision, then one decision per risk score (len(risks) + 1 decisions)."""
    sched = CreditScheduler(rho, threshold, gamma)
    return sched.next() + "".join(sched.next(r) for r in risks)


def check_count(n) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"decisions: expected an integer >= 1, got {n!r}")
    return n


def replay_schedule(kind: str, rho, n: int, risks: Sequence | None = None,
                    threshold: float = DEFAULT_THRESHOLD, gamma: float = DEFAULT_GAMMA) -> str:
    """Decision string of n decisions for kind 'fixed', 'credit' (needs n - 1 risks) or 'vla_only'."""
    n = check_count(n)
    if kind == "vla_only":
        return VLA * n
    if kind == "fixed":
        return fixed_schedule(rho, n)
    if kind == "credit":
        if risks is None or len(risks) != n - 1:
            got = "none" if risks is None else len(risks)
            raise ValueError(f"risks: expected {n - 1} scores for {n} decisions, got {got}")
        return credit_schedule(rho, risks, threshold, gamma)
    raise ValueError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")


def _first_difference(a: str, b: str) -> int:
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y:
            return i
    return min(len(a), len(b))


def check_schedule(schedule: str, rho, kind: str, risks: Sequence | None = None,
                   threshold: float = DEFAULT_THRESHOLD, gamma: float = DEFAULT_GAMMA) -> None:
    """Raise ScheduleMismatch unless `schedule` is what the scheduler produces.
    For 'credit' without risks, checks that some risk sequence yields it (forced VLA calls made,
    every early call affordable under E_t's budget conditions)."""
    if not schedule or set(schedule) - {VLA, LOCAL}:
        raise ScheduleMismatch(f"schedule: expected a non-empty string of V/L, got {schedule!r}")
    if kind == "credit" and risks is None:
        _check_credit_feasible(schedule, rho, threshold, gamma)
        return
    expected = replay_schedule(kind, rho, len(schedule), risks, threshold, gamma)
    if expected != schedule:
        i = _first_difference(expected, schedule)
        raise ScheduleMismatch(f"schedule ({kind}, rho={rho}): decision {i} is {schedule[i]!r}, "
                               f"the scheduler gives {expected[i]!r} (expected {expected}, found {schedule})")


def _check_credit_feasible(schedule: str, rho, threshold: float, gamma: float) -> None:
    sched = CreditScheduler(rho, threshold, gamma)
    if schedule[0] != VLA:
        raise ScheduleMismatch(f"schedule (credit, rho={rho}): decision 0 must be 'V', found {schedule!r}")
    may_borrow = sched.threshold <= 1.0  # risk scores lie in [0, 1]
    for i, got in enumerate(schedule[1:], start=1):
        credit = sched.balance + sched.a  # A_t
        forced = credit >= sched.q
        if forced and got == LOCAL:
            raise ScheduleMismatch(f"schedule (credit, rho={rho}): decision {i} must be 'V' "
                                   f"(credit {credit} >= q = {sched.q}), found {schedule}")
        if got == VLA and not forced and not (may_borrow and sched.can_borrow(credit)):
            raise ScheduleMismatch(f"schedule (credit, rho={rho}): decision {i} is 'V' but an early call "
                                   f"is not allowed at credit {credit}, found {schedule}")
        sched.balance = credit - sched.q * (got == VLA)


def read_risk_file(path: str) -> list[float]:
    """One risk score in [0, 1] per line; trailing blank lines are ignored."""
    try:
        with open(path, encoding="utf-8") as fh:
            lines = fh.read().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read risk file ({exc.__class__.__name__}: {exc})") from None
    while lines and not lines[-1].strip():
        lines.pop()
    return [_check_risk(line.strip(), f"{path}:{num}") for num, line in enumerate(lines, start=1)]
