"""Offline replay comparison (App. D): signals, calibration, matched-prefix rule, synthetic known answers."""
import math

import numpy as np
import pytest

from ulap.analysis.offline.replay import (
    ReplayTrajectory,
    decision_errors,
    fit_signal_cdfs,
    matched_prefix_length,
    replay_compare,
)
from ulap.analysis.offline.signals import (
    EmpiricalCDF,
    action_change,
    action_change_series,
    adaptive_avg_pool2d,
    fit_task_cdfs,
    image_change,
    image_change_series,
)

FRACS = ["0.2", "0.5", "0.8", "0.9"]


def traj(task, errors, signals, h=1, da=1, steps=None):
    """Teacher zeros; ULAP's prediction off by `errors` at every step and dimension of each decision."""
    err = np.asarray(errors, dtype=float)
    teacher = np.zeros((len(err), h, da))
    return ReplayTrajectory(task, teacher, teacher + err[:, None, None], signals, steps)


# ---------------------------------------------------------------- calibration and signals
def test_empirical_cdf_is_fraction_at_or_below():
    cdf = EmpiricalCDF([3.0, 1.0, 2.0, 2.0])
    assert cdf(0.5) == 0.0 and cdf(1.0) == 0.25 and cdf(2.0) == 0.75 and cdf(9.0) == 1.0
    assert np.allclose(cdf(np.array([1.5, 3.0])), [0.25, 1.0])
    cdfs = fit_task_cdfs({"b": [1.0], "a": [0.0, 1.0]})
    assert list(cdfs) == ["a", "b"] and cdfs["a"](0.0) == 0.5
    with pytest.raises(ValueError, match="values_by_task\\['x'\\]"):
        fit_task_cdfs({"x": []})


def test_adaptive_pool_uses_overlapping_torch_bins():
    grid = np.arange(49, dtype=float).reshape(1, 1, 7, 7)
    pooled = adaptive_avg_pool2d(grid, 2, 2)
    # 7 -> 2 bins are rows/cols [0, 4) and [3, 7), as torch.nn.functional.adaptive_avg_pool2d
    assert pooled[0, 0, 0, 0] == grid[0, 0, :4, :4].mean()
    assert pooled[0, 0, 1, 0] == grid[0, 0, 3:, :4].mean()
    assert pooled[0, 0, 1, 1] == grid[0, 0, 3:, 3:].mean()


def test_image_change():
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(2, 16, 7, 7))  # [cams, F, h, w]
    assert image_change(feats, feats) == 0.0
    assert image_change(feats, 3.0 * feats) == pytest.approx(0.0, abs=1e-12)  # per-cell normalized
    assert image_change(feats, -feats) == pytest.approx(4.0)                  # |u - (-u)|^2 = 4 for unit u
    a, b = np.zeros((1, 2, 7, 7)), np.zeros((1, 2, 7, 7))
    a[0, 0], b[0, 1] = 1.0, 1.0   # orthogonal cells everywhere: squared distance 2
    assert image_change(a, b) == pytest.approx(2.0)
    last = np.moveaxis(feats, 1, -1)
    assert image_change(last, -last, channels_first=False) == pytest.approx(4.0)
    series = image_change_series(np.stack([feats, feats, -feats]))
    assert series.shape == (2,) and series[0] == 0.0 and series[1] == pytest.approx(4.0)
    with pytest.raises(ValueError, match="previous"):
        image_change(np.zeros((16, 7, 7)), np.zeros((16, 7, 7)))


def test_action_change_standardized_and_aligned_by_step():
    std = np.array([2.0, 1.0])
    pred = np.array([[2.0, 0.0], [4.0, 1.0], [9.0, 9.0]])
    last = np.array([[0.0, 0.0], [0.0, 0.0]])          # shorter: only two aligned steps
    # standardized diffs (1, 0), (2, 1): RMS = sqrt((1 + 0 + 4 + 1) / 4)
    assert action_change(pred, last, std) == pytest.approx(math.sqrt(6 / 4))
    assert action_change(pred, pred, np.zeros(2)) == 0.0  # zero std falls back to 1
    teacher = np.zeros((3, 2, 2))
    series = action_change_series(teacher, teacher + 1.0, np.ones(2))
    assert np.allclose(series, [1.0, 1.0])


def test_decision_errors_use_valid_steps_only():
    teacher = np.zeros((2, 3, 2))
    pred = np.ones((2, 3, 2))
    t = ReplayTrajectory("a", teacher, pred, {}, steps=np.array([3, 1]))
    sq, count = decision_errors(t, np.zeros(2), np.array([1.0, 0.5]))
    assert np.allclose(sq, [3 * (1 + 4), 1 * (1 + 4)]) and list(count) == [6, 2]


def test_trajectory_shapes_are_checked():
    with pytest.raises(ValueError, match="signals\\['embedding_risk'\\]"):
        traj("a", [0, 1, 2], {"embedding_risk": np.zeros(3)})
    with pytest.raises(ValueError, match="predicted"):
        ReplayTrajectory("a", np.zeros((3, 2, 1)), np.zeros((3, 1, 1)))


