"""The ACT baseline (paper §4.2, App. B "ACT, SP-VLA, and RT-Cache comparison"): model shapes, the
paper-size parameter count, the CVAE loss, a tiny training run, the checkpoint, the condition names, the
controller in a closed loop, and (slow) the act stage and an evaluate run through the CLI."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ulap.baselines.act.conditions import ACT_BASELINES, act_condition, act_fraction
from ulap.baselines.act.controller import ACTController
from ulap.baselines.act.model import (
    ACT,
    PAPER_PARAMETERS,
    ACTConfig,
    ACTError,
    act_loss,
    paper_size_parameters,
    parameter_count,
    resnet18_trunk_parameters,
)
from ulap.baselines.act.train import ACTPolicy, ACTTrainConfig, config_for, load_act, save_act, train_act
from ulap.baselines.conditions import baseline_conditions, check_baseline
from ulap.control.rollout import run_episode
from ulap.control.schedulers import FixedScheduler
from ulap.io.observation import IMAGE, STATE, WRIST_IMAGE
from ulap.training.checkpoint import selected_row
from ulap.training.dataset import build_examples, split_episodes

REPO = Path(__file__).resolve().parents[3]
TINY = dict(dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=1,
            n_vae_encoder_layers=1, dropout=0.0)


def tiny_config(**kw) -> ACTConfig:
    return ACTConfig(**{**dict(chunk=4, action_dim=7, proprio_dim=8, num_views=2, feature_dim=6, grid=2,
                               num_tasks=3), **TINY, **kw})


def batch(c: ACTConfig, b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, c.num_views, c.feature_dim, c.grid, c.grid, generator=g), torch.randn(b, c.proprio_dim, generator=g),
            torch.arange(b) % c.num_tasks, torch.randn(b, c.chunk, c.action_dim, generator=g))


def test_shapes_and_prior_mean_at_inference():
    c = tiny_config()
    torch.manual_seed(0)
    m = ACT(c)
    f, p, t, a = batch(c)
    out, mu, log_var = m(f, p, t, a, torch.zeros(3, c.chunk, dtype=torch.bool))
    assert out.shape == (3, c.chunk, c.action_dim) and mu.shape == log_var.shape == (3, c.latent_dim)
    m.eval()
    with torch.no_grad():
        first, mu0, _ = m(f, p, t)
        again, _, _ = m(f, p, t)
        # z = 0 at inference (App. B): the posterior path with mu = 0, sigma = 0 gives the same chunk
        z_zero = m.latent_proj(torch.zeros(3, c.latent_dim))
    assert mu0 is None and torch.equal(first, again)
    assert torch.allclose(z_zero, m.latent_proj.bias.expand(3, -1))
    with pytest.raises(ACTError, match="features"):
        m(f[:, :1], p, t)
    with pytest.raises(ACTError, match="actions"):
        m(f, p, t, a[:, :2])


def test_padded_target_steps_do_not_reach_the_posterior():
    c = tiny_config()
    m = ACT(c).eval()
    f, p, t, a = batch(c)
    pad = torch.zeros(3, c.chunk, dtype=torch.bool)
    pad[:, -1] = True
    changed = a.clone()
    changed[:, -1] += 5.0
    with torch.no_grad():
        mu1, lv1 = m.encode_latent(p, a, pad)
        mu2, lv2 = m.encode_latent(p, changed, pad)
        mu3, _ = m.encode_latent(p, changed, None)
    assert torch.allclose(mu1, mu2, atol=1e-6) and torch.allclose(lv1, lv2, atol=1e-6)
    assert not torch.allclose(mu1, mu3, atol=1e-4)


def test_paper_size_parameter_count_matches_lerobot_act():
    """Width 512, LeRobot's layer counts, ResNet18 trunk (FrozenBatchNorm): the paper's 51.6M (§4.2)."""
    counts = paper_size_parameters()
    assert abs(counts["lerobot"] - PAPER_PARAMETERS) / PAPER_PARAMETERS < 1e-3, counts
    assert resnet18_trunk_parameters(frozen_bn=False) == 11_176_512     # torchvision resnet18 without its fc
    c = ACTConfig.sized("paper", chunk=100, action_dim=7, proprio_dim=8, num_views=2, feature_dim=192, grid=7,
                        num_tasks=10)
    with torch.device("meta"):
        assert parameter_count(ACT(c)) == counts["ours"]
    assert counts["ours"] < counts["lerobot"]   # the frozen encoder replaces the trained ResNet18


def test_loss_l1_masks_padding_and_kl_is_zero_at_the_prior():
    pred, target = torch.zeros(2, 4, 3), torch.ones(2, 4, 3)
    pad = torch.zeros(2, 4, dtype=torch.bool)
    zeros = torch.zeros(2, 5)
    loss, l1, kl = act_loss(pred, target, pad, zeros, zeros, 10.0)
    assert float(l1) == 1.0 and float(kl) == 0.0 and float(loss) == 1.0
    pad[:, 2:] = True
    _, l1, _ = act_loss(pred, target, pad, zeros, zeros, 10.0)
    assert float(l1) == 0.5                                # padded steps count as zero error (LeRobot)
    mu = torch.full((2, 5), 2.0)
    loss, l1, kl = act_loss(pred, target, pad, mu, zeros, 10.0)
    assert float(kl) == pytest.approx(5 * 0.5 * 4.0)      # KL(N(2, 1) || N(0, 1)) = 2 per dim, summed over 5
    assert float(loss) == pytest.approx(float(l1) + 10.0 * float(kl))
    lv = torch.full((2, 5), 1.0)
    assert float(act_loss(pred, target, pad, zeros, lv, 1.0)[2]) > 0


def toy_examples(n_eps=9, T=24, seed=0):
    """Actions that depend on the task and on the features: learnable."""
    rng = np.random.default_rng(seed)
    eps = []
    for e in range(n_eps):
        task = e % 3
        feats = rng.normal(size=(T // 2 + 1, 2, 6, 2, 2)).astype(np.float32)
        acts = np.zeros((T, 7), np.float32)
        acts[:, 0] = 0.5 * (task - 1)
        acts[:, 1] = np.repeat(feats[:, 0, 0, 0, 0], 2)[:T] * 0.3
        eps.append({"episode_id": f"t{task}/{e:02d}", "task_index": task, "success": True,
                    "frame_steps": np.arange(0, T + 1, 2), "features": feats.astype(np.float16),
                    "state": rng.normal(size=(T // 2 + 1, 8)).astype(np.float32), "actions": acts})
    return build_examples(eps, 4, 2)


def test_without_validation_episodes_the_last_epoch_is_kept_and_checked_alike():
    """A tiny chain can leave the validation split empty: the trainer keeps the last epoch and the act
    stage's check (selected_row) must agree instead of picking epoch 1 from NaN rows."""
    ex = toy_examples()
    part = split_episodes(ex.episode_task_map(), 0, (1.0, 0.0, 0.0))
    assert not part.val
    c = ACTConfig(**{**config_for("reduced", ex, 3).to_dict(), **TINY})
    trained = train_act(ex, part, c, ACTTrainConfig(epochs=3, batch_size=8, lr=2e-3, threads=1), ["a", "b", "c"])
    assert all(math.isnan(r["val_l1"]) for r in trained.curves)
    assert trained.selected_epoch == selected_row(trained.curves, "val_l1")["epoch"] == 3


