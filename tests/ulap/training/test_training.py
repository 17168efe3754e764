"""Examples, splits, training-only statistics, the training recipe, selection and checkpoints."""
import json
import random

import numpy as np
import pytest
import torch

from ulap.predictor.model import ULAP, ULAPConfig
from ulap.training.checkpoint import load_member, save_member
from ulap.training.dataset import (
    DatasetError,
    build_examples,
    compute_stats,
    member_partitions,
    repartition,
    split_counts,
    split_episodes,
)
from ulap.training.trainer import (
    TrainConfig,
    TrainingError,
    _standardize,
    evaluate,
    lr_at,
    masked_smooth_l1,
    train_member,
)

torch.set_num_threads(1)
H = 4
CFG = ULAPConfig(horizon=H, action_dim=7, proprio_dim=8, num_views=2, grid=1, num_tasks=2)


def episode(eid, task, length=20, success=True, seed=0, grid=1, feature_dim=192):
    rng = np.random.default_rng(seed)
    steps = np.arange(0, length + 1, 2)
    return {"episode_id": eid, "task_index": task, "success": success, "frame_steps": steps,
            "features": rng.standard_normal((len(steps), 2, feature_dim, grid, grid)).astype(np.float16),
            "state": rng.standard_normal((len(steps), 8)).astype(np.float32),
            "actions": np.tanh(rng.standard_normal((length, 7))).astype(np.float32)}


def episodes(n_per_task=10, tasks=2, **kw):
    return [episode(f"t{t}-e{i}", t, seed=100 * t + i, **kw) for t in range(tasks) for i in range(n_per_task)]


def test_examples_pair_history_and_next_chunk():
    ep = episode("a", 0, length=20)
    ex = build_examples([ep, episode("b", 1, success=False)], horizon=H, stride=4)
    assert ex.episode_ids == ["a"]                                   # unsuccessful episode skipped
    assert list(ex.step) == [4, 8, 12, 16]                           # stride 4, t >= H, t < T
    i = 1                                                            # t = 8, frame index 4
    assert np.array_equal(ex.history[i], ep["actions"][4:8])
    assert np.array_equal(ex.target[i], ep["actions"][8:12])
    assert np.array_equal(ex.proprio[i], ep["state"][4])
    assert np.array_equal(ex.features[i], ep["features"][4])
    assert ex.features.dtype == np.float16
    last = 3                                                         # t = 16: steps 16..19 valid
    assert ex.mask[last].all()
    ex2 = build_examples([episode("a", 0, length=18)], horizon=H, stride=4)
    assert list(ex2.mask[-1]) == [True, True, False, False]          # tail masked, last action repeated
    assert np.array_equal(ex2.target[-1, 2], ex2.target[-1, 1])
    assert list(build_examples([episode("a", 0, length=18)], H, 4, tail="drop").step) == [4, 8, 12]


def test_pad_history_zero_pads_early_frames():
    ep = episode("a", 0)
    ex = build_examples([ep], horizon=H, stride=2, pad_history=True)
    assert ex.step[0] == 0 and not ex.history[0].any()
    row = list(ex.step).index(2)
    assert not ex.history[row, :2].any() and np.array_equal(ex.history[row, 2:], ep["actions"][:2])


def test_bad_episode_is_one_line_error():
    ep = episode("a", 0)
    ep["state"] = ep["state"][:-1]
    with pytest.raises(DatasetError, match="episode 'a'"):
        build_examples([ep], H)
    with pytest.raises(DatasetError, match="missing field 'actions'"):
        build_examples([{k: v for k, v in episode("b", 0).items() if k != "actions"}], H)


def test_split_70_15_15_within_each_task_and_order_independent():
    tasks = {f"t{t}-e{i}": t for t in range(3) for i in range(20)}
    part = split_episodes(tasks, seed=7)
    for t in range(3):
        counts = [sum(tasks[e] == t for e in s) for s in (part.train, part.val, part.test)]
        assert counts == [14, 3, 3]
    assert not (set(part.train) & set(part.val) or set(part.train) & set(part.test) or set(part.val) & set(part.test))
    shuffled = list(tasks.items())
    random.Random(0).shuffle(shuffled)
    assert split_episodes(dict(shuffled), seed=7) == part
    assert split_episodes(tasks, seed=8) != part
    assert split_counts(1) == (1, 0, 0) and split_counts(4) == (2, 1, 1)


def test_member_repartition_keeps_counts_and_test():
    tasks = {f"t{t}-e{i}": t for t in range(2) for i in range(20)}
    base, other = member_partitions(tasks, split_seed=0, member_seeds=[0, 20260923])
    assert other.test == base.test and other.val != base.val
    for t in range(2):
        assert sum(tasks[e] == t for e in other.val) == sum(tasks[e] == t for e in base.val)
    assert sorted(other.train + other.val) == sorted(base.train + base.val)
    assert repartition(base, tasks, 5) == repartition(base, tasks, 5)