# ---------------------------------------------------------------- matched-prefix rule
def test_matched_prefix_hand_cases():
    assert matched_prefix_length("VLVLVL", "VLVLVL") == 6
    # counts VVLVVL: 1 2 2 3 4 4; VLVLVL: 1 1 2 2 3 3 -> agree after decisions 1 and 3 only
    assert matched_prefix_length("VVLVVL", "VLVLVL") == 3
    # counts VLVLVV: 1 1 2 2 3 4 -> last agreement after 5 decisions
    assert matched_prefix_length("VLVLVV", "VLVLVL") == 5
    with pytest.raises(ValueError):
        matched_prefix_length("LV", "VL")


def test_replay_hand_worked_case():
    """rho = 1/2: q = 2, a = 1, B0 = 0, G = 3; errors 0..5 per decision (squared 0 1 4 9 16 25).
    A: risky at decision 1 -> credit VVLLVL vs fixed VLVLVL, counts agree at the end (k = 6):
       candidate 4 + 9 + 25 = 38, fixed 1 + 9 + 25 = 35.
    B: risky at decision 5 -> credit VLVLVV (early call not yet repaid): k = 5, both 1 + 9 = 10.
    Pooled over the task: 100 (1 - sqrt(48 / 45)); without the rule B would look like 10 vs 35."""
    cdfs = {"embedding_risk": fit_task_cdfs({"t": [0.0] * 7 + [0.5] * 2 + [1.0]})}  # F(0) = 0.7, F(1) = 1
    a = traj("t", range(6), {"embedding_risk": np.array([1.0, 0, 0, 0, 0])})
    b = traj("t", range(6), {"embedding_risk": np.array([0.0, 0, 0, 0, 1])})
    table, details = replay_compare([a, b], cdfs, [0.0], [1.0], fractions=["0.5"],
                                    signals=["embedding_risk"], oracle=False)
    expected = 100 * (1 - math.sqrt(48 / 45))
    assert table[0] == {"signal": "embedding_risk", "fraction": "0.5", "rmse_reduction_pct": pytest.approx(expected)}
    assert table[1]["fraction"] == "mean" and table[1]["rmse_reduction_pct"] == pytest.approx(expected)
    d = details[0]
    assert d["retained_decisions"] == 11 and d["decisions"] == 12
    assert d["rmse_candidate"] == pytest.approx(math.sqrt(48 / 11)) and d["rmse_fixed"] == pytest.approx(math.sqrt(45 / 11))


# ---------------------------------------------------------------- synthetic known answers
def synthetic(seed, n_tasks=3, n_traj=6, d=40, spikes=True):
    rng = np.random.default_rng(seed)
    out = []
    for task in range(n_tasks):
        for _ in range(n_traj):
            err = np.full(d, 0.1)
            if spikes:
                err[rng.uniform(size=d) < 0.15] = 3.0   # ULAP fails at a few unfamiliar states
            sig = {"embedding_risk": err[1:] + 0.01 * rng.uniform(size=d - 1),   # risk spikes with the error
                   "image_change": rng.uniform(size=d - 1),                      # unrelated to the error
                   "action_change": rng.uniform(size=d - 1)}
            out.append(traj(f"task{task}", err, sig, h=2, da=3))
    return out


def test_embedding_risk_beats_fixed_when_it_spikes_with_the_error():
    cdfs = fit_signal_cdfs(synthetic(1))           # validation episodes, same generator
    table, details = replay_compare(synthetic(2), cdfs, np.zeros(3), np.ones(3), fractions=FRACS)
    mean = {r["signal"]: r["rmse_reduction_pct"] for r in table if r["fraction"] == "mean"}
    assert mean["embedding_risk"] > 10.0
    assert mean["embedding_risk"] > mean["image_change"] + 5 and mean["embedding_risk"] > mean["action_change"] + 5
    assert mean["oracle"] >= mean["embedding_risk"] - 1e-9
    assert all(d["rmse_reduction_pct"] >= -1e-9 for d in details if d["signal"] == "oracle")  # fixed is feasible
    assert len(table) == 4 * (len(FRACS) + 1)


def test_constant_error_makes_every_signal_tie():
    trajs = synthetic(3, spikes=False)
    cdfs = fit_signal_cdfs(synthetic(4, spikes=False))
    table, _ = replay_compare(trajs, cdfs, np.zeros(3), np.ones(3), fractions=FRACS)
    assert all(r["rmse_reduction_pct"] == 0.0 for r in table)


def test_replay_is_deterministic_and_checks_calibration():
    trajs, cdfs = synthetic(5, n_tasks=2, n_traj=2, d=20), fit_signal_cdfs(synthetic(6, n_tasks=2, n_traj=2, d=20))
    assert replay_compare(trajs, cdfs, np.zeros(3), np.ones(3)) == replay_compare(trajs, cdfs, np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="no calibration"):
        replay_compare(trajs, {"embedding_risk": {}}, np.zeros(3), np.ones(3), signals=["embedding_risk"])
