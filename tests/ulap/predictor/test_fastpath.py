"""Batch-1 local path: shared encoding, ONNX export determinism, ONNX-vs-torch tolerance, input errors."""
import hashlib
import tempfile

import numpy as np
import pytest
import torch

from ulap.predictor.encoders import make_encoder
from ulap.predictor.ensemble import Ensemble
from ulap.predictor.local_path import (
    INT8_TOLERANCE,
    ONNX_TOLERANCE,
    FastPathError,
    LocalPredictor,
    OnnxEncoder,
    export_onnx,
)
from ulap.predictor.model import ULAP, ULAPConfig
from ulap.training.checkpoint import TrainedMember
from ulap.training.dataset import NormStats

torch.set_num_threads(1)
CFG = ULAPConfig(horizon=6, action_dim=7, proprio_dim=8, num_views=2, grid=7, num_tasks=3)


def member(seed):
    torch.manual_seed(seed)
    state = {k: v.clone() for k, v in ULAP(CFG).state_dict().items()}
    rng = np.random.default_rng(seed)
    stats = NormStats(tuple(rng.uniform(-0.1, 0.1, 7)), tuple(rng.uniform(0.2, 0.6, 7)), (0.0,) * 8, (0.5,) * 8,
                      (0.0,) * 7, (0.4,) * 7)
    return TrainedMember(CFG, stats, state)


@pytest.fixture(scope="module")
def encoder():
    return make_encoder("efficientnet-lite0")


@pytest.fixture(scope="module")
def members():
    return [member(1), member(2)]


def _obs(seed=0, size=224):
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(2)]
    return images, rng.standard_normal(8).astype(np.float32), rng.uniform(-1, 1, (6, 7)).astype(np.float32)


def test_torch_path_encodes_once_and_matches_ensemble(encoder, members):
    lp = LocalPredictor(encoder, members, backend="torch", threads=1)
    calls = []
    hook = encoder.module.register_forward_hook(lambda m, i, o: calls.append(tuple(i[0].shape)))
    try:
        images, state, hist = _obs()
        chunk, embs = lp.predict(images, state, hist, 1)
    finally:
        hook.remove()
    assert calls == [(2, 3, 224, 224)]                               # both views, one batch, once
    assert chunk.shape == (6, 7) and chunk.dtype == np.float32 and embs.shape == (2, 256)
    assert set(np.unique(chunk[:, -1])) <= {-1.0, 1.0} and np.all(np.abs(chunk) <= 1.0)
    feats = encoder.encode(np.stack(images))[None]
    want, want_e = Ensemble(members).predict(feats, state[None], hist[None], np.array([1]))
    assert np.allclose(chunk, want[0], atol=1e-5) and np.allclose(embs, want_e[:, 0], atol=1e-5)


def test_onnx_export_is_deterministic(tmp_path, encoder, members):
    ens = Ensemble(members)
    a = export_onnx(encoder, ens, tmp_path / "a", int8=True)
    b = export_onnx(encoder, ens, tmp_path / "b", int8=True)
    for key in ("local", "local_int8"):
        assert hashlib.sha256(a[key].read_bytes()).digest() == hashlib.sha256(b[key].read_bytes()).digest()
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["local.onnx", "local_int8.onnx"]


@pytest.mark.parametrize("backend,k,tol", [("onnx", 1, ONNX_TOLERANCE), ("onnx", 2, ONNX_TOLERANCE),
                                           ("onnx-int8", 2, INT8_TOLERANCE)])
def test_onnx_within_tolerance_of_torch(tmp_path, encoder, members, backend, k, tol):
    ref = LocalPredictor(encoder, members[:k], backend="torch", threads=1)
    fast = LocalPredictor(encoder, members[:k], backend=backend, threads=1, onnx_dir=tmp_path)
    for seed, size in ((0, 224), (1, 128)):
        obs = _obs(seed, size)
        a, b = fast.continuous(*obs, 2), ref.continuous(*obs, 2)
        assert np.max(np.abs(a - b)) <= tol
        ea, eb = fast.predict(*obs, 2)[1], ref.predict(*obs, 2)[1]
        assert ea.shape == (k, 256) and np.max(np.abs(ea - eb)) <= tol


def test_onnx_encoder_matches_torch_encoder(tmp_path, encoder):
    fast = OnnxEncoder(encoder, tmp_path, threads=1, batch=2)
    images = np.random.default_rng(4).integers(0, 256, (3, 224, 224, 3), dtype=np.uint8)
    out = fast.encode(images)
    assert out.shape == (3, 192, 7, 7) and (fast.name, fast.feature_dim, fast.grid) == ("efficientnet-lite0", 192, 7)
    assert np.max(np.abs(out - encoder.encode(images))) <= 1e-3


def test_onnx_graphs_without_a_folder_leave_no_file_behind(tmp_path, monkeypatch, encoder, members):
    """Without a directory the graph goes to a temporary folder that is removed once the session holds
    it (workers build these per process: left behind, they filled /tmp with 9 MB copies)."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    images, state, hist = _obs()
    lp = LocalPredictor(encoder, members, backend="onnx", threads=1)
    enc = OnnxEncoder(encoder, None, threads=1, batch=2)
    assert list(tmp_path.iterdir()) == []
    kept = LocalPredictor(encoder, members, backend="onnx", threads=1, onnx_dir=tmp_path / "kept")
    assert [p.name for p in (tmp_path / "kept").iterdir()] == ["local.onnx"]
    np.testing.assert_array_equal(lp.predict(images, state, hist, 0)[0], kept.predict(images, state, hist, 0)[0])
    assert enc.encode(images[:1]).shape == (1, 192, 7, 7)


def test_the_local_path_keeps_no_memory_arena_and_the_encoder_does(encoder, members):
    """The local path's session runs without ONNX Runtime's CPU arena, which keeps every buffer it grew for
    the session's life (a worker holds two); the bulk encoder's fixed batch keeps it (faster)."""
    lp = LocalPredictor(encoder, members, backend="onnx", threads=1)
    enc = OnnxEncoder(encoder, None, threads=1, batch=2)
    assert lp.session.get_session_options().enable_cpu_mem_arena is False
    assert enc.session.get_session_options().enable_cpu_mem_arena is True


def test_fastpath_input_errors(encoder, members):
    with pytest.raises(FastPathError, match="backend"):
        LocalPredictor(encoder, members, backend="tensorrt")
    with pytest.raises(FastPathError, match="feature width mismatch"):
        LocalPredictor(make_encoder("efficientnet-lite0", grid=1), members)
    lp = LocalPredictor(encoder, members, threads=1)
    images, state, hist = _obs()
    with pytest.raises(FastPathError, match="views"):
        lp.predict(images[:1], state, hist, 0)
    with pytest.raises(FastPathError, match="history"):
        lp.predict(images, state, hist[:3], 0)
    with pytest.raises(FastPathError, match="task_index"):
        lp.predict(images, state, hist, 3)
