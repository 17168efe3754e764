"""ULAP architecture: the paper's parameter counts, token layout, shapes, dropout and the params CLI."""
import numpy as np
import pytest
import torch

from ulap.cli.params import cli_main
from ulap.predictor.model import (
    PRESETS,
    ULAP,
    ModelConfigError,
    ULAPConfig,
    parameter_breakdown,
    preset_config,
)

torch.set_num_threads(1)


def test_libero_jepa_parameter_count():
    # App. B VLA-JEPA: "The predictor has 1,871,815 trainable parameters"
    assert parameter_breakdown(ULAP(preset_config("libero-jepa")))["total"] == 1_871_815


def test_libero_safety_parameter_split():
    # App. B LIBERO-Safety 1,862,151; Fig. 2: trunk 1.422M / state MLP 350.8K / head 89.4K
    assert parameter_breakdown(ULAP(preset_config("libero-safety"))) == {
        "trunk": 1_421_888, "state_mlp": 350_848, "head": 89_415, "total": 1_862_151}


def test_token_counts_match_paper():
    assert preset_config("libero-jepa").num_tokens == 107          # "98 visual + nine ... give 107"
    assert preset_config("libero-groot").num_tokens == 116          # App. E.3, 7x7
    assert preset_config("libero-groot-grid1").num_tokens == 20
    assert preset_config("libero-groot-grid14").num_tokens == 410
    assert preset_config("robocasa-cosmos").num_tokens == 165       # App. B Cosmos-Policy


def test_every_preset_builds_within_paper_range():
    for name in PRESETS:
        total = parameter_breakdown(ULAP(preset_config(name)))["total"]
        assert 1.80e6 < total < 2.2e6, name  # §3: 1.86-2.12M across the paper's settings


def test_only_positions_change_with_grid():
    a, b = (parameter_breakdown(ULAP(preset_config(n))) for n in ("libero-groot", "libero-groot-grid14"))
    assert b["total"] - a["total"] == (392 - 98) * 192  # App. E.3: only the visual positional embedding


def test_preset_task_override_and_unknown_name():
    assert preset_config("embedded-default", num_tasks=5).num_tasks == 5
    with pytest.raises(ModelConfigError, match="closest: 'libero-jepa'"):
        preset_config("libero-jeap")


@pytest.mark.parametrize("grid", [1, 7, 14])
def test_forward_shapes_and_unit_embedding(grid):
    c = ULAPConfig(horizon=4, action_dim=7, proprio_dim=8, num_views=2, grid=grid, num_tasks=3)
    model = ULAP(c).eval()
    feats = torch.randn(2, 2, 192, grid, grid)
    args = (torch.randn(2, 8), torch.randn(2, 4, 7), torch.tensor([0, 2]))
    actions, emb = model(feats, *args)
    assert actions.shape == (2, 4, 7) and emb.shape == (2, 256)
    assert torch.allclose(emb.norm(dim=-1), torch.ones(2), atol=1e-5)
    tokens = feats.flatten(3).transpose(2, 3).flatten(1, 2)  # [B, V*g*g, C] token input is equivalent
    assert torch.allclose(model(tokens, *args)[0], actions, atol=1e-6)


def test_language_vector_added_to_aggregation_token():
    c = ULAPConfig(horizon=3, action_dim=7, proprio_dim=9, num_views=1, grid=1, num_tasks=1, language_dim=16)
    model = ULAP(c).eval()
    args = (torch.randn(1, 1, 192, 1, 1), torch.randn(1, 9), torch.randn(1, 3, 7), torch.zeros(1, dtype=torch.long))
    a1, _ = model(*args, torch.randn(1, 16))
    a2, _ = model(*args, torch.randn(1, 16))
    assert not torch.allclose(a1, a2)
    with pytest.raises(ModelConfigError, match="language"):
        model(*args)


