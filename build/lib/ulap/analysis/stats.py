"""Statistics for paired success evaluations (paper App. D/E: two-sided exact McNemar tests,
Holm correction across the local fractions; success rates with Wilson 95 % intervals).
Pure Python: exact integer binomial sums, no scipy at run time."""
from __future__ import annotations

import math
from fractions import Fraction
from typing import Sequence

Z95 = 1.959963984540054  # standard normal 97.5 % quantile


def _count(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name}: expected an integer >= 0, got {value!r}")
    return value


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (no continuity correction) for successes out of n; 95 % by default."""
    successes, n = _count(successes, "successes"), _count(n, "n")
    if n == 0:
        raise ValueError("n: expected at least one trial for a Wilson interval, got 0")
    if successes > n:
        raise ValueError(f"successes: expected at most n={n}, got {successes}")
    p = successes / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    low, high = centre - half, centre + half
    # exact endpoints at the boundaries (the formula gives them only up to rounding)
    if successes == 0:
        low = 0.0
    if successes == n:
        high = 1.0
    return max(0.0, low), min(1.0, high)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts b and c:
    min(1, 2 P(X <= min(b, c))), X ~ Bin(b + c, 1/2); 1 when b + c = 0."""
    b, c = _count(b, "b"), _count(c, "c")
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1))
    return float(min(Fraction(1), Fraction(2 * tail, 2**n)))


def discordant_counts(first: Sequence, second: Sequence) -> tuple[int, int]:
    """(b, c) for paired 0/1 outcomes: b = first succeeded and second failed, c = the reverse."""
    if len(first) != len(second):
        raise ValueError(f"paired outcomes: expected equal lengths, got {len(first)} and {len(second)}")
    b = c = 0
    for i, (x, y) in enumerate(zip(first, second)):
        if x not in (0, 1) or y not in (0, 1):
            raise ValueError(f"paired outcomes: expected 0/1 at pair {i}, got {x!r} and {y!r}")
        b += x == 1 and y == 0
        c += x == 0 and y == 1
    return int(b), int(c)




def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm step-down adjusted p-values, in input order: sorted ascending, the j-th (1-based) of m
    becomes max over i <= j of min(1, (m - i + 1) p_(i)). Ties keep input order."""
    values = []
    for i, p in enumerate(pvalues):
        p = float(p)
        if not 0.0 <= p <= 1.0:  # also rejects NaN
            raise ValueError(f"p-value {i}: expected a number in [0, 1], got {p!r}")
        values.append(p)
    m = len(values)
    order = sorted(range(m), key=lambda i: (values[i], i))
    adjusted = [0.0] * m
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * values[i]))
        adjusted[i] = running
    return adjusted
