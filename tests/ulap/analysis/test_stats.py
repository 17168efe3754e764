"""Wilson interval, exact McNemar (scipy as reference) and Holm correction."""
import ast
import pathlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binomtest

import ulap.analysis.stats
from ulap.analysis.stats import (
    discordant_counts,
    holm,
    mcnemar_exact,
    wilson_interval,
)


# Newcombe (1998), Stat. Med. 17:857, Table I, method 3 (Wilson score without continuity correction)
@pytest.mark.parametrize("successes, n, low, high", [
    (81, 263, 0.2553, 0.3662),
    (15, 148, 0.0624, 0.1605),
    (0, 20, 0.0, 0.1611),
    (1, 29, 0.0061, 0.1718),
    (29, 29, 0.8830, 1.0),
])
def test_wilson_textbook(successes, n, low, high):
    lo, hi = wilson_interval(successes, n)
    assert lo == pytest.approx(low, abs=5e-5) and hi == pytest.approx(high, abs=5e-5)


def test_wilson_edges_and_errors():
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == 1.0
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(1 - hi, abs=1e-15)  # symmetric at p = 1/2
    for args in [(1, 0), (6, 5), (-1, 5), (1.5, 5), (True, 5)]:
        with pytest.raises(ValueError):
            wilson_interval(*args)


@settings(max_examples=300, deadline=None, database=None)
@given(st.integers(0, 300), st.integers(0, 300))
def test_mcnemar_matches_scipy(b, c):
    expected = 1.0 if b + c == 0 else binomtest(b, b + c, 0.5, alternative="two-sided").pvalue
    assert mcnemar_exact(b, c) == pytest.approx(expected, rel=1e-9, abs=1e-300)
    assert mcnemar_exact(b, c) == mcnemar_exact(c, b)


def test_mcnemar_known_values():
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(5, 5) == 1.0
    assert mcnemar_exact(0, 5) == 2 / 32  # 2 * (1/2)^5
    assert mcnemar_exact(3, 10) == 2 * (1 + 13 + 78 + 286) / 2**13
    assert mcnemar_exact(1000, 1200) < 1e-4  # large counts stay exact (integer sums)


def test_paired_outcomes():
    first = [1, 1, 0, 0, 1, 0, 1]
    second = [1, 0, 1, 0, 0, 0, 1]
    assert discordant_counts(first, second) == (2, 1)
    assert discordant_counts(first, second) == (2, 1) and mcnemar_exact(2, 1) == 1.0
    with pytest.raises(ValueError, match="equal lengths"):
        discordant_counts([1], [1, 0])
    with pytest.raises(ValueError, match="0/1"):
        discordant_counts([2], [1])


def test_holm_textbook():
    # Wikipedia "Holm-Bonferroni method" example: p = 0.01, 0.04, 0.03, 0.005 (m = 4)
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02], abs=1e-15)
    # monotone step-down: 5*.01, 4*.02, 3*.03, max(.09, 2*.04), max(.09, .05)
    assert holm([0.01, 0.02, 0.03, 0.04, 0.05]) == pytest.approx([0.05, 0.08, 0.09, 0.09, 0.09], abs=1e-15)
    assert holm([0.5, 0.6]) == [1.0, 1.0]  # capped at 1
    assert holm([]) == [] and holm([0.2]) == [0.2]
    with pytest.raises(ValueError, match="p-value 1"):
        holm([0.1, 1.5])


@settings(max_examples=200, deadline=None, database=None)
@given(st.lists(st.floats(0, 1), min_size=1, max_size=12), st.sampled_from([0.01, 0.05, 0.1]))
def test_holm_equals_step_down_rejection(pvalues, alpha):
    # Holm (1979): reject H_(1..i) while p_(j) <= alpha / (m - j + 1); adjusted p <= alpha iff rejected
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: (pvalues[i], i))
    rejected = set()
    for j, i in enumerate(order):
        if pvalues[i] > alpha / (m - j):
            break
        rejected.add(i)
    adjusted = holm(pvalues)
    for i in range(m):
        assert adjusted[i] >= pvalues[i]
        if i in rejected:
            assert adjusted[i] <= alpha * (1 + 1e-12)
        else:
            assert adjusted[i] >= alpha * (1 - 1e-12)


def test_no_scipy_at_runtime():
    tree = ast.parse(pathlib.Path(ulap.analysis.stats.__file__).read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert "scipy" not in imported
