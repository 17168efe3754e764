"""All K members as one batched computation (StackedMembers, §3 "Lightweight ensemble", §4.4 fast path)
equal the member-by-member path for every model configuration (state MLP / history off, other action and
state widths, token grids 1/7/14, language), in torch and in the exported ONNX graph; an unstackable
config falls back to the per-member path; device selection (CUDA tests skip on a CPU-only machine)."""
import dataclasses

import numpy as np
import pytest
import torch

from ulap.predictor.device import DeviceError, resolve_device
from ulap.predictor.encoders import make_encoder
from ulap.predictor.ensemble import Ensemble, EnsembleError, MembersGraph
from ulap.predictor.local_path import ONNX_TOLERANCE, FastPathError, LocalPredictor, export_onnx, onnx_providers
from ulap.predictor.model import ULAP, ULAPConfig
from ulap.predictor.stacked import StackedMembers, StackingError, unstackable_reason
from ulap.training.checkpoint import TrainedMember
from ulap.training.dataset import NormStats
from ulap.training.trainer import TrainConfig, TrainingError, train_member

torch.set_num_threads(1)
CFG = ULAPConfig(horizon=6, action_dim=7, proprio_dim=8, num_views=2, grid=7, num_tasks=3)
CUDA = pytest.mark.skipif(not torch.cuda.is_available(),
                          reason="needs a CUDA device (torch.cuda.is_available() is False)")
ATOL = 1e-5   # batched vs member-by-member float32 (measured <= 1e-6)

# every model configuration main trains: the ablation switches, other benchmarks' action/state widths
# (MetaWorld 4-D actions / 39-D state, SO-101 6/6 with 4 views), the token grids, language, one layer
CONFIGS = {
    "full": {},
    "no_state_mlp": {"state_mlp": False},
    "no_history": {"history": False},
    "neither": {"state_mlp": False, "history": False},
    "grid1": {"grid": 1},
    "grid14": {"grid": 14, "num_views": 1},
    "metaworld": {"action_dim": 4, "proprio_dim": 39, "num_views": 1},
    "so101": {"action_dim": 6, "proprio_dim": 6, "num_views": 4, "grid": 1},
    "language_one_layer": {"language_dim": 32, "num_views": 3, "grid": 1, "layers": 1, "state_mlp": False},
}


def config(name: str) -> ULAPConfig:
    return dataclasses.replace(CFG, **CONFIGS[name])


def member(seed, config=CFG):
    """Random weights (every parameter perturbed, so LayerNorm affines are not the identity) and own stats."""
    torch.manual_seed(seed)
    model = ULAP(config)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    rng = np.random.default_rng(seed)
    da, dp = config.action_dim, config.proprio_dim
    stats = NormStats(tuple(rng.uniform(-0.1, 0.1, da)), tuple(rng.uniform(0.2, 0.6, da)),
                      tuple(rng.uniform(-0.1, 0.1, dp)), tuple(rng.uniform(0.3, 0.6, dp)),
                      tuple(rng.uniform(-0.1, 0.1, da)), tuple(rng.uniform(0.3, 0.6, da)))
    return TrainedMember(config, stats, {k: v.clone() for k, v in model.state_dict().items()})


def inputs(config, b, seed=0):
    rng = np.random.default_rng(seed)
    out = [rng.standard_normal((b, config.num_views, config.feature_dim, config.grid, config.grid)).astype(np.float32),
           rng.standard_normal((b, config.proprio_dim)), rng.uniform(-1, 1, (b, config.horizon, config.action_dim)),
           np.arange(b) % config.num_tasks]
    if config.language_dim is not None:
        out.append(rng.standard_normal((b, config.language_dim)))
    return out


@pytest.mark.parametrize("k", [1, 2, 4])
@pytest.mark.parametrize("b", [1, 3])
def test_batched_equals_member_by_member(k, b):
    ens = Ensemble([member(10 + i) for i in range(k)], binarize=False)
    args = inputs(CFG, b, seed=k)
    want_a, want_e = ens.member_chunks(*args)
    got_a, got_e = ens.batched_chunks(*args)
    assert got_a.shape == (k, b, CFG.horizon, CFG.action_dim) and got_e.shape == (k, b, 256)
    assert np.max(np.abs(got_a - want_a)) <= ATOL and np.max(np.abs(got_e - want_e)) <= ATOL
    assert np.allclose(np.linalg.norm(got_e, axis=-1), 1.0, atol=1e-5)


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("k", [1, 3])
def test_every_model_config_batches_like_member_by_member(name, k):
    c = config(name)
    assert unstackable_reason(c) is None
    ens = Ensemble([member(20 + i, c) for i in range(k)], binarize=False)
    args = inputs(c, 2, seed=k)
    want_a, want_e = ens.member_chunks(*args)
    got_a, got_e = ens.batched_chunks(*args)
    assert got_a.shape == (k, 2, c.horizon, c.action_dim) and got_e.shape == (k, 2, c.fusion_dim)
    assert np.max(np.abs(got_a - want_a)) <= ATOL and np.max(np.abs(got_e - want_e)) <= ATOL
    with torch.inference_mode():   # the torch modules agree too (what the local path runs)
        t = ens.check_inputs(*args)
        for g, w in zip(ens.stacked(*t), MembersGraph(ens.graphs)(*t)):
            assert g.shape == w.shape and float((g - w).abs().max()) <= ATOL