def test_stats_use_the_training_partition_only():
    eps = episodes(10)
    ex = build_examples(eps, H, 2)
    part = split_episodes(ex.episode_task_map(), 0)
    stats = compute_stats(ex, part.train)
    changed = [dict(e, actions=e["actions"] * 0 + 5.0, state=e["state"] + 9.0) if e["episode_id"] in part.val else e
               for e in eps]
    assert compute_stats(build_examples(changed, H, 2), part.train) == stats
    rows = ex.rows(part.train)
    assert np.allclose(stats.action_mean, ex.target[rows][ex.mask[rows]].mean(0), atol=1e-5)


def test_lr_warmup_then_cosine():
    assert lr_at(0, 100, 10, 1.0) == pytest.approx(0.1)
    assert lr_at(9, 100, 10, 1.0) == pytest.approx(1.0)
    assert lr_at(55, 100, 10, 1.0) == pytest.approx(0.5)
    assert lr_at(99, 100, 10, 1.0) < 0.001
    assert TrainConfig(epochs=120).resolved_warmup() == 8 and TrainConfig(epochs=15).resolved_warmup() == 1


def test_overfits_a_tiny_batch():
    # Capacity check of the exact architecture (dropout off so regularization noise does not mask it).
    torch.manual_seed(0)
    c = ULAPConfig(horizon=5, action_dim=7, proprio_dim=8, num_views=2, grid=7, num_tasks=1, dropout=0.0)
    model = ULAP(c)
    g = torch.Generator().manual_seed(1)
    x = (torch.randn(8, 2, 192, 7, 7, generator=g), torch.randn(8, 8, generator=g),
         torch.randn(8, 5, 7, generator=g), torch.zeros(8, dtype=torch.long))
    y, mask = torch.randn(8, 5, 7, generator=g), torch.ones(8, 5, dtype=torch.bool)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    with torch.no_grad():
        before = float(masked_smooth_l1(model(*x)[0], y, mask, 1.0))
    for _ in range(80):
        loss = masked_smooth_l1(model(*x)[0], y, mask, 1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = float(masked_smooth_l1(model.eval()(*x)[0], y, mask, 1.0))
    assert before / after >= 100


@pytest.fixture(scope="module")
def data():
    ex = build_examples(episodes(8), H, 2)
    return ex, split_episodes(ex.episode_task_map(), 0)


@pytest.fixture(scope="module")
def trained(data):
    ex, part = data
    tc = TrainConfig(epochs=4, batch_size=32, seed=3, threads=1)
    return train_member(ex, part, CFG, tc), train_member(ex, part, CFG, tc)


def test_training_is_deterministic(trained):
    a, b = trained
    assert a.selected_epoch == b.selected_epoch
    assert a.weights_sha256() == b.weights_sha256()
    assert [r["train_loss"] for r in a.curves] == [r["train_loss"] for r in b.curves]


def test_selection_by_validation_macro_rmse_without_refit(data, trained):
    ex, part = data
    member = trained[0]
    macro = [r["val_macro_rmse"] for r in member.curves]
    assert member.selected_epoch == int(np.argmin(macro)) + 1
    rows = ex.rows(part.val)
    _, again, per_task = evaluate(member.build_model(), ex, rows, _standardize(ex, rows, member.stats), 1.0, 64)
    assert again == pytest.approx(macro[member.selected_epoch - 1], rel=1e-5)
    assert again == pytest.approx(np.mean(list(per_task.values())))
    assert set(member.curves[0]) >= {"epoch", "train_loss", "val_loss", "val_macro_rmse", "lr"}


def test_other_seed_gives_other_weights(data, trained):
    ex, part = data
    other = train_member(ex, part, CFG, TrainConfig(epochs=1, batch_size=32, seed=4, threads=1))
    assert other.weights_sha256() != trained[0].weights_sha256()


def test_save_load_round_trip_and_bad_checkpoints(tmp_path, trained):
    member = trained[0]
    d = save_member(tmp_path / "m0", member)
    loaded = load_member(d, expected=CFG)
    assert loaded.weights_sha256() == member.weights_sha256() and loaded.stats == member.stats
    assert loaded.selected_epoch == member.selected_epoch and loaded.partition == member.partition
    assert (d / "curves.csv").read_text().startswith("epoch,train_loss,val_loss,val_macro_rmse,lr")
    wide = ULAPConfig(**{**CFG.to_dict(), "feature_dim": 1280})
    with pytest.raises(TrainingError, match="feature width mismatch"):
        load_member(d, expected=wide)
    meta = json.loads((d / "member.json").read_text())
    (d / "member.json").write_text(json.dumps({**meta, "stats": None}))
    with pytest.raises(TrainingError, match="normalization statistics missing"):
        load_member(d)
    (d / "member.json").write_text(json.dumps({**meta, "config": {**meta["config"], "horizon": 5}}))
    with pytest.raises(TrainingError, match=r"tensor .* has shape"):
        load_member(d)
    with pytest.raises(TrainingError, match="missing member.json"):
        load_member(tmp_path / "nothing")


def test_feature_width_mismatch_in_training(data):
    ex, part = data
    wide = ULAPConfig(**{**CFG.to_dict(), "feature_dim": 1280})
    with pytest.raises(TrainingError, match="feature width mismatch"):
        train_member(ex, part, wide, TrainConfig(epochs=1))


def test_micro_batches_accumulate_the_batch_gradient(data):
    """Without dropout, slices of 3 and of 1 give the one-pass batch's loss and gradients up to float
    rounding; a slice as large as the batch is the one-pass path itself, bit for bit."""
    from ulap.training.trainer import _batch_backward

    ex, part = data
    rows = ex.rows(part.train)[:10]
    train = _standardize(ex, rows, compute_stats(ex, part.train))
    feats = torch.from_numpy(ex.features[rows]).float()
    sl = np.arange(len(rows))
    model = ULAP(ULAPConfig(horizon=H, action_dim=7, proprio_dim=8, num_views=2, grid=1, num_tasks=2, dropout=0.0))

    def run(micro):
        model.zero_grad(set_to_none=True)
        loss = _batch_backward(model, feats, train, sl, TrainConfig(micro_batch=micro), "cpu", False)
        return loss.item(), [p.grad.clone() for p in model.parameters()]

    whole, grads = run(None)
    same_loss, same_grads = run(len(rows))
    assert same_loss == whole and all(torch.equal(a, b) for a, b in zip(same_grads, grads))
    for micro in (3, 1):
        loss, parts = run(micro)
        assert loss == pytest.approx(whole, rel=1e-6)
        assert all(torch.allclose(a, b, rtol=1e-4, atol=1e-7) for a, b in zip(parts, grads)), micro


def test_micro_batch_is_recorded_only_when_set(data):
    ex, part = data
    one_pass = train_member(ex, part, CFG, TrainConfig(epochs=1, batch_size=32, seed=3, threads=1))
    sliced = train_member(ex, part, CFG, TrainConfig(epochs=1, batch_size=32, seed=3, threads=1, micro_batch=8))
    assert "micro_batch" not in one_pass.train_config and sliced.train_config["micro_batch"] == 8
    assert np.isfinite(sliced.curves[0]["val_macro_rmse"])
    with pytest.raises(TrainingError, match="micro_batch must be >= 1"):
        train_member(ex, part, CFG, TrainConfig(epochs=1, micro_batch=0))


def test_cpu_bf16_autocasts_the_training_passes_and_is_recorded_only_when_set(data):
    """train.cpu_bf16: the forward passes run under bf16 autocast on the CPU (the model's linear layers
    see bfloat16), dropout included; a member records the option only when it is set."""
    from ulap.training.trainer import _batch_backward

    ex, part = data
    rows = ex.rows(part.train)[:10]
    train = _standardize(ex, rows, compute_stats(ex, part.train))
    feats = torch.from_numpy(ex.features[rows]).float()
    model = ULAP(ULAPConfig(horizon=H, action_dim=7, proprio_dim=8, num_views=2, grid=1, num_tasks=2, dropout=0.15))
    model.set_dropout_rng(np.random.Generator(np.random.PCG64([0, 1])))
    seen = []
    hooks = [m.register_forward_hook(lambda m, i, o: seen.append(o.dtype)) for m in model.modules()
             if isinstance(m, torch.nn.Linear)]
    loss = _batch_backward(model, feats, train, np.arange(len(rows)), TrainConfig(cpu_bf16=True), "cpu", True)
    for h in hooks:
        h.remove()
    assert seen and set(seen) == {torch.bfloat16} and torch.isfinite(loss)
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in model.parameters() if p.requires_grad)
    plain = train_member(ex, part, CFG, TrainConfig(epochs=1, batch_size=32, seed=3, threads=1))
    bf16 = train_member(ex, part, CFG, TrainConfig(epochs=1, batch_size=32, seed=3, threads=1, cpu_bf16=True))
    assert "cpu_bf16" not in plain.train_config and bf16.train_config["cpu_bf16"] is True
    assert np.isfinite(bf16.curves[0]["val_macro_rmse"])
    assert bf16.curves[0]["train_loss"] != plain.curves[0]["train_loss"]


def test_dropout_in_bfloat16_zeroes_the_same_positions():
    from ulap.predictor.model import _dropped

    x = torch.randn(4, 6, 5).to(torch.bfloat16)
    index = np.array([0, 7, 33, 119], dtype=np.int32)
    want = (x * 2.0).reshape(-1)
    want[torch.from_numpy(index).long()] = 0
    assert torch.equal(_dropped(x, index, 2.0).reshape(-1), want)