def test_bad_config_and_shapes_are_one_line_errors():
    with pytest.raises(ModelConfigError, match="grid"):
        ULAPConfig(horizon=4, action_dim=7, proprio_dim=8, num_views=2, grid=5, num_tasks=1)
    model = ULAP(preset_config("libero-safety"))
    with pytest.raises(ModelConfigError, match=r"features: shape \(1, 2, 1280, 7, 7\)"):
        model(torch.zeros(1, 2, 1280, 7, 7), torch.zeros(1, 8), torch.zeros(1, 5, 7), torch.zeros(1, dtype=torch.long))
    with pytest.raises(ModelConfigError, match="history"):
        model(torch.zeros(1, 2, 192, 7, 7), torch.zeros(1, 8), torch.zeros(1, 4, 7), torch.zeros(1, dtype=torch.long))


def test_eval_is_deterministic_and_train_mode_drops():
    model = ULAP(preset_config("libero-safety"))
    args = (torch.randn(2, 2, 192, 7, 7), torch.randn(2, 8), torch.randn(2, 5, 7), torch.zeros(2, dtype=torch.long))
    model.eval()
    assert torch.equal(model(*args)[0], model(*args)[0])
    model.train()
    model.set_dropout_rng(np.random.default_rng(0))
    first = model(*args)[0]
    model.set_dropout_rng(np.random.default_rng(0))
    assert torch.equal(model(*args)[0], first)            # same mask stream -> same output
    assert not torch.equal(model(*args)[0], first)        # next masks differ


def test_fast_dropout_rate_and_scaling():
    from ulap.predictor.model import Dropping
    d = Dropping(0.15).train()
    d.rng = np.random.default_rng(1)
    x = torch.ones(200_000, requires_grad=True)
    y = d.drop(x)
    assert abs(float((y == 0).float().mean()) - 0.15) < 0.005
    assert abs(float(y.detach().mean()) - 1.0) < 0.01               # inverted dropout keeps the mean
    y.sum().backward()
    assert torch.equal(x.grad == 0, y == 0)                # gradient uses the same mask


