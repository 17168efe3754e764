"""SP-VLA and RT-Cache as closed-loop evaluate conditions (paper §4.2, App. B): runner option for
whole-chunk execution, conditions and manifest names, the RT-Cache memory (training split only),
comparison costs and the report table; slow tests run the real simulator."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import save_file

from ulap.analysis.comparison_costs import comparison_cost_rows
from ulap.analysis.costs import CostProfile, CostTableError, DeviceCost
from ulap.baselines.conditions import (
    BASELINES,
    baseline_conditions,
    build_memory,
    check_baseline,
    load_memory,
    primary_featurizer,
    primary_keys,
    save_memory,
)
from ulap.baselines.rt_cache import RTCacheController
from ulap.control.rollout import run_episode
from ulap.io.observation import IMAGE
from ulap.report.baselines_table import baseline_table

REPO = Path(__file__).resolve().parents[3]


class FakeEnv:
    def __init__(self):
        self.t, self.executed = 0, []

    def get_state(self):
        return np.array([self.t], dtype=np.float64)

    def observe(self, images=True):
        obs = {"state": np.full(8, self.t, np.float32), "task": "lift"}
        if images:
            obs[IMAGE] = obs["eye_in_hand_image"] = np.full((4, 4, 3), self.t, np.uint8)
        return obs

    def step(self, action):
        self.executed.append(float(action[0]))
        self.t += 1

    def success(self):
        return False


class Lengths:
    """Decision d returns a chunk of lengths[d % len] rows valued 100 d + j, source 'V' if the length > 1."""

    def __init__(self, lengths):
        self.lengths, self.calls = lengths, []

    def needs_images(self, decision):
        return False

    def decide(self, decision, obs, history):
        self.calls.append((decision, int(obs["state"][0]), history.shape))
        n = self.lengths[decision % len(self.lengths)]
        chunk = np.zeros((n, 7), np.float32)
        chunk[:, 0] = 100 * decision + np.arange(n)
        return chunk, "V" if n > 1 else "L"


def test_run_episode_executes_whole_chunks_when_exec_horizon_is_none():
    env, ctl = FakeEnv(), Lengths([4, 1, 1])
    r = run_episode(env, ctl, max_steps=9, exec_horizon=None, history_length=6)
    assert r.schedule == "VLLV" and (r.vla_calls, r.local_calls, r.decisions) == (2, 2, 4)
    assert env.executed == [0, 1, 2, 3, 100, 200, 300, 301, 302]   # every returned row, then the next decision
    assert r.boundaries.tolist() == [0, 4, 5, 6] and "".join(r.sources) == "VVVVLLVVV"
    assert [c[1] for c in ctl.calls] == [0, 4, 5, 6] and ctl.calls[0][2] == (6, 7)


def test_run_episode_whole_chunk_errors():
    with pytest.raises(ValueError, match="needs an explicit history_length"):
        run_episode(FakeEnv(), Lengths([4]), max_steps=4, exec_horizon=None)
    with pytest.raises(ValueError, match=r"vla_delay_steps > 0 needs a fixed exec_horizon"):
        run_episode(FakeEnv(), Lengths([2]), max_steps=4, exec_horizon=None, history_length=2, vla_delay_steps=2)
    with pytest.raises(ValueError, match="exec_horizon must be an integer >= 1 or None"):
        run_episode(FakeEnv(), Lengths([4]), max_steps=4, exec_horizon=0)


def test_conditions_and_names():
    conds = baseline_conditions(BASELINES, 16)
    assert [c.family for c in conds] == ["sp_vla"] * 3 + ["rt_cache"] * 5 + ["act"] * 5
    assert [c.exec_horizon for c in conds] == [16, 16, 16, 4, 6, 8, 12, 16] + [16] * 5
    assert all(c.members == 0 and c.rho == "" and c.delay_steps == 0 for c in conds if c.family != "act")
    assert [c.rho for c in conds if c.family == "act"] == ["0.2", "0.5", "0.8", "0.9", "1.0"]   # App. B
    with pytest.raises(ValueError, match="unknown baseline 'rt_cache_L7'; closest: 'rt_cache_L"):
        check_baseline("rt_cache_L7")


@pytest.mark.parametrize("entry,needle", [('"sp_vla_x16"', "closest: 'sp_vla_x"),
                                          ('"rt_cache_L8", "rt_cache_L8"', "duplicate")])
def test_bad_baseline_in_manifest_is_one_line(entry, needle, tmp_path):
    text = (REPO / "manifests" / "smoke.toml").read_text()
    text = text.replace('baselines = ["sp_vla_official", "sp_vla_x8", "rt_cache_L8", "act_rho0.5"]', f"baselines = [{entry}]")
    assert entry in text
    path = tmp_path / "bad.toml"
    path.write_text(text)
    env = dict(os.environ, ULAP_ARTIFACTS=str(tmp_path / "a"), ULAP_REPORTS=str(tmp_path / "r"))
    proc = subprocess.run([sys.executable, "-m", "stages.cli", "status", "--manifest", str(path)], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "evaluate.baselines" in lines[0] and needle in lines[0], \
        proc.stderr


def _episode(directory, name, key_value, action_value, frames=3, steps=10, rng=None):
    """A fake encode-stage episode: primary features constant per frame (+ noise), wrist view random."""
    rng = rng or np.random.default_rng(0)
    feats = rng.normal(size=(frames, 2, 6, 2, 2)).astype(np.float16)
    feats[:, 0] = (np.asarray(key_value, np.float32)[None, :, None, None]
                   + 0.01 * rng.normal(size=(frames, 6, 2, 2))).astype(np.float16)
    actions = np.full((steps, 7), action_value, np.float32)
    rel = name.replace("/", "_") + ".safetensors"
    save_file({"features": feats, "frame_steps": np.arange(frames, dtype=np.int64) * 3,
               "actions": actions, "state": np.zeros((frames, 8), np.float32)}, str(directory / rel))
    return {"task": "lift", "init_id": name, "file": rel}


class KeyEncoder:
    """Stands in for the frozen encoder: every image encodes to the same [1, C, 2, 2] features."""

    def __init__(self, key):
        self.key = np.asarray(key, np.float32)

    def encode(self, images):
        return np.broadcast_to(self.key[None, :, None, None], (len(images), len(self.key), 2, 2)).copy()


def test_rt_cache_memory_uses_training_split_only(tmp_path):
    basis = np.eye(6, dtype=np.float32)
    rows = [_episode(tmp_path, f"lift/train/{i:04d}", basis[i] + 0.2, 0.1 * (i + 1)) for i in range(3)]
    rows.append(_episode(tmp_path, "lift/train/0099", basis[5], 0.9))   # held out (e.g. the test split)
    train_ids = [r["init_id"] for r in rows[:3]]
    cache, episodes = build_memory(tmp_path, rows, train_ids, ["lift"])
    assert episodes == {"lift": train_ids} and cache.keys["lift"].shape == (9, 6)
    out = save_memory(cache, episodes, tmp_path / "mem")
    meta = json.loads((out / "memory.json").read_text())
    assert meta["episodes"] == {"lift": train_ids} and meta["frames"] == {"lift": 9}
    memory = load_memory(out)
    np.testing.assert_array_equal(memory.keys["lift"], cache.keys["lift"])
    # the query is exactly a held-out frame: retrieval still only returns training-split chunks
    ctrl = RTCacheController(memory, 8, primary_featurizer(KeyEncoder(basis[5])))
    chunk, source = ctrl.decide(0, {IMAGE: np.zeros((4, 4, 3), np.uint8), "task": "lift"})
    assert source == "L" and chunk.shape == (8, 7)
    # held out in memory, its three identical frames would lead the top 5 (mean >= 0.58)
    arm = chunk[:, :6]
    assert np.all((arm >= 0.1 - 1e-6) & (arm <= 0.3 + 1e-6)), chunk
    assert np.all(chunk[:, 6] == 1.0)   # averaged gripper (0.1-0.3 >= 0) binarized to +1 (App. B)
    with pytest.raises(ValueError, match=r"no training-split successful episodes for task\(s\) \['stack'\]"):
        build_memory(tmp_path, rows, train_ids, ["lift", "stack"])


def test_query_identical_to_a_stored_frame_comes_first(tmp_path):
    rows = [_episode(tmp_path, f"e{i}", np.eye(6)[i], 0.1 * i, rng=np.random.default_rng(i)) for i in range(3)]
    cache, _ = build_memory(tmp_path, rows, ["e0", "e1", "e2"], ["lift"])
    from safetensors.numpy import load_file

    stored = primary_keys(load_file(str(tmp_path / "e1.safetensors"))["features"][:, 0])[2]
    idx, sims = cache.neighbours("lift", stored)
    assert idx[0] == 3 + 2 and sims[0] == pytest.approx(1.0)


def _prof(name, local_per="call", vla="vla"):
    return CostProfile(name, DeviceCost(vla, 0.2, 20.0), DeviceCost(f"{name}_local", 0.01 if local_per == "call"
                                                                      else 0.0002, 1.0, local_per))


def _ep(cond, family, success, v, l, init="a", members=None):
    members = {"single": 1, "ensemble": 2}.get(family, 0) if members is None else members
    return {"condition": cond, "family": family, "rho": "", "success": str(success), "vla_calls": str(v),
            "local_calls": str(l), "task": "lift", "init_id": init, "infra_failure": "0", "delay_steps": "",
            "members": str(members), "risk_evals": "0"}


def test_comparison_costs_price_each_local_path_with_its_profile():
    rows = [_ep("vla_only", "vla_only", 1, 10, 0), _ep("single_rho0.5", "single", 1, 5, 5),
            _ep("sp_vla_x8", "sp_vla", 1, 6, 40), _ep("rt_cache_L8", "rt_cache", 1, 0, 15),
            _ep("ensemble_rho0.5", "ensemble", 1, 5, 5)]   # no ensemble figure in "u": left unpriced
    out = comparison_cost_rows(rows, {"ulap": _prof("u"), "sp_vla": _prof("s", "action")})
    got = {(r["profile"], r["condition"]): r["time_per_success_s"] for r in out}
    assert got == {("u", "vla_only"): 2.0, ("u", "single_rho0.5"): pytest.approx(1.05),
                   ("s", "vla_only"): 2.0, ("s", "sp_vla_x8"): pytest.approx(1.2 + 0.008)}
    with pytest.raises(CostTableError, match="per call, expected per action"):
        comparison_cost_rows(rows, {"sp_vla": _prof("s")})
    with pytest.raises(CostTableError, match="different VLA devices"):
        comparison_cost_rows(rows, {"ulap": _prof("u"), "sp_vla": _prof("s", "action", vla="other")})
    summary = [{"condition": c, "family": f, "task": "ALL", "episodes": 1, "successes": 1, "success_rate": 1.0,
                "retention": 1.0, "call_reduction": cr} for c, f, cr in
               [("vla_only", "vla_only", 0.0), ("single_rho0.5", "single", 0.5), ("single_rho0.2", "single", 0.2),
                ("sp_vla_x8", "sp_vla", 0.4), ("rt_cache_L8", "rt_cache", 1.0)]]
    table = {r["condition"]: r for r in baseline_table(summary, out)}
    assert list(table) == ["vla_only", "single_rho0.5", "sp_vla_x8", "rt_cache_L8"]
    assert table["sp_vla_x8"]["speedup"] == pytest.approx(2.0 / 1.208) and table["sp_vla_x8"]["profile"] == "s"
    assert table["rt_cache_L8"]["time_per_success_s"] == "" and table["vla_only"]["speedup"] == pytest.approx(1.0)


def _items(conds, records, **extra):
    from ulap.jobs.evaluate import Condition

    return [dict({"condition": c.to_dict() if isinstance(c, Condition) else c, "init": rec, "camera_size": 64,
                  "chunk_length": 16, "stride": 4, "policy": "teacher", "train_dir": "", "backend": "torch",
                  "threads": 1, "task_index": 0, "save_episode": False}, **extra) for c in conds for rec in records]


@pytest.mark.slow
def test_sp_vla_rows_pass_the_summary_checks():
    import torch

    from ulap.analysis.summary import check_evaluation, summarize
    from ulap.jobs.evaluate import Condition, evaluate_episode
    from ulap.sim.initial_states import make_initial_states

    torch.set_num_threads(1)
    records = make_initial_states("lift", "eval", 2, 2000)
    conds = [Condition("vla_only", "vla_only", "vla_only", 16)] + baseline_conditions(["sp_vla_official",
                                                                                        "sp_vla_x32"], 16)
    cal = {"v_min": 0.05, "v_max": 1.0}   # a frozen calibration, as the evaluate stage passes it (App. B)
    outs = [evaluate_episode(it) for it in _items(conds, records, sp_vla_calibration=cal)]
    rows = [o["row"] for o in outs]
    for o in outs:  # timing.csv counts the same calls as the row
        assert (o["timing"]["vla_calls"], o["timing"]["local_calls"]) == (o["row"]["vla_calls"], o["row"]["local_calls"])
    for r in rows:
        if r["family"] == "sp_vla":
            assert r["steps"] <= 16 * r["vla_calls"] + r["local_calls"]
            assert r["steps"] > 16 * (r["vla_calls"] - 1) + r["local_calls"]  # every V chunk but the last ran whole
    assert sum(r["local_calls"] for r in rows if r["condition"] == "sp_vla_x32") > 0
    names = [c.name for c in conds]
    fails = check_evaluation(rows, summarize(rows), ["lift"], 2, expected_conditions=names)
    assert fails == []


@pytest.mark.slow
def test_rt_cache_worker_executes_only_memory_chunks(tmp_path):
    """The worker retrieves from the memory passed by path: every executed action is a stored one."""
    import torch

    from ulap.baselines.rt_cache import RTCache
    from ulap.jobs.evaluate import evaluate_episode
    from ulap.sim.initial_states import make_initial_states

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    chunk = np.tile(np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.0, -1.0], np.float32), (16, 1))
    cache = RTCache.build({"lift": rng.normal(size=(7, 192))}, {"lift": np.repeat(chunk[None], 7, axis=0)})
    mem = save_memory(cache, {"lift": ["lift/train/0000"]}, tmp_path / "mem")
    cond = baseline_conditions(["rt_cache_L6"], 16)[0]
    items = _items([cond], make_initial_states("lift", "eval", 1, 2000), rt_cache_dir=str(mem),
                   encoder={"name": "efficientnet-lite0", "grid": 7, "backend": "torch", "theia_path": ""},
                   save_episode=True)
    out = evaluate_episode(items[0])
    row = out["row"]
    assert row["vla_calls"] == 0 and row["local_calls"] == row["decisions"] == -(-row["steps"] // 6)
    assert out["timing"]["vla_calls"] == 0 and out["timing"]["local_calls"] == row["local_calls"]
    from ulap.io.episodes import read_episode

    path = tmp_path / "ep.mcap"
    path.write_bytes(out["mcap"])
    ep = read_episode(path, images=False)
    np.testing.assert_array_equal(ep["actions"], np.tile(chunk[0], (row["steps"], 1)))


def test_evaluation_items_carry_the_sp_vla_calibration_only_when_needed():
    """App. B: the x8 / x32 variants run with the band calibrated (once, by the stage) on training/validation
    episodes; the stage resolves it only when a condition needs it."""
    from ulap.jobs.evaluate import EvalResources, EvalSpec, evaluation_items, planned_conditions, resources_needed
    from ulap.training.artifact import TrainInfo

    bench = {"chunk_length": 16, "camera_size": 64, "stride": 4}
    enc = {"encoder": "efficientnet-lite0", "grid": 7, "backend": "torch", "theia_path": ""}
    info = TrainInfo(tasks=["lift"], members=1, encoder="efficientnet-lite0", grid=7, horizon=16)
    records = [{"task": "lift", "id": "lift/eval/0000", "seed": 1, "split": "eval", "state": [0.0]}]
    band = EvalResources(sp_vla_calibration={"v_min": 0.1, "v_max": 0.7})

    def spec(baselines):
        return EvalSpec(bench=bench, encode=enc, policy="teacher", eval_count=1, train_dir="t",
                        evaluate={"tasks": ["lift"], "fractions": ["0.5"], "families": ["single"], "baselines": baselines,
                                  "recordings_per_condition": 0, "backend": "torch", "threads": 1})

    official = spec(["sp_vla_official"])
    assert resources_needed(planned_conditions(official, info)) == set()
    items, _, _ = evaluation_items(official, info, records)
    assert items and all(it.sp_vla_calibration is None for it in items)
    variants = spec(["sp_vla_official", "sp_vla_x8", "sp_vla_x32"])
    assert resources_needed(planned_conditions(variants, info)) == {"sp_vla_calibration"}
    items, _, _ = evaluation_items(variants, info, records, band)
    assert all(it.sp_vla_calibration == {"v_min": 0.1, "v_max": 0.7} for it in items)
    with pytest.raises(ValueError, match="needs sp_vla_calibration, which the stage did not resolve"):
        evaluation_items(spec(["sp_vla_x8"]), info, records)
