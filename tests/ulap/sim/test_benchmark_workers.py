"""The method library and the workers on non-robosuite benchmarks (ulap/sim/benchmark.py):
widths from the env's action layout in the episode loop and the MCAP files, initial-state records
for every backend, the layout-driven local path and baselines, and for MetaWorld and SO-101 the
whole chain through the workers: collect_episode -> MCAP -> encode_episode -> examples -> a train
step -> evaluate_episode at rho 0.5."""
import json

import numpy as np
import pytest
from safetensors.numpy import save_file

from ulap.baselines.rt_cache import RTCache, RTCacheController
from ulap.baselines.sp_vla import PRESETS, extrapolate_action
from ulap.control.conditions import Condition
from ulap.control.rollout import run_episode
from ulap.io.episodes import episode_bytes, read_episode
from ulap.io.observation import STATE
from ulap.predictor.ensemble import Ensemble, combine_chunks
from ulap.sim.benchmark import ActionLayout

SO101_LAYOUT = ActionLayout(dim=4, position=(0, 1, 2), rotation=(), gripper=(3,), low=(-1.0, -1.0, -1.0, 0.0),
                            high=(1.0, 1.0, 1.0, 1.0), gripper_close=0.0, position_scale_m=0.0045)


# ---- fast: widths and layouts ------------------------------------------------------------------
class LayoutEnv:
    """A 4-D action / 5-D state env with SO-101's gripper bounds; success never."""
    action, state_dim = SO101_LAYOUT, 5

    def __init__(self):
        self.executed = []

    def get_state(self):
        return np.zeros(3)

    def success(self):
        return False

    def observe(self, images=True):
        obs = {STATE: np.full(5, len(self.executed), np.float32)}
        if images:
            obs.update({"agentview_image": np.zeros((8, 8, 3), np.uint8), "eye_in_hand_image": np.zeros((8, 8, 3), np.uint8)})
        return obs

    def step(self, action):
        self.executed.append(np.asarray(action, np.float32).copy())


class Delayed:
    """'V' chunks of five 4-D actions whose gripper is 1 then 0."""

    def needs_images(self, decision):
        return False

    def planned_source(self, decision):
        return "V"

    def decide(self, decision, obs, history):
        assert history.shape == (4, 4)
        chunk = np.full((5, 4), 0.1 * (decision + 1), np.float32)
        chunk[:, 3] = 1.0 if decision == 0 else 0.0
        return chunk, "V"


def test_run_episode_widths_and_hold_from_the_layout():
    env = LayoutEnv()
    r = run_episode(env, Delayed(), max_steps=8, exec_horizon=4, vla_delay_steps=1, record_stride=4)
    assert r.actions.shape == (8, 4) and r.states.shape == (9, 5) and r.sources[0] == "H"
    # the first hold: zero motion, the middle of the gripper's [0, 1] bounds (nothing executed yet)
    np.testing.assert_array_equal(r.actions[0], [0, 0, 0, 0.5])
    # the second decision's delayed step: the first chunk's own last row (paper §4.5: no hold after the first)
    np.testing.assert_allclose(r.actions[4], [0.1, 0.1, 0.1, 1.0])
    np.testing.assert_allclose(r.actions[5], [0.2, 0.2, 0.2, 0.0])
    with pytest.raises(ValueError, match=r"expected \[>= 4, 4\] finite values"):
        class Wide(Delayed):
            def decide(self, decision, obs, history):
                return np.zeros((4, 7), np.float32), "V"
        run_episode(LayoutEnv(), Wide(), max_steps=4, exec_horizon=4)


def test_mcap_records_and_reads_any_width(tmp_path):
    rng = np.random.default_rng(0)
    ep = {"actions": rng.uniform(-1, 1, (6, 4)).astype(np.float32), "sources": "VVVVLL",
          "states": rng.normal(size=(7, 14)).astype(np.float32), "initial_state": np.arange(4.0),
          "chunks": [{"decision": 0, "step": 0, "source": "V", "chunk": np.zeros((6, 4), np.float32)}],
          "frames": [], "metadata": {"task": "pick_place", "control_freq": 10.0}}
    path = tmp_path / "e.mcap"
    path.write_bytes(episode_bytes(ep))
    back = read_episode(path, images=False)
    assert back["metadata"]["action_dim"] == 4 and back["metadata"]["state_dim"] == 14
    np.testing.assert_array_equal(back["actions"], ep["actions"])
    np.testing.assert_array_equal(back["states"], ep["states"])
    # robosuite's widths are the format's default: no width fields, the bytes as before
    rs = dict(ep, actions=np.zeros((6, 7), np.float32), states=np.zeros((7, 8), np.float32), metadata={})
    meta = read_episode(_write(tmp_path / "r.mcap", rs), images=False)["metadata"]
    assert "action_dim" not in meta and "state_dim" not in meta
    with pytest.raises(ValueError, match="metadata says action_dim 7, the episode's arrays have 4"):
        episode_bytes(dict(ep, metadata={"action_dim": 7}))