def test_the_report_puts_the_trained_act_beside_the_paper_size(tmp_path):
    from ulap.report.sections import act_size_table

    ex = toy_examples()
    part = split_episodes(ex.episode_task_map(), 0, (0.6, 0.4, 0.0))
    c = ACTConfig(**{**config_for("reduced", ex, 3).to_dict(), **TINY})
    save_act(tmp_path / "act", train_act(ex, part, c, ACTTrainConfig(epochs=1, batch_size=8, threads=1), ["a", "b", "c"]))

    class Inp:
        def file(self, stage, rel):
            return tmp_path / stage / rel

    (t,) = act_size_table(Inp(), {"act": "0" * 16})
    counts = [r[1] for r in t["rows"]]
    assert counts[0] == parameter_count(ACT(c)) and counts[3] == 51_600_000
    assert counts[1:3] == [paper_size_parameters(c.action_dim, c.proprio_dim, c.num_views, 3)[k] for k in ("ours", "lerobot")]
    meta = json.loads((tmp_path / "act" / "act.json").read_text())
    (tmp_path / "act" / "act.json").write_text(json.dumps(dict(meta, parameters=meta["parameters"] + 1)))
    with pytest.raises(ValueError, match="act.json: parameters: recorded"):
        act_size_table(Inp(), {"act": "0" * 16})
    (tmp_path / "act" / "act.json").write_text(json.dumps({"format": meta["format"], "enabled": False}))
    assert act_size_table(Inp(), {"act": "0" * 16}) == []