def test_without_history_the_batched_path_ignores_it():
    c = config("no_history")
    ens = Ensemble([member(1, c), member(2, c)], binarize=False)
    f, p, h, t = ens.check_inputs(*inputs(c, 2))[:4]
    with torch.inference_mode():
        a1, e1 = ens.stacked(f, p, h, t)
        a2, e2 = ens.stacked(f, p, torch.full_like(h, float("nan")), t)
    assert torch.equal(a1, a2) and torch.equal(e1, e2) and torch.isfinite(a1).all()


def test_member_order_and_own_stats_are_kept():
    a, b = member(1), member(2)
    args = inputs(CFG, 2)
    ab = Ensemble([a, b]).batched_chunks(*args)[0]
    ba = Ensemble([b, a]).batched_chunks(*args)[0]
    assert np.array_equal(ab[0], ba[1]) and np.array_equal(ab[1], ba[0])
    assert np.max(np.abs(ab[0] - Ensemble([a]).batched_chunks(*args)[0][0])) <= ATOL


def test_stacked_module_is_built_once_and_leaves_members_alone():
    ens = Ensemble([member(1), member(2)])
    assert ens.stacked is ens.stacked and len(ens.graphs) == 2
    assert ens.stacked.k == 2 and not any(p.requires_grad for p in ens.stacked.parameters())
    with pytest.raises(StackingError, match="configs differ"):
        StackedMembers([ens.graphs[0], Ensemble([member(3, config("grid1"))]).graphs[0]])


# ----------------------------------------------------------------------------- per-member fallback

@dataclasses.dataclass(frozen=True)
class FutureConfig(ULAPConfig):
    """A config with a switch StackedMembers does not implement (the model ignores it, so member by
    member still runs): stands for a model option added later."""
    gated_head: bool = False


def test_an_unimplemented_config_switch_falls_back_to_the_per_member_path(tmp_path):
    base = FutureConfig(**CFG.to_dict())
    assert unstackable_reason(base) is None            # at its default the switch changes nothing
    c = FutureConfig(**CFG.to_dict(), gated_head=True)
    assert "gated_head=True is not implemented by StackedMembers" in unstackable_reason(c)
    members = [member(1, c), member(2, c)]
    ens = Ensemble(members, binarize=False)
    with pytest.raises(StackingError, match="gated_head"):
        _ = ens.stacked
    module, path = ens.local_members("batched")
    assert isinstance(module, MembersGraph) and path == "per-member"
    args = inputs(c, 2)
    assert all(np.array_equal(x, y) for x, y in zip(ens.batched_chunks(*args), ens.member_chunks(*args)))
    enc = make_encoder("efficientnet-lite0")
    lp = LocalPredictor(enc, members, backend="torch", threads=1)
    assert lp.members == "per-member" and "gated_head" in lp.fallback and isinstance(lp.graph.members, MembersGraph)
    ok = LocalPredictor(enc, [member(1), member(2)], backend="torch", threads=1)
    assert ok.members == "batched" and ok.fallback is None and isinstance(ok.graph.members, StackedMembers)


def test_the_per_member_path_on_request():
    ens = Ensemble([member(1), member(2)])
    assert isinstance(ens.local_members("per-member")[0], MembersGraph)
    with pytest.raises(EnsembleError, match="members path 'stacked'"):
        ens.local_members("stacked")
    with pytest.raises(FastPathError, match="members 'both'"):
        LocalPredictor(make_encoder("efficientnet-lite0"), [member(1)], members="both")


# ----------------------------------------------------------------------------- local path, ONNX

@pytest.fixture(scope="module")
def encoder():
    return make_encoder("efficientnet-lite0")


def _obs(c, seed=0):
    rng = np.random.default_rng(seed)
    return ([rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(c.num_views)],
            rng.standard_normal(c.proprio_dim).astype(np.float32),
            rng.uniform(-1, 1, (c.horizon, c.action_dim)).astype(np.float32))


