"""ulap/learned/train.py: behaviour cloning of tiny bases ("mlp" and "act") on fake demonstrations,
validation selection, determinism, the checkpoint round trip and one-line errors on bad checkpoints."""
import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from ulap.learned.config import BaseError
from ulap.learned.train import (FORMAT, META, MODEL_DIR, WEIGHTS, inference_net, load_base, read_meta, save_base,
                                train_base)

from .support import CHUNK, ENCODER, SETTINGS, TASKS, fake_examples, trained_dir

pytestmark = pytest.mark.slow


def inputs(n=3, seed=1):
    rng = np.random.default_rng(seed)
    return [(rng.normal(size=(2, 192, 1, 1)).astype(np.float32), rng.normal(size=8).astype(np.float32), i % 2)
            for i in range(n)]


@pytest.fixture(params=["mlp", "act"])
def checkpoint(request):
    return request.getfixturevalue(f"{request.param}_checkpoint")


def test_trained_base_shapes_and_validation_selection(checkpoint):
    directory, trained = checkpoint
    assert trained.chunk == CHUNK and trained.tasks == TASKS
    assert [r["epoch"] for r in trained.curves] == list(range(1, SETTINGS.epochs + 1))
    val = [r["val_l1"] for r in trained.curves]
    assert all(np.isfinite(val)) and trained.partition.val
    assert trained.selected_epoch == int(np.argmin(val)) + 1           # the lowest validation L1 is kept
    assert not set(trained.partition.train) & set(trained.partition.val) and not trained.partition.test
    meta = read_meta(directory)
    assert meta["format"] == FORMAT and meta["architecture"] == trained.architecture and meta["chunk"] == CHUNK
    assert meta["encoder"] == ENCODER and meta["benchmark"] == "robosuite" and meta["parameters"] > 0
    assert meta["selected_epoch"] == trained.selected_epoch


def test_round_trip_gives_identical_predictions(checkpoint):
    directory, trained = checkpoint
    loaded = load_base(directory)
    assert loaded.trained.architecture == trained.architecture and loaded.tasks == TASKS
    assert (loaded.encoder, loaded.grid, loaded.backend) == ("efficientnet-lite0", 1, "torch")
    before, after = inference_net(trained), inference_net(loaded.trained)
    for feats, state, task in inputs():
        a, b = before.predict(feats, state, task), after.predict(feats, state, task)
        assert a.shape == (CHUNK, 7) and a.dtype == np.float32 and np.array_equal(a, b)


def test_selected_state_is_the_saved_one(mlp_checkpoint):
    directory, trained = mlp_checkpoint
    saved = load_file(str(directory / WEIGHTS))
    assert sorted(saved) == sorted(trained.state_dict)
    assert all(torch.equal(saved[k], trained.state_dict[k]) for k in saved)


@pytest.mark.parametrize("architecture", ["mlp", "act"])
def test_same_seed_same_weights(tmp_path, architecture):
    ex = fake_examples(horizon=8, per_task=3, steps=24)
    settings = SETTINGS.__class__(**{**SETTINGS.to_dict(), "epochs": 2})
    runs = [trained_dir(tmp_path / str(k), architecture, ex, settings) for k in range(2)]
    weights = (lambda d: d / WEIGHTS) if architecture == "mlp" else (lambda d: d / MODEL_DIR / "model.safetensors")
    assert weights(runs[0][0]).read_bytes() == weights(runs[1][0]).read_bytes()
    assert (runs[0][0] / META).read_bytes() == (runs[1][0] / META).read_bytes()
    other = train_base(ex, architecture, "tiny", SETTINGS.__class__(**{**settings.to_dict(), "seed": 1}), TASKS)
    assert any(not torch.equal(other.state_dict[k], runs[0][1].state_dict[k]) for k in other.state_dict)


def test_train_errors():
    ex = fake_examples(horizon=8, per_task=2, steps=16)
    with pytest.raises(BaseError, match="base.architecture"):
        train_base(ex, "transformer", "tiny", SETTINGS, TASKS)
    with pytest.raises(BaseError, match="epochs"):
        train_base(ex, "mlp", "tiny", SETTINGS.__class__(epochs=0), TASKS)