def test_selected_row_is_the_earliest_lowest_finite_metric():
    rows = [{"epoch": 1, "m": 0.5}, {"epoch": 2, "m": float("nan")}, {"epoch": 3, "m": 0.2}, {"epoch": 4, "m": 0.2}]
    assert selected_row(rows, "m")["epoch"] == 3
    assert selected_row([{"epoch": 1, "m": float("nan")}, {"epoch": 2, "m": float("nan")}], "m")["epoch"] == 2


def test_tiny_training_lowers_the_loss_and_selects_on_validation(tmp_path):
    ex = toy_examples()
    part = split_episodes(ex.episode_task_map(), 0, (0.6, 0.4, 0.0))
    c = ACTConfig(**{**config_for("reduced", ex, 3).to_dict(), **TINY})
    tc = ACTTrainConfig(epochs=12, batch_size=8, lr=2e-3, threads=1)
    trained = train_act(ex, part, c, tc, ["a", "b", "c"])
    curves = trained.curves
    assert curves[-1]["train_l1"] < 0.7 * curves[0]["train_l1"]
    assert curves[-1]["train_kl"] < curves[0]["train_kl"]
    best = min(curves, key=lambda r: (r["val_l1"], r["epoch"]))
    assert trained.selected_epoch == best["epoch"]
    assert best["val_l1"] < curves[0]["val_l1"]
    again = train_act(ex, part, c, tc, ["a", "b", "c"])     # seeded: the same weights
    assert all(torch.equal(v, again.state_dict[k]) for k, v in trained.state_dict.items())
    # checkpoint: the loaded policy predicts what the trained model predicts (z = 0, FP32)
    save_act(tmp_path / "ck", trained)
    loaded = load_act(tmp_path / "ck")
    assert loaded.partition == part and loaded.selected_epoch == trained.selected_epoch
    pol = ACTPolicy(loaded)
    f, s = ex.features[0].astype(np.float32), ex.proprio[0]
    stats = trained.stats.arrays()
    with torch.no_grad():
        ref, _, _ = trained.build_model()(torch.from_numpy(f[None]), torch.from_numpy(
            ((s - stats["proprio_mean"]) / stats["proprio_std"])[None]), torch.tensor([0]))
    np.testing.assert_allclose(pol.predict(f, s, 0), ref[0].numpy() * stats["action_std"] + stats["action_mean"],
                               rtol=1e-6, atol=1e-6)
    with pytest.raises(ACTError, match="expected model.safetensors"):
        load_act(tmp_path / "nothing")


def test_condition_names():
    assert ACT_BASELINES == ("act_rho0.2", "act_rho0.5", "act_rho0.8", "act_rho0.9", "act_rho1.0")
    assert check_baseline("act_rho0.3") == "act_rho0.3" and act_fraction("rt_cache_L4") is None
    (cond,) = baseline_conditions(["act_rho0.5"], 16)
    assert cond == act_condition("act_rho0.5", 16)
    assert (cond.family, cond.kind, cond.rho, cond.members, cond.exec_horizon) == ("act", "fixed", "0.5", 0, 16)
    for bad, needle in (("act_rho1/2", "act_rho0.5"), ("act_rho0", "act_rho<local fraction"),
                        ("act_rhox", "act_rho<local fraction")):
        with pytest.raises(ValueError, match="evaluate.baselines") as err:
            check_baseline(bad)
        assert needle in str(err.value) and "\n" not in str(err.value)