@pytest.mark.parametrize("k", [2, 4])
def test_one_onnx_graph_for_k_members_matches_member_by_member(tmp_path, encoder, k):
    import onnx

    members = [member(30 + i) for i in range(k)]
    fast = LocalPredictor(encoder, members, backend="onnx", threads=1, onnx_dir=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["local.onnx"] and fast.members == "batched"
    graph = onnx.load(str(tmp_path / "local.onnx")).graph
    assert [i.name for i in graph.input] == ["images", "proprio", "history", "task"]   # encoder inside
    assert [o.name for o in graph.output] == ["chunks", "embeddings"]
    images, state, hist = _obs(CFG, k)
    feed = {"images": fast._pixels(images), "proprio": state[None], "history": hist[None],
            "task": np.array([2], np.int64)}
    assert [o.shape for o in fast.session.run(None, feed)] == [(k, 1, 6, 7), (k, 1, 256)]
    ref = Ensemble(members, binarize=False)          # member by member on the torch encoder's features
    chunks, embs = ref.member_chunks(encoder.encode(np.stack(images))[None], state[None], hist[None], np.array([2]))
    assert np.max(np.abs(fast.continuous(images, state, hist, 2) - ref.combine(chunks)[0])) <= ONNX_TOLERANCE
    assert np.max(np.abs(fast.predict(images, state, hist, 2)[1] - embs[:, 0])) <= ONNX_TOLERANCE


@pytest.mark.parametrize("name", ["no_state_mlp", "no_history", "neither", "grid1", "grid14", "metaworld",
                                  "language_one_layer"])
def test_onnx_batched_graph_matches_member_by_member_for_each_config(tmp_path, name):
    c = config(name)
    enc = make_encoder("efficientnet-lite0", grid=c.grid)
    members = [member(40 + i, c) for i in range(3)]
    fast = LocalPredictor(enc, members, backend="onnx", threads=1, onnx_dir=tmp_path)
    per_member = LocalPredictor(enc, members, backend="onnx", threads=1, onnx_dir=tmp_path / "pm", members="per-member")
    assert fast.members == "batched" and per_member.members == "per-member"
    images, state, hist = _obs(c, 3)
    lang = np.random.default_rng(4).standard_normal(c.language_dim).astype(np.float32) if c.language_dim else None
    feats = enc.encode(np.stack(images))[None]
    ref = Ensemble(members, binarize=False)
    chunks, embs = ref.member_chunks(feats, state[None], hist[None], np.array([1]),
                                     None if lang is None else lang[None])
    for lp in (fast, per_member):
        got = lp.continuous(images, state, hist, 1, lang)
        assert got.shape == (c.horizon, c.action_dim)
        assert np.max(np.abs(got - ref.combine(chunks)[0])) <= ONNX_TOLERANCE
        assert np.max(np.abs(lp.predict(images, state, hist, 1, lang)[1] - embs[:, 0])) <= ONNX_TOLERANCE
    if not c.history:   # the history input is kept in the graph and contributes nothing
        import onnx

        assert "history" in [i.name for i in onnx.load(str(tmp_path / "local.onnx")).graph.input]
        assert np.array_equal(fast.continuous(images, state, hist, 1, lang),
                              fast.continuous(images, state, np.zeros_like(hist), 1, lang))


def test_torch_local_path_runs_the_batched_module(encoder):
    members = [member(1), member(2)]
    lp = LocalPredictor(encoder, members, backend="torch", threads=1)
    assert lp.device == "cpu" or torch.cuda.is_available()
    if lp.device == "cpu":
        assert lp.graph.members is lp.ensemble.stacked
    images, state, hist = _obs(CFG)
    feats = encoder.encode(np.stack(images))[None]
    want, want_e = Ensemble(members).predict(feats, state[None], hist[None], np.array([1]))
    cpu = LocalPredictor(encoder, members, backend="torch", threads=1, device="cpu")
    chunk, embs = cpu.predict(images, state, hist, 1)
    assert np.allclose(chunk, want[0], atol=1e-5) and np.allclose(embs, want_e[:, 0], atol=1e-5)


def test_int8_graph_quantizes_the_per_member_weights(tmp_path, encoder):
    import onnx

    paths = export_onnx(encoder, Ensemble([member(1), member(2)]), tmp_path, int8=True)
    ops = [n.op_type for n in onnx.load(str(paths["local_int8"])).graph.node]
    assert sum(op in ("DynamicQuantizeMatMul", "MatMulInteger") for op in ops) >= 10


# ----------------------------------------------------------------------------- device selection

def test_resolve_device():
    assert resolve_device("cpu") == "cpu" and resolve_device(" CPU ") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    assert TrainConfig().device == "auto"
    with pytest.raises(DeviceError, match="expected 'auto', 'cpu' or 'cuda"):
        resolve_device("tpu")
    assert onnx_providers("cpu") == ["CPUExecutionProvider"]
    assert onnx_providers("cuda:1")[0] == ("CUDAExecutionProvider", {"device_id": 1})


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-only error; this machine has CUDA")
def test_cuda_requested_without_cuda_is_a_one_line_error(encoder):
    with pytest.raises(DeviceError, match="CUDA is not available"):
        resolve_device("cuda")
    with pytest.raises(FastPathError, match="CUDA is not available"):
        LocalPredictor(encoder, [member(1)], device="cuda")
    with pytest.raises(TrainingError, match="CUDA is not available"):
        _tiny_training("cuda:0")
    assert LocalPredictor(encoder, [member(1)], device="auto").device == "cpu"


def _tiny_training(device):
    from ulap.training.dataset import build_examples, split_episodes

    cfg = ULAPConfig(horizon=4, action_dim=7, proprio_dim=8, num_views=2, grid=1, num_tasks=2)
    eps = []
    for t in range(2):
        for i in range(6):
            rng = np.random.default_rng(100 * t + i)
            steps = np.arange(0, 21, 2)
            eps.append({"episode_id": f"t{t}-e{i}", "task_index": t, "success": True, "frame_steps": steps,
                        "features": rng.standard_normal((len(steps), 2, 192, 1, 1)).astype(np.float16),
                        "state": rng.standard_normal((len(steps), 8)).astype(np.float32),
                        "actions": np.tanh(rng.standard_normal((20, 7))).astype(np.float32)})
    ex = build_examples(eps, horizon=4, stride=2)
    part = split_episodes({e["episode_id"]: e["task_index"] for e in eps}, seed=0)
    return train_member(ex, part, cfg, TrainConfig(epochs=2, batch_size=16, threads=1, seed=3, device=device))


@pytest.mark.skipif(torch.cuda.is_available(), reason="auto means CUDA on this machine")
def test_cpu_training_is_unchanged_by_auto_device():
    auto, cpu = _tiny_training("auto"), _tiny_training("cpu")
    assert auto.weights_sha256() == cpu.weights_sha256()
    assert auto.train_config["device"] == cpu.train_config["device"] == "cpu"
    assert [r["train_loss"] for r in auto.curves] == [r["train_loss"] for r in cpu.curves]


@CUDA
def test_cuda_training_runs_with_bf16_autocast():
    m = _tiny_training("cuda")
    assert m.train_config["device"] == "cuda" and all(np.isfinite(r["train_loss"]) for r in m.curves)
    assert all(t.device.type == "cpu" for t in m.state_dict.values())


@CUDA
@pytest.mark.parametrize("members_path", ["batched", "per-member"])
def test_cuda_local_path_matches_cpu(encoder, members_path):
    members = [member(1), member(2)]
    gpu = LocalPredictor(encoder, members, backend="torch", device="cuda", members=members_path)
    cpu = LocalPredictor(encoder, members, backend="torch", device="cpu", threads=1, members=members_path)
    assert gpu.device == "cuda" and next(encoder.module.parameters()).device.type == "cpu"
    assert LocalPredictor(encoder, members, backend="torch").device == "cuda"   # auto
    obs = _obs(CFG)
    tol = 1e-2   # cuDNN may run the encoder's convolutions in TF32 (torch's default for cuDNN)
    assert np.max(np.abs(gpu.continuous(*obs, 1) - cpu.continuous(*obs, 1))) <= tol
    assert np.max(np.abs(gpu.predict(*obs, 1)[1] - cpu.predict(*obs, 1)[1])) <= tol


@CUDA
@pytest.mark.parametrize("name", ["no_state_mlp", "no_history", "grid14"])
def test_cuda_stacked_members_match_member_by_member(name):
    c = config(name)
    ens = Ensemble([member(50 + i, c) for i in range(3)], binarize=False)
    args = ens.check_inputs(*inputs(c, 2))
    with torch.inference_mode():
        want = MembersGraph(ens.graphs)(*args)
        gpu = StackedMembers(ens.graphs).to("cuda")
        got = gpu(*[None if a is None else a.to("cuda") for a in args])
    tol = 1e-3   # cuBLAS may use TF32 for float32 matmuls
    for g, w in zip(got, want):
        assert float((g.cpu() - w).abs().max()) <= tol
