"""Fixed (§3) and credit-based (App. D) schedulers: hand-worked sequences, properties, replay, CLI."""
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ulap.cli.schedule import cli_main
from ulap.control.schedulers import (
    CreditScheduler,
    FixedScheduler,
    ScheduleMismatch,
    check_schedule,
    credit_schedule,
    fixed_schedule,
    format_fraction,
    parse_fraction,
    replay_schedule,
)

GRID = [f"0.{i}" for i in range(2, 10)] + ["1.0"]  # paper's rho grid 0.2, 0.3, ..., 1.0
fractions_st = st.integers(1, 40).flatmap(lambda q: st.integers(1, q).map(lambda p: Fraction(p, q)))


def test_parse_fraction():
    assert parse_fraction("0.2") == Fraction(1, 5)
    assert parse_fraction("2/3") == Fraction(2, 3)
    assert parse_fraction(" 1 ") == 1
    assert parse_fraction(0.1) == Fraction(1, 10)  # the decimal, not the binary double
    for bad in ["0", "-0.5", "1.01", "abc", "1/0", "", "nan"]:
        with pytest.raises(ValueError, match="rho"):
            parse_fraction(bad)


def test_format_fraction():
    assert [format_fraction(Fraction(x)) for x in ("1/2", "1", "1/5", "2/3", "3/8")] == \
        ["0.5", "1.0", "0.2", "2/3", "0.375"]


# hand-worked from the rule in §3 (accumulator after the initial VLA decision is rho):
#   rho 0.2: acc 0.4 0.6 0.8 1.0->L(0) 0.2 ... ; rho 0.6: 1.2->L(.2) .8 1.4->L(.4) 1.0->L(0) .6 ...
@pytest.mark.parametrize("rho, expected", [
    ("0.2", "VVVVLVVVVLVVVVL"),
    ("0.6", "VLVLLVLVLLVLVLL"),
    ("1", "VLLLLLLLLLLLLLL"),
    ("0.5", "VLVLVLVLVLVLVLV"),
    ("2/3", "VLLVLLVLLVLLVLL"),
    ("0.1", "VVVVVVVVVLVVVVV"),  # ten float additions of 0.1 stay below 1; exact ones reach it
])
def test_fixed_hand_worked(rho, expected):
    assert fixed_schedule(rho, len(expected)) == expected
    sched = FixedScheduler(rho)
    assert "".join(sched.next() for _ in expected) == expected


@settings(deadline=None, database=None)
@given(fractions_st, st.integers(1, 300))
def test_fixed_local_count_exact(rho, n):
    # after n decisions the local count is floor(rho n) (rho < 1) or n - 1 (rho = 1): no drift
    s = fixed_schedule(rho, n)
    assert s[0] == "V" and len(s) == n
    assert s.count("L") == (n - 1 if rho == 1 else (rho * n).__floor__())


def test_fixed_long_run_grid():
    for rho in GRID:
        s = fixed_schedule(rho, 1000)
        assert s.count("L") == (999 if rho == "1.0" else int(Fraction(rho) * 1000))


def test_credit_hand_worked_borrowing():
    # rho 1/2: q=2, a=1, B0=0, G=ceil(1.2/0.5)=3. t1 A=1, risk .9, A-q=-1 >= q-Ga=-1 -> early V, B=-1;
    # t2 A=0 -> L; t3 A=1 risk .1 -> L, B=1; t4 A=2>=q -> V, B=0; t5 A=1 risk .79 -> L; t6 A=2 -> V, B=0;
    # t7 A=1 risk exactly 0.8 -> early V
    assert credit_schedule("0.5", [0.9, 0.1, 0.1, 0.85, 0.79, 0.0, 0.8]) == "VVLLVLVV"
    # rho 1/5: q=5, a=4, B0=3, G=2, q-Ga=-3; all risky: t1-3 regular V (B 2,1,0), t4-6 early V
    # (B -1,-2,-3), t7 A=1: A-q=-4 < -3 -> L (B=1), t8 A=5 -> V, t9-11 early, t12 L
    assert credit_schedule("0.2", [1.0] * 12) == "VVVVVVVLVVVVL"
    # rho 9/10: q=10, a=1, G=12, q-Ga=-2: early call only once A >= 8, i.e. at t8, then every 10
    assert credit_schedule("0.9", [1.0] * 28) == "V" + "LLLLLLLV" + "LLLLLLLLLV" + "LLLLLLLLLV"
    # the "positive balance" test matters with a wider gap: gamma 3 at rho 1/2 gives G=6, q-Ga=-4;
    # t2 has A=0 (A-q=-2 >= -4) but A > 0 fails -> L
    assert credit_schedule("0.5", [1.0] * 6, gamma=3) == "VVLVLVL"
    # rho 1: a=0, A stays -1, never borrows
    assert credit_schedule("1", [1.0] * 9) == "VLLLLLLLLL"


def test_credit_gap_exact():
    assert CreditScheduler("0.9").gap == 12  # exact 1.2/0.1; the float quotient would round up to 13
    assert CreditScheduler("0.8").gap == 6
    assert CreditScheduler("0.5").gap == 3
    assert CreditScheduler("1").gap is None


@settings(max_examples=200, deadline=None, database=None)
@given(st.one_of(st.sampled_from(GRID).map(Fraction), fractions_st),
       st.lists(st.floats(0, 1), min_size=0, max_size=120), st.booleans())