class FakeVLA:
    class metadata:
        name, needs_images, action_dim, chunk_length = "fake", False, 7, 4
        action_low, action_high = (-1.0,) * 7, (1.0,) * 7

    def __init__(self):
        self.calls = 0

    def act(self, obs):
        self.calls += 1
        return np.full((4, 7), 0.25, np.float32)


class FakeEnv:
    def __init__(self):
        self.t, self.images = 0, []

    def get_state(self):
        return np.zeros(1)

    def observe(self, images=True):
        obs = {STATE: np.full(8, 0.1 * self.t, np.float32)}
        if images:
            obs[IMAGE] = obs[WRIST_IMAGE] = np.full((4, 4, 3), self.t, np.uint8)
        self.images.append(images)
        return obs

    def step(self, action):
        self.t += 1

    def success(self):
        return False


def test_controller_closed_loop_follows_the_fixed_schedule():
    ex = toy_examples()
    part = split_episodes(ex.episode_task_map(), 0, (0.6, 0.4, 0.0))
    c = ACTConfig(**{**config_for("reduced", ex, 3).to_dict(), **TINY})
    pol = ACTPolicy(train_act(ex, part, c, ACTTrainConfig(epochs=1, batch_size=8, threads=1), ["a", "b", "c"]))
    seen = []

    def featurize(obs):
        seen.append(int(obs[IMAGE][0, 0, 0]))
        return np.zeros((2, 6, 2, 2), np.float32)

    vla, env = FakeVLA(), FakeEnv()
    ctrl = ACTController(vla, pol, featurize, "0.5", 1, [-0.1] * 7, [0.1] * 7, (6,))
    res = run_episode(env, ctrl, max_steps=40, exec_horizon=4, history_length=4)
    sched = FixedScheduler("0.5")
    assert res.schedule == "".join(sched.next() for _ in range(10))
    assert res.vla_calls == vla.calls == 5 and res.local_calls == 5 == ctrl.counters["local_calls"]
    assert seen == [4 * i for i, s in enumerate(res.schedule) if s == "L"]   # the current views at each L decision
    local = res.actions[res.sources == "L"]
    assert np.all(np.abs(local[:, :6]) <= 0.1 + 1e-7) and set(np.unique(local[:, 6])) <= {-1.0, 1.0}   # binarized


