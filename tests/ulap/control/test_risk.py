"""Embedding risk score (App. D "Risk score") on hand-made embeddings."""
import json
import math

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from ulap.control.risk import EmbeddingRisk

AXES = np.array([[1.0, 0.0], [0.0, 3.0], [-2.0, 0.0], [0.0, -1.0]])  # unit after l2 normalization
VAL = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 5.0], [1.0, -1.0]])


def _fitted(k=2):
    far = np.array([[0.0, 1.0], [0.0, 2.0], [-1.0, 1.0]])  # task "b": all on the upper half plane
    return EmbeddingRisk().fit({"a": AXES, "b": far}, {"a": VAL, "b": far[:2]}, k=k)


def test_distance_hand_worked():
    risk = _fitted()
    # z = x axis: 2 - 2 cos = [0, 2, 4, 2]; the 2 nearest: 0 and 2 -> mean 1
    assert risk.distance("a", [1.0, 0.0]) == pytest.approx(1.0, abs=1e-6)
    # z at 45 degrees: nearest two at cos = 1/sqrt 2 -> 2 - sqrt 2 each
    assert risk.distance("a", [2.0, 2.0]) == pytest.approx(2 - math.sqrt(2), abs=1e-6)
    # only same-task embeddings count: for task b the x axis is 90 degrees and more away
    assert risk.distance("b", [1.0, 0.0]) == pytest.approx((2.0 + 2.0) / 2, abs=1e-6)
    # identical embedding: 2 - 2 z.z is clamped at 0 (no negative rounding residue)
    assert risk.distance("b", [0.0, 7.0]) >= 0.0
    assert risk.distance("b", [0.0, 7.0]) == pytest.approx((0 + 0) / 2, abs=1e-6)


def test_frozen_empirical_cdf():
    risk = _fitted()
    # validation distances of task a: [1, 2-sqrt2, 1, 2-sqrt2]
    assert np.allclose(risk.calib["a"], sorted([1, 2 - math.sqrt(2), 1, 2 - math.sqrt(2)]), atol=1e-6)
    assert risk.risk("a", [1.0, 0.0]) == 1.0  # at the maximum: 4/4 validation distances <= d
    assert risk.risk("a", [1.0, 1.0]) == 0.5  # 2 of 4
    assert risk.risk_from_distance("a", 0.1) == 0.0
    assert risk.risk_from_distance("a", 0.8) == 0.5
    assert risk.risk_from_distance("a", 5.0) == 1.0
    assert list(risk.risk_from_distance("a", np.array([0.1, 0.8, 5.0]))) == [0.0, 0.5, 1.0]


def test_batch_matches_single_and_brute_force():
    rng = np.random.default_rng(7)
    train = {"t": rng.normal(size=(200, 16))}
    val = {"t": rng.normal(size=(50, 16))}
    risk = EmbeddingRisk().fit(train, val, k=32)
    z = rng.normal(size=(20, 16))
    batch = risk.distance("t", z)
    assert batch.shape == (20,)
    assert all(risk.distance("t", z[i]) == batch[i] for i in range(20))  # bit-identical
    bank = train["t"] / np.linalg.norm(train["t"], axis=1, keepdims=True)
    zn = z / np.linalg.norm(z, axis=1, keepdims=True)
    brute = np.sort(np.maximum(0, 2 - 2 * zn @ bank.T), axis=1)[:, :32].mean(axis=1)
    assert np.allclose(batch, brute, atol=1e-5)
    r = risk.risk("t", z)
    assert np.all((0 <= r) & (r <= 1))
    # refitting gives bit-identical results (determinism)
    again = EmbeddingRisk().fit(train, val, k=32)
    assert np.array_equal(again.distance("t", z), batch)


def test_save_round_trip(tmp_path):
    risk = _fitted()
    arrays, meta = risk.to_arrays()
    save_file(arrays, str(tmp_path / "risk.safetensors"))
    (tmp_path / "risk.json").write_text(json.dumps(meta))
    loaded = EmbeddingRisk.from_arrays(load_file(str(tmp_path / "risk.safetensors")),
                                       json.loads((tmp_path / "risk.json").read_text()))
    assert loaded.tasks == ["a", "b"] and loaded.k == 2
    for z in ([1.0, 0.0], [0.3, -0.7], [-1.0, 2.0]):
        assert loaded.risk("a", z) == risk.risk("a", z)
        assert loaded.distance("b", z) == risk.distance("b", z)
    with pytest.raises(ValueError, match="format"):
        EmbeddingRisk.from_arrays(arrays, {**meta, "format": "other"})
    with pytest.raises(ValueError, match="missing"):
        EmbeddingRisk.from_arrays({"train.0": arrays["train.0"]}, meta)


def test_bad_inputs():
    with pytest.raises(ValueError, match="at least k=5"):
        EmbeddingRisk().fit({"a": AXES}, {"a": VAL}, k=5)
    with pytest.raises(ValueError, match="same tasks"):
        EmbeddingRisk().fit({"a": AXES}, {"b": VAL}, k=2)
    with pytest.raises(ValueError, match="non-zero norm"):
        EmbeddingRisk().fit({"a": np.vstack([AXES, [[0.0, 0.0]]])}, {"a": VAL}, k=2)
    with pytest.raises(ValueError, match="2-D"):
        EmbeddingRisk().fit({"a": AXES}, {"a": np.zeros((0, 2))}, k=2)
    risk = _fitted()
    with pytest.raises(ValueError, match="task"):
        risk.risk("zzz", [1.0, 0.0])
    with pytest.raises(ValueError, match="width"):
        risk.risk("a", [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        risk.risk("a", [float("nan"), 1.0])
    with pytest.raises(ValueError, match="fit"):
        EmbeddingRisk().to_arrays()