def _write(path, ep):
    path.write_bytes(episode_bytes(ep))
    return path


def test_gripper_binarizes_to_the_layout_bounds():
    chunks = np.zeros((2, 3, 4), np.float32)
    chunks[0, :, 3], chunks[1, :, 3] = [0.9, 0.4, 0.2], [0.3, 0.5, 0.6]    # means 0.6, 0.45, 0.4
    out = combine_chunks(chunks, SO101_LAYOUT.low, SO101_LAYOUT.high, SO101_LAYOUT.gripper,
                         gripper_bounds=(SO101_LAYOUT.low, SO101_LAYOUT.high))
    np.testing.assert_array_equal(out[:, 3], [1.0, 0.0, 0.0])
    # robosuite's rule unchanged: sign -> -1 / +1
    rs = combine_chunks(np.array([[[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.1]], [[0] * 6 + [0.3]]], np.float32), -1.0, 1.0)
    assert rs[0, 6] == 1.0


def test_ensemble_takes_the_layout():
    from ulap.predictor.model import ULAP, ULAPConfig
    from ulap.training.checkpoint import TrainedMember
    from ulap.training.dataset import NormStats

    cfg = ULAPConfig(horizon=4, action_dim=4, proprio_dim=5, num_views=2, grid=1, num_tasks=1, feature_dim=8)
    stats = NormStats(action_mean=(0.0,) * 4, action_std=(1.0,) * 4, proprio_mean=(0.0,) * 5, proprio_std=(1.0,) * 5,
                      history_mean=(0.0,) * 4, history_std=(1.0,) * 4)
    member = TrainedMember(config=cfg, stats=stats, state_dict=ULAP(cfg).state_dict(), curves=[], selected_epoch=1,
                           partition=None, train_config={})
    ens = Ensemble([member], layout=SO101_LAYOUT)
    assert ens.gripper_dims == (3,) and ens.rotation_dims is None and ens.low[3] == 0.0
    actions, _ = ens.predict(np.zeros((2, 2, 8, 1, 1), np.float32), np.zeros((2, 5), np.float32),
                             np.zeros((2, 4, 4), np.float32), np.zeros(2, np.int64))
    assert set(np.unique(actions[..., 3])) <= {0.0, 1.0}
    with pytest.raises(ValueError, match="the action layout has 7 dims, the members predict 4"):
        Ensemble([member], layout=ActionLayout(7, (0, 1, 2), (3, 4, 5), (6,), (-1.0,) * 7, (1.0,) * 7, 1.0, 0.05))


def test_sp_vla_and_rt_cache_use_the_layout():
    hist = np.tile(np.array([0.1, 0.0, -0.1, 1.0], np.float32), (6, 1))
    hist[:, 0] = np.linspace(0.0, 0.5, 6)
    hist[-1, 3] = 0.0
    cfg = PRESETS["official"].for_layout(SO101_LAYOUT)
    a = extrapolate_action(hist, cfg, SO101_LAYOUT.low, SO101_LAYOUT.high)
    assert a.shape == (4,) and a[3] == 0.0 and a[0] == pytest.approx(0.6, abs=1e-5)   # gripper held
    keys = {"t": np.eye(3, dtype=np.float32)}
    chunks = {"t": np.stack([np.tile(np.array([0.2, 0, 0, g], np.float32), (4, 1)) for g in (1.0, 0.0, 1.0)])}
    ctl = RTCacheController(RTCache.build(keys, chunks, top_k=3), 4, lambda obs: np.ones(3, np.float32),
                            action_low=SO101_LAYOUT.low, action_high=SO101_LAYOUT.high, gripper_dims=(3,),
                            gripper_bounds=(SO101_LAYOUT.low, SO101_LAYOUT.high))
    chunk, source = ctl.decide(0, {"task": "t"})
    assert source == "L" and chunk.shape == (4, 4) and np.all(chunk[:, 3] == 1.0)   # mean 2/3 >= 0.5