def test_params_cli(capsys):
    assert cli_main(["--preset", "libero-safety"]) == 0
    out = capsys.readouterr().out
    for text in ("1,421,888", "350,848", "89,415", "1,862,151", "matches"):
        assert text in out
    assert cli_main(["--preset", "embedded-default", "--tasks", "4"]) == 0
    assert cli_main(["--preset", "nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: unknown ULAP preset") and "\n" not in err


def test_last_layer_computes_only_the_aggregation_token_exactly():
    torch.manual_seed(0)
    model = ULAP(preset_config("libero-jepa")).eval()
    x = torch.randn(3, preset_config("libero-jepa").num_tokens, 192)
    layer = model.trunk.layers[-1]
    with torch.no_grad():
        assert torch.allclose(layer(x, first_only=True)[:, 0], layer(x)[:, 0], atol=1e-5)


def _train_step(model, args, seed):
    model.train()
    model.set_dropout_rng(np.random.default_rng(seed))
    model.zero_grad(set_to_none=True)
    out, emb = model(*args)
    (out.square().mean() + emb.sum()).backward()
    return out.detach(), [p.grad for p in model.parameters()]


@pytest.mark.parametrize("batch, threads", [(96, 1), (7, 2)])
def test_attention_dropout_keeps_no_dropped_copy_and_gives_the_same_bits(monkeypatch, batch, threads):
    """The fused drop(p) @ v against the plain torch.matmul(drop(p), v) with the same masks: the same
    output and gradients bit for bit, and one attention-sized tensor less kept per full layer."""
    from ulap.predictor.model import Dropping

    config = ULAPConfig(horizon=16, action_dim=4, proprio_dim=39, num_views=2, grid=7, num_tasks=10, feature_dim=192)
    torch.manual_seed(0)
    model = ULAP(config)
    args = (torch.randn(batch, 2, 192, 7, 7), torch.randn(batch, 39), torch.randn(batch, 16, 4),
            torch.randint(0, 10, (batch,)))

    def saved_bytes():
        storages = {}

        def pack(t):
            storages[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            _train_step(model, args, 0)
        return sum(storages.values())

    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        fused, fused_bytes = _train_step(model, args, 0), saved_bytes()
        monkeypatch.setattr(Dropping, "drop_attend", lambda self, probs, v: torch.matmul(self.drop(probs), v))
        plain, plain_bytes = _train_step(model, args, 0), saved_bytes()
    finally:
        torch.set_num_threads(old)
    assert torch.equal(fused[0], plain[0])
    assert all(torch.equal(a, b) for a, b in zip(fused[1], plain[1]))
    tokens = config.num_tokens
    attention = batch * config.heads * tokens * tokens * 4            # one float32 [B, h, n, n]
    full_layers = config.layers - 1                                   # the last computes one query token
    assert plain_bytes - fused_bytes >= full_layers * attention


def test_mask_bits_are_the_integers_stream_whatever_the_draw_sizes():
    """The raw PCG64 path draws the values rng.integers(-2**31, 2**31, dtype=int32) would, shifted to
    uint32, across even and odd sizes (an odd draw leaves a half behind) and for other bit generators."""
    from ulap.predictor.model import _uint32_bits

    for make in (lambda: np.random.Generator(np.random.PCG64([3, 1])), lambda: np.random.Generator(np.random.MT19937(3))):
        fast, ref = make(), make()
        for n in (10, 7, 4, 6, 1, 1, 12, 2048):
            want = ref.integers(-2 ** 31, 2 ** 31, size=n, dtype=np.int32).astype(np.int64) + 2 ** 31
            got = _uint32_bits(fast, n)
            assert got.dtype == np.uint32 and np.array_equal(got.astype(np.int64), want), n


def test_chunked_drop_positions_are_the_whole_draw_across_chunk_boundaries(monkeypatch):
    """_dropped_index draws its positions a chunk at a time: the positions of the mask that thresholds
    one whole draw, at sizes below, at and across the chunk, odd sizes (through `integers`) and other
    bit generators, and it leaves the generator where the whole draw would."""
    from ulap.predictor import model

    monkeypatch.setattr(model, "_MASK_CHUNK", 4)
    k = round(0.15 * 2 ** 32)
    for make in (lambda: np.random.Generator(np.random.PCG64([5, 2])), lambda: np.random.Generator(np.random.MT19937(5))):
        fast, ref = make(), make()
        for n in (2, 8, 10, 16, 7, 18, 1, 4096):
            got = model._dropped_index(fast, n, k)
            want = np.flatnonzero(model._uint32_bits(ref, n) < np.uint32(k))
            assert got.dtype == np.int32 and np.array_equal(got, want), n
        assert fast.integers(2 ** 62) == ref.integers(2 ** 62)


def test_dropped_is_masked_fill_bit_for_bit():
    """Zeros scattered at the dropped positions after the multiply give the bits masked_fill_ gives,
    NaN, inf and -0 included, in row-major order whatever the input's layout."""
    from ulap.predictor.model import _dropped

    x = torch.tensor([1.5, -2.0, 0.0, -0.0, float("nan"), float("inf"), -3.25, 7.0] * 3)
    dropped = torch.tensor([True, False, True, False, True, False, False, True] * 3)
    want = (x * 1.25).masked_fill_(dropped, 0.0)
    got = _dropped(x, np.flatnonzero(dropped.numpy()).astype(np.int32), 1.25)
    assert torch.equal(got.view(torch.int32), want.view(torch.int32))
    assert torch.equal(x[1], torch.tensor(-2.0))                     # the input is not written
    t = x.reshape(4, 6).t()                                          # not contiguous: [6, 4], strides (1, 6)
    mask = dropped.reshape(6, 4)
    got = _dropped(t, np.flatnonzero(mask.numpy()).astype(np.int32), 1.25)
    assert got.shape == t.shape
    assert torch.equal(got.view(torch.int32), (t * 1.25).masked_fill_(mask, 0.0).view(torch.int32))
