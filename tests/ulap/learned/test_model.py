"""ulap/learned/model.py: ChunkMLP's shapes and config checks, and the size of the "base" preset next
to ULAP (the small model of the chain) and the ACT baseline's reduced preset."""
import pytest
import torch

from ulap.baselines.act.model import ACT, REDUCED_SIZE, ACTConfig, parameter_count
from ulap.learned.config import ARCHITECTURES, BASE_SIZES, BaseError, base_config
from ulap.learned.model import ChunkMLP, ChunkMLPConfig
from ulap.predictor.model import ULAP, ULAPConfig

# robosuite's shapes: chunk 48, 7-D actions, 8-D proprioception, 2 views of 192 x 7 x 7, 4 tasks
ROBOSUITE = {"chunk": 48, "action_dim": 7, "proprio_dim": 8, "num_views": 2, "feature_dim": 192, "grid": 7,
             "num_tasks": 4}


def trainable(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def test_forward_shape():
    c = ChunkMLPConfig(chunk=5, action_dim=4, proprio_dim=3, num_views=2, feature_dim=6, grid=2, num_tasks=3,
                       **ARCHITECTURES["mlp"]["tiny"])
    out = ChunkMLP(c).eval()(torch.randn(2, 2, 6, 2, 2), torch.randn(2, 3), torch.tensor([0, 2]))
    assert out.shape == (2, 5, 4) and out.dtype == torch.float32 and torch.isfinite(out).all()


def test_forward_rejects_wrong_input_shapes():
    c = ChunkMLPConfig(chunk=5, action_dim=4, proprio_dim=3, num_views=2, feature_dim=6, grid=2, num_tasks=3,
                       **ARCHITECTURES["mlp"]["tiny"])
    m = ChunkMLP(c)
    with pytest.raises(ValueError, match="features"):
        m(torch.randn(2, 2, 6, 3, 3), torch.randn(2, 3), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="proprio"):
        m(torch.randn(2, 2, 6, 2, 2), torch.randn(2, 4), torch.tensor([0, 1]))


@pytest.mark.parametrize("field, value, match", [
    ("chunk", 0, "ChunkMLPConfig.chunk: expected an integer >= 1"),
    ("hidden", 2.5, "ChunkMLPConfig.hidden"),
    ("layers", True, "ChunkMLPConfig.layers"),
    ("dropout", 1.0, "ChunkMLPConfig.dropout: expected 0 <= dropout < 1"),
    ("dropout", -0.1, "ChunkMLPConfig.dropout"),
])
def test_config_errors_are_one_line(field, value, match):
    with pytest.raises(ValueError, match=match) as e:
        ChunkMLPConfig(**{**ROBOSUITE, field: value})
    assert "\n" not in str(e.value)


def test_act_base_config_errors():
    with pytest.raises(BaseError, match="base.size"):
        base_config("huge", **ROBOSUITE)
    with pytest.raises(BaseError, match="base.chunk: expected >= 48"):
        base_config("base", **{**ROBOSUITE, "chunk": 16})
    assert base_config("tiny", **{**ROBOSUITE, "chunk": 16}).chunk == 16     # tests may use short chunks


def test_base_preset_is_larger_than_ulap_and_the_act_baseline():
    base = trainable(ChunkMLP(ChunkMLPConfig(**ROBOSUITE, **ARCHITECTURES["mlp"]["base"])))
    ulap = trainable(ULAP(ULAPConfig(horizon=ROBOSUITE["chunk"], action_dim=7, proprio_dim=8, num_views=2, grid=7,
                                     num_tasks=4, feature_dim=192)))
    act = parameter_count(ACT(ACTConfig(**ROBOSUITE, **REDUCED_SIZE)))
    act_base = parameter_count(ACT(base_config("base", **ROBOSUITE)))
    assert base > ulap and base > act, (base, ulap, act)
    assert act_base > ulap and act_base > act, (act_base, ulap, act)
    assert BASE_SIZES["base"]["dim_model"] > REDUCED_SIZE["dim_model"]