def test_evaluation_items_carry_the_benchmark_only_when_given():
    from ulap.jobs.evaluate import EvalSpec, evaluation_items
    from ulap.training.artifact import TrainInfo

    bench = {"chunk_length": 16, "camera_size": 64, "stride": 4}
    enc = {"encoder": "efficientnet-lite0", "grid": 7, "backend": "torch", "theia_path": ""}
    ev = {"tasks": ["reach-v3"], "fractions": ["0.5"], "families": ["single"], "baselines": [],
          "recordings_per_condition": 0, "backend": "torch", "threads": 1}
    records = [{"task": "reach-v3", "id": "reach-v3/eval/0000", "seed": 1, "split": "eval", "state": [0.0],
                "benchmark": "metaworld", "placement": "id"}]
    info = TrainInfo(tasks=["reach-v3"], members=1, encoder="efficientnet-lite0", grid=7, horizon=16)
    spec = EvalSpec(bench=bench, evaluate=ev, encode=enc, policy="teacher", eval_count=1, train_dir="t")
    plain, _, _ = evaluation_items(spec, info, records)
    assert plain and all(it.benchmark is None and it.disturbances is None for it in plain)
    named, _, _ = evaluation_items(EvalSpec(**{**spec.__dict__, "benchmark": "metaworld",
                                               "disturbances": {"pushes": 1}}), info, records)
    assert all(it.benchmark == "metaworld" and it.disturbances == {"pushes": 1} for it in named)


def test_evaluate_items_are_typed_and_their_dict_form_is_checked():
    """Evaluation items are frozen EvalItems; the dict form (tests, scripts) is converted with a one-line
    error for an unknown or missing field."""
    import dataclasses

    from ulap.jobs.evaluate import Condition, EvalItem, evaluate_episode

    cond = Condition("vla_only", "vla_only", "vla_only", 16)
    wire = {"condition": cond.to_dict(), "init": {"task": "reach-v3"}, "task_index": 0, "save_episode": False,
            "camera_size": 64, "chunk_length": 16, "stride": 4, "train_dir": "", "backend": "torch", "threads": 1}
    item = EvalItem.coerce(wire)
    assert item.condition == cond and item.task == "reach-v3" and EvalItem.coerce(item) is item
    with pytest.raises(dataclasses.FrozenInstanceError):
        item.threads = 2
    assert dataclasses.replace(item, save_episode=True).save_episode and not item.save_episode
    with pytest.raises(ValueError, match=r"^evaluate item: unknown field\(s\) \['thread'\]"):
        evaluate_episode(dict(wire, thread=1))
    with pytest.raises(ValueError, match=r"^evaluate item: .*missing 1 required .*'stride'"):
        EvalItem.coerce({k: v for k, v in wire.items() if k != "stride"})


# ---- initial-state records ------------------------------------------------------------------------
@pytest.mark.slow
def test_initial_state_records_every_backend():
    from ulap.sim.initial_states import audit_disjoint, env_from_record, make_initial_states

    legacy = make_initial_states("lift", "train", 2, base_seed=7)
    new = make_initial_states("robosuite", "lift", "train", 2, 7)
    assert [json.dumps(dict(r, state=r["state"].tolist()), sort_keys=True) for r in legacy] == \
        [json.dumps(dict(r, state=r["state"].tolist()), sort_keys=True) for r in new]
    assert "benchmark" not in new[0] and "placement" not in new[0]

    ood = make_initial_states("so101", "pick_place", "eval", 2, 3, "ood")
    r = ood[1]
    assert {k for k in r} == {"id", "task", "split", "index", "seed", "base_seed", "benchmark", "placement", "state"}
    assert (r["id"], r["benchmark"], r["placement"], r["state"].shape) == ("pick_place/eval@ood/0001", "so101", "ood", (4,))
    env, obs = env_from_record(r, camera_size=64)
    assert obs["agentview_image"].shape == (64, 64, 3) and np.array_equal(env.init_vector(), r["state"])
    env.close()
    with pytest.raises(ValueError, match="reset does not reproduce the recorded state"):
        env_from_record(dict(r, state=r["state"] + 1e-9), camera_size=64)
    train = make_initial_states("so101", "pick_place", "train", 3, 3)
    assert audit_disjoint(train, ood)["ok"]

    mw = make_initial_states("metaworld", "reach-v3", "eval", 2, 5)
    assert mw[0]["benchmark"] == "metaworld" and mw[0]["state"].ndim == 1
    assert [x["seed"] for x in mw] == [x["seed"] for x in make_initial_states("metaworld", "reach-v3", "eval", 2, 5)]
    with pytest.raises(ValueError, match=r"unknown so101 placement 'odd' \(did you mean 'ood'\?\)"):
        make_initial_states("so101", "pick_place", "eval", 1, 0, "odd")
    with pytest.raises(ValueError, match=r"unknown benchmark 'metawrld' \(did you mean 'metaworld'\?\)"):
        make_initial_states("metawrld", "reach-v3", "eval", 1)