def test_credit_without_borrowing_equals_fixed(rho, risks, high_threshold):
    n = len(risks) + 1
    if high_threshold:  # threshold above every score disables borrowing
        assert credit_schedule(rho, risks, threshold=1.01) == fixed_schedule(rho, n)
    else:  # all scores below the threshold
        assert credit_schedule(rho, [r * 0.79 for r in risks]) == fixed_schedule(rho, n)


@settings(max_examples=200, deadline=None, database=None)
@given(st.one_of(st.sampled_from(GRID[:-1]).map(Fraction), fractions_st.filter(lambda f: f < 1)),
       st.lists(st.floats(0, 1), min_size=1, max_size=150))
def test_credit_budget_and_gap_bounds(rho, risks):
    sched = CreditScheduler(rho)
    s = sched.next()
    extra_max = (sched.gap * sched.a - 1) // sched.q
    for t, r in enumerate(risks, start=1):
        s += sched.next(r)
        assert sched.q - sched.gap * sched.a <= sched.balance <= sched.q - 1
        # borrowing only moves calls earlier: never fewer calls than fixed, at most (Ga-1)//q more
        extra = s.count("V") - fixed_schedule(rho, t + 1).count("V")
        assert 0 <= extra <= extra_max
    calls = [i for i, c in enumerate(s) if c == "V"]
    assert all(b - a <= sched.gap for a, b in zip(calls, calls[1:]))
    check_schedule(s, rho, "credit")  # feasibility without the risks
    check_schedule(s, rho, "credit", risks)  # exact replay with them


def test_credit_risk_validation():
    with pytest.raises(ValueError, match="risk"):
        credit_schedule("0.5", [0.5, 1.5])
    with pytest.raises(ValueError, match="risk"):
        credit_schedule("0.5", [float("nan")])
    sched = CreditScheduler("0.5")
    assert sched.next(None) == "V" and sched.next(None) == "L"  # None = no score, no borrowing
    with pytest.raises(ValueError, match="gamma"):
        CreditScheduler("0.5", gamma=0)


def test_replay_and_check():
    assert replay_schedule("vla_only", None, 4) == "VVVV"
    assert replay_schedule("fixed", "0.6", 5) == "VLVLL"
    assert replay_schedule("credit", "0.5", 3, [0.9, 0.0]) == "VVL"
    for bad in [("fixed", "0.6", 0, None), ("credit", "0.5", 3, [0.9]), ("nope", "0.5", 3, None)]:
        with pytest.raises(ValueError):
            replay_schedule(*bad)
    check_schedule("VLVLL", "0.6", "fixed")
    with pytest.raises(ScheduleMismatch, match="decision 2"):
        check_schedule("VLLLL", "0.6", "fixed")
    with pytest.raises(ScheduleMismatch):
        check_schedule("VVXV", None, "vla_only")
    check_schedule("VVLLVL", "0.5", "credit")  # attainable (early call at t1)
    with pytest.raises(ScheduleMismatch, match="must be 'V'"):
        check_schedule("VLLL", "0.5", "credit")  # t2 has A=2>=q: forced call skipped
    with pytest.raises(ScheduleMismatch, match="early call"):
        check_schedule("VVV", "0.5", "credit")  # t2 A=0: cannot borrow
    with pytest.raises(ScheduleMismatch):
        check_schedule("VVL", "0.5", "credit", [0.1, 0.1])  # exact replay says VLV


def _run(argv, capsys):
    code = cli_main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_fixed(capsys):
    assert _run(["--rho", "0.2", "--decisions", "10"], capsys) == (0, "VVVVLVVVVL\n", "")
    assert _run(["--rho", "2/3", "--decisions", "4"], capsys)[1] == "VLLV\n"


def test_cli_risk(tmp_path, capsys):
    path = tmp_path / "risk.txt"
    path.write_text("0.9\n0.1\n0.1\n0.85\n0.79\n\n")
    assert _run(["--rho", "0.5", "--risk", str(path)], capsys) == (0, "VVLLVL\n", "")
    assert _run(["--rho", "0.5", "--risk", str(path), "--decisions", "6"], capsys)[0] == 0


@pytest.mark.parametrize("argv, needle", [
    (["--rho", "0", "--decisions", "5"], "rho"),
    (["--rho", "1.5", "--decisions", "5"], "rho"),
    (["--rho", "x", "--decisions", "5"], "rho"),
    (["--rho", "0.5", "--decisions", "0"], "decisions"),
    (["--rho", "0.5"], "--decisions"),
    (["--decisions", "3"], "--rho"),
    (["--rho", "0.5", "--decisions", "three"], "three"),
])
def test_cli_errors(argv, needle, capsys):
    code, out, err = _run(argv, capsys)
    assert code == 2 and out == "" and needle in err and err.count("\n") == 1


def test_cli_risk_file_errors(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("0.1\n0.2\nhigh\n")
    code, _, err = _run(["--rho", "0.5", "--risk", str(bad)], capsys)
    assert code == 2 and f"{bad}:3" in err and err.count("\n") == 1
    code, _, err = _run(["--rho", "0.5", "--risk", str(tmp_path / "missing.txt")], capsys)
    assert code == 2 and "missing.txt" in err and err.count("\n") == 1
    good = tmp_path / "good.txt"
    good.write_text("0.1\n0.2\n")
    code, _, err = _run(["--rho", "0.5", "--risk", str(good), "--decisions", "5"], capsys)
    assert code == 2 and "expected 4 risk scores" in err and "found 2" in err