def test_manifest_needs_act_enabled(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(TINY_MANIFEST.format(enabled="false", baselines='["act_rho0.5"]'))
    env = dict(os.environ, ULAP_ARTIFACTS=str(tmp_path / "a"), ULAP_REPORTS=str(tmp_path / "r"))
    proc = subprocess.run([sys.executable, "-m", "stages.cli", "status", "--manifest", str(path)], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "act.enabled" in proc.stderr and "act_rho0.5" in proc.stderr


TINY_MANIFEST = """
[experiment]
name = "tiny_act"
[benchmark]
tasks = ["lift"]
camera_size = 64
[initial_states]
eval_count = 2
[collect]
attempts = 4
min_success_rate = 0.5
[train]
members = 1
epochs = 1
warmup_epochs = 0
[act]
enabled = {enabled}
epochs = 2
batch_size = 16
lr = 1e-4
[evaluate]
tasks = ["lift"]
fractions = ["0.5"]
families = ["single"]
baselines = {baselines}
latency = false
recordings_per_condition = 0
[costs]
profiles = ["this_machine"]
warmup_calls = 1
blocks = 1
calls_per_block = 2
"""


@pytest.mark.slow
def test_act_stage_and_evaluate_on_a_tiny_manifest(tmp_path):
    env = dict(os.environ, ULAP_ARTIFACTS=str(tmp_path / "a"), ULAP_REPORTS=str(tmp_path / "r"))

    def cli(*args, manifest):
        proc = subprocess.run([sys.executable, "-m", "stages.cli", *args, "--manifest", str(manifest)], cwd=REPO,
                              env=env, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stderr
        return proc

    def artifact(stage, name):
        key = json.loads((tmp_path / "a" / stage / f"latest-{name}.json").read_text())["key"]
        return tmp_path / "a" / stage / key[:16]

    off = tmp_path / "off.toml"
    off.write_text(TINY_MANIFEST.format(enabled="false", baselines="[]").replace("tiny_act", "tiny_off"))
    cli("run", "act", manifest=off)
    d = artifact("act", "off")
    assert sorted(p.name for p in d.iterdir() if p.name != "manifest.json") == ["act.json"]
    assert json.loads((d / "act.json").read_text())["enabled"] is False

    on = tmp_path / "on.toml"
    on.write_text(TINY_MANIFEST.format(enabled="true", baselines='["act_rho0.5"]'))
    cli("run", "costs", manifest=on)
    d = artifact("act", "on")
    meta = json.loads((d / "act.json").read_text())
    train_info = json.loads((artifact("train", "on") / "train.json").read_text())
    assert meta["enabled"] and meta["partition"] == train_info["partitions"][0]   # ULAP's split (App. B)
    curves = (d / "curves.csv").read_text().strip().splitlines()
    assert len(curves) == 1 + 2 and 1 <= meta["selected_epoch"] <= 2
    rows = [dict(zip(*[ln.split(",") for ln in (lines[0], row)]))
            for lines in [(artifact("evaluate", "on") / "episodes.csv").read_text().splitlines()]
            for row in lines[1:]]
    act_rows = [r for r in rows if r["condition"] == "act_rho0.5"]
    assert len(act_rows) == 2 and all(int(r["local_calls"]) >= 1 and r["family"] == "act" for r in act_rows)
    measured = json.loads((artifact("costs", "on") / "measured.json").read_text())
    assert measured["act"]["mean"] > 0 and measured["act"]["n"] == 2
    priced = (artifact("costs", "on") / "comparison_costs.csv").read_text()
    assert "act_rho0.5" in priced and "paper_jepa_a6000_act" in priced
    assert "this_machine_act" in (artifact("costs", "on") / "costs_measured.csv").read_text()


def test_act_rows_are_priced_with_the_act_profile_and_listed_in_the_baselines_table():
    """App. B: ACT queries priced per call with the A6000 ACT figure; the table lists every ACT setting."""
    from ulap.analysis.comparison_costs import comparison_cost_rows
    from ulap.analysis.costs import CostProfile, DeviceCost, measured_act_profile
    from ulap.report.baselines_table import baseline_table

    def ep(cond, fam, v, n_l, rho=""):
        return {"condition": cond, "family": fam, "rho": rho, "members": 0, "delay_steps": 0, "success": 1,
                "vla_calls": v, "local_calls": n_l, "risk_evals": 0, "infra_failure": 0}

    vla = DeviceCost("vla", 0.2, 20.0)
    act = CostProfile("a", vla, DeviceCost("act", 0.025, 2.5))
    ulap = CostProfile("u", vla, DeviceCost("ulap", 0.017, 1.7, members=1))
    rows = [ep("vla_only", "vla_only", 10, 0), ep("act_rho0.5", "act", 5, 5, "0.5"),
            ep("single_rho0.5", "single", 5, 5, "0.5")]
    out = comparison_cost_rows(rows, {"ulap": ulap, "act": act})
    got = {(r["profile"], r["condition"]): r["time_per_success_s"] for r in out}
    assert got[("a", "act_rho0.5")] == pytest.approx(5 * 0.2 + 5 * 0.025) and ("u", "act_rho0.5") not in got
    summary = [{"condition": c, "family": f, "task": "ALL", "episodes": 1, "successes": 1, "success_rate": 1.0,
                "retention": 1.0, "call_reduction": 0.5 if f != "vla_only" else 0.0}
               for c, f in [("vla_only", "vla_only"), ("single_rho0.5", "single"), ("act_rho0.5", "act")]]
    table = {r["condition"]: r for r in baseline_table(summary, out)}
    assert table["act_rho0.5"]["profile"] == "a" and table["act_rho0.5"]["speedup"] == pytest.approx(2.0 / 1.125)
    prof = measured_act_profile({"vla": {"mean": 0.01}, "act": {"mean": 0.004}})
    assert prof.local_for(0).time_s == 0.004 and prof.vla.time_s == 0.01
    with pytest.raises(ValueError, match="missing 'act'"):
        measured_act_profile({"vla": {"mean": 0.01}})