@pytest.mark.slow
def test_env_for_keeps_simenv_for_robosuite_and_applies_disturbances():
    from ulap.jobs.envs import action_layout, env_for
    from ulap.sim.robosuite_env import SimEnv

    plain = env_for("robosuite", "lift", 64)
    assert type(plain) is SimEnv and env_for("robosuite", "lift", 64, {"action_noise": 0.0}) is plain
    pushed = env_for("so101", "pick_place", 64, {"pushes": 2, "push_window": [5, 40]})
    assert pushed.disturbances.pushes == 2 and pushed is not env_for("so101", "pick_place", 64)
    assert env_for("so101", "pick_place", 64).disturbances is None
    assert action_layout("metaworld", "reach-v3").dim == 4 and action_layout("robosuite", "lift").gripper == (6,)
    with pytest.raises(ValueError, match="unknown setting"):
        env_for("so101", "pick_place", 64, {"push": 1})


@pytest.mark.slow
def test_collect_records_the_disturbances(tmp_path):
    from ulap.jobs.collect import collect_episode

    item = {"benchmark": "metaworld", "task": "reach-v3", "split": "train", "index": 0, "base_seed": 0,
            "camera_size": 64, "chunk_length": 16, "stride": 8, "policy": "teacher",
            "disturbances": {"pushes": 1, "push_window": [5, 30], "action_noise": 0.05}}
    out = collect_episode(item)
    meta = read_episode(_write_bytes(tmp_path / "d.mcap", out["mcap"]), images=False)["metadata"]
    assert meta["disturbances"]["action_noise"] == 0.05
    (event,) = meta["disturbance_events"]     # one push (done, or skipped while held), in its window
    assert event["kind"] in ("push", "push_skipped") and 5 <= event["step"] < 30


def _write_bytes(path, data: bytes):
    path.write_bytes(data)
    return path


# ---- the whole chain through the workers ------------------------------------------------------------
def make_train_dir(root, task: str, action_dim: int, proprio_dim: int, members: int = 1) -> str:
    """Untrained members of the given widths (bench/bench_eval.py make_train_dir, any benchmark)."""
    import torch

    from ulap.predictor.model import ULAP, ULAPConfig
    from ulap.training.checkpoint import TrainedMember, save_member
    from ulap.training.dataset import NormStats

    cfg = ULAPConfig(horizon=16, action_dim=action_dim, proprio_dim=proprio_dim, num_views=2, grid=7, num_tasks=1)
    stats = NormStats(action_mean=(0.0,) * action_dim, action_std=(1.0,) * action_dim,
                      proprio_mean=(0.0,) * proprio_dim, proprio_std=(1.0,) * proprio_dim,
                      history_mean=(0.0,) * action_dim, history_std=(1.0,) * action_dim)
    for k in range(members):
        torch.manual_seed(k)
        save_member(root / "members" / str(k), TrainedMember(config=cfg, stats=stats, state_dict=ULAP(cfg).state_dict(),
                                                             curves=[], selected_epoch=1, partition=None,
                                                             train_config={}))
    (root / "train.json").write_text(json.dumps({"tasks": [task], "members": members,
                                                 "encoder": "efficientnet-lite0", "grid": 7}))
    return str(root)


CHAIN = [("metaworld", "reach-v3", 4, 4, 2), ("so101", "pick_place", 4, 14, 1)]