# ---- bad checkpoints: one-line BaseError naming the file and the field ----------------------------
def broken(src, tmp_path, edit):
    d = tmp_path / "ckpt"
    shutil.copytree(src, d)
    edit(d)
    return d


def edit_meta(**changes):
    def edit(d):
        meta = json.loads((d / META).read_text())
        for k, v in changes.items():
            if v is None:
                meta.pop(k)
            else:
                meta[k] = v(meta[k]) if callable(v) else v
        (d / META).write_text(json.dumps(meta))
    return edit


def wrong_shape(d):
    w = load_file(str(d / WEIGHTS))
    key = sorted(k for k in w if k.endswith("weight") and w[k].ndim == 2)[0]
    w[key] = torch.zeros(w[key].shape[0] + 1, w[key].shape[1])
    save_file(w, str(d / WEIGHTS))


MLP_CASES = [
    ("missing base.json", lambda d: (d / META).unlink(), META, "missing"),
    ("not JSON", lambda d: (d / META).write_text("{"), META, "not JSON"),
    ("wrong format", edit_meta(format="ulap.act.v1"), META, "format: expected"),
    ("no format", edit_meta(format=None), META, "format: expected"),
    ("wrong architecture", edit_meta(architecture="cnn"), META, "architecture: expected one of"),
    ("config field", edit_meta(config=lambda c: {**c, "hidden": 0}), META, "config: ChunkMLPConfig.hidden"),
    ("config unknown field", edit_meta(config=lambda c: {**c, "width": 3}), META, "config:"),
    ("config mismatch", edit_meta(config=lambda c: {**c, "hidden": c["hidden"] * 2}), WEIGHTS,
     "weights do not fit"),
    ("chunk mismatch", edit_meta(chunk=16), META, "chunk / tasks"),
    ("tasks mismatch", edit_meta(tasks=["lift"]), META, "tasks: 1 listed, the network embeds 2"),
    ("stats", edit_meta(stats=None), META, "stats"),
    ("encoder", edit_meta(encoder={"encoder": "efficientnet-lite0"}), META, "encoder: expected"),
    ("disabled", edit_meta(enabled=False), META, "enabled: expected true"),
    ("weights missing", lambda d: (d / WEIGHTS).unlink(), WEIGHTS, "missing"),
    ("weights wrong shape", wrong_shape, WEIGHTS, "weights do not fit .* .size mismatch"),
]


@pytest.mark.parametrize("case, edit, file, match", MLP_CASES, ids=[c[0] for c in MLP_CASES])
def test_bad_mlp_checkpoint_is_one_line_error(mlp_checkpoint, tmp_path, case, edit, file, match):
    d = broken(mlp_checkpoint[0], tmp_path, edit)
    with pytest.raises(BaseError, match=match) as e:
        load_base(d)
    msg = str(e.value)
    assert "\n" not in msg and str(d / file) in msg, msg


def act_wrong_shape(d):
    path = d / MODEL_DIR / "model.safetensors"
    w = load_file(str(path))
    key = sorted(k for k in w if w[k].ndim == 2)[0]
    w[key] = torch.zeros(w[key].shape[0] + 1, w[key].shape[1])
    save_file(w, str(path))


ACT_CASES = [
    ("weights missing", lambda d: (d / MODEL_DIR / "model.safetensors").unlink(), MODEL_DIR, "expected"),
    ("weights wrong shape", act_wrong_shape, MODEL_DIR, "weights do not fit its config .size mismatch"),
    ("model dir missing", lambda d: shutil.rmtree(d / MODEL_DIR), MODEL_DIR, "expected"),
    ("architecture", edit_meta(architecture="mlp"), META, "config"),
]


@pytest.mark.parametrize("case, edit, file, match", ACT_CASES, ids=[c[0] for c in ACT_CASES])
def test_bad_act_checkpoint_is_one_line_error(act_checkpoint, tmp_path, case, edit, file, match):
    d = broken(act_checkpoint[0], tmp_path, edit)
    with pytest.raises(BaseError, match=match) as e:
        load_base(d)
    msg = str(e.value)
    assert "\n" not in msg and str(d / file) in msg, msg


def test_save_base_requires_the_encoder_fields(mlp_checkpoint, tmp_path):
    with pytest.raises(KeyError):
        save_base(tmp_path, mlp_checkpoint[1], encoder={"encoder": "x"}, benchmark="robosuite")