@pytest.mark.slow
@pytest.mark.parametrize("bench,task,da,dp,episodes", CHAIN)
def test_workers_chain(tmp_path, bench, task, da, dp, episodes):
    from ulap.jobs.collect import collect_episode
    from ulap.jobs.encode import encode_episode
    from ulap.jobs.evaluate import evaluate_episode
    from ulap.jobs.train import examples_for, model_config, train_job
    from ulap.sim.initial_states import make_initial_states

    rows = []
    for index in range(episodes):
        item = {"benchmark": bench, "task": task, "split": "train", "index": index, "base_seed": 0,
                "camera_size": 64, "chunk_length": 16, "exec_horizon": 16, "stride": 4, "policy": "teacher",
                "image_format": "jpeg"}
        out = collect_episode(item)
        row, rec = out["row"], out["record"]
        assert row["success"] == 1 and row["decisions"] == row["policy_calls"] > 1
        assert (rec["benchmark"], rec["placement"], rec["id"]) == (bench, "id", f"{task}/train/{index:04d}")
        path = tmp_path / f"{index}.mcap"
        path.write_bytes(out["mcap"])
        ep = read_episode(path)
        meta = ep["metadata"]
        assert (meta["benchmark"], meta["action_dim"], meta["state_dim"]) == (bench, da, dp)
        assert ep["actions"].shape == (row["steps"], da) and ep["states"].shape == (row["steps"] + 1, dp)
        assert ep["agentview_image"].shape[1:] == (64, 64, 3) and len(ep["frame_steps"]) == row["frames"]

        feats = encode_episode({"path": str(path), "encoder": "efficientnet-lite0", "grid": 7, "backend": "torch"})
        assert feats["features"].shape[1:] == (2, 192, 7, 7) and feats["state"].shape[1] == dp
        assert feats["actions"].shape == (row["steps"], da)
        save_file(feats, str(tmp_path / f"{index}.safetensors"))
        rows.append({"task": task, "init_id": row["init_id"], "file": f"{index}.safetensors"})

    job = {"feature_dir": str(tmp_path), "rows": rows, "tasks": [task], "horizon": 16, "stride": 4, "grid": 7,
           "epochs": 1, "warmup_epochs": 0, "batch_size": 16, "micro_batch": 5, "lr": 6e-4, "weight_decay": 0.05,
           "seed": 0, "threads": 1}
    ex = examples_for(job)
    cfg = model_config(job, ex)
    assert (cfg.action_dim, cfg.proprio_dim, cfg.num_views, cfg.feature_dim) == (da, dp, 2, 192)
    ids = [r["init_id"] for r in rows]
    trained = train_job(dict(job, member=0, partition={"train": ids[:1], "val": ids[1:], "test": []}))
    assert trained["member"].config == cfg and trained["examples"] == len(ex)
    assert trained["member"].train_config["micro_batch"] == 5        # [train] micro_batch reaches the trainer

    rec = make_initial_states(bench, task, "eval", 1, 11)[0]
    rec = dict(rec, state=[float(x) for x in rec["state"]])   # as the audit stage writes it
    train_dir = make_train_dir(tmp_path / "train", task, da, dp)
    cond = Condition("single_0.5", "single", "fixed", 16, "0.5", 1)
    item = {"benchmark": bench, "condition": cond.to_dict(), "init": rec, "camera_size": 64, "chunk_length": 16,
            "stride": 4, "policy": "teacher", "train_dir": train_dir, "backend": "torch", "threads": 1,
            "task_index": 0, "save_episode": True}
    res = evaluate_episode(item)
    r = res["row"]
    assert r["vla_calls"] >= 1 and r["local_calls"] >= 1 and r["vla_calls"] + r["local_calls"] == r["decisions"]
    assert set(r["schedule"]) == {"V", "L"} and r["steps"] > 16
    (tmp_path / "eval.mcap").write_bytes(res["mcap"])
    back = read_episode(tmp_path / "eval.mcap", images=False)
    assert back["actions"].shape == (r["steps"], da) and back["metadata"]["benchmark"] == bench
    # the gripper dims of local chunks are binarized to the layout's bounds
    local = [c for c, s in zip(back["chunks"], back["chunk_sources"]) if s == "L"]
    env_low, env_high = (-1.0, 1.0) if bench == "metaworld" else (0.0, 1.0)
    assert all(set(np.unique(c[:, 3])) <= {env_low, env_high} for c in local)
    with pytest.raises(ValueError, match="reset does not reproduce the recorded state"):
        evaluate_episode(dict(item, init=dict(rec, state=[x + 1.0 for x in rec["state"]])))
