"""The `evaluate` stage's conditions grid and its per-episode worker.

Both branches execute H-step chunks and the executed history feeding ULAP holds whatever was
actually executed (paper §3). Controllers come from the family registry of
`ulap.control.controllers` (the baselines register theirs on import).

Benchmarks: an item's `benchmark` (default: its initial-state record's, else "robosuite") and
`disturbances` pick the env as in the collect worker (ulap/jobs/envs.py env_for); the env's
action layout reaches the local path (bounds, gripper dims) and the controllers (EpisodeSetup.action).
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Callable

from ulap.baselines.act.train import ACTPolicy, load_act
from ulap.baselines.conditions import baseline_conditions, load_memory, needs_calibration
from ulap.control.conditions import (
    Condition,
    hybrid_conditions,
    latency_conditions,
    longer_chunk_conditions,
)
from ulap.control.controllers import EpisodeSetup, controller_factory
from ulap.control.risk import EmbeddingRisk
from ulap.control.rollout import run_episode
from ulap.io.episodes import episode_bytes
from ulap.jobs.cache import cached
from ulap.jobs.encode import encoder_for
from ulap.jobs.envs import benchmark_metadata, env_for, record_benchmark, reset_to_record, task_info
from ulap.jobs.policies import INFRA_RETRIES, InfrastructureError, build_policy
from ulap.predictor.device import torch_threads
from ulap.predictor.local_path import LocalPredictor
from ulap.training.artifact import TrainInfo, load_local_predictor, load_risk

__all__ = ["Condition", "EvalItem", "EvalResources", "EvalSpec", "evaluate_episode", "evaluation_items", "grid_conditions",
           "latency_conditions", "local_predictor", "planned_conditions", "resources_needed", "risk_model"]


def grid_conditions(ev: dict, horizon: int, members: int) -> list[Condition]:
    """VLA-only, fixed rho per family, risk-aware, the SP-VLA / RT-Cache baselines (paper §4.2),
    longer chunks (App. E)."""
    return (hybrid_conditions(ev, horizon, members) + baseline_conditions(ev.get("baselines", []), horizon)
            + longer_chunk_conditions(ev))


def local_predictor(train_dir: str, members: int, backend: str, threads: int, layout=None) -> LocalPredictor:
    """The first `members` trained members as a LocalPredictor (ulap.training.artifact), once per process."""
    return cached("local_predictor", (train_dir, members, backend, threads, layout),
                  lambda: load_local_predictor(train_dir, members, backend, threads, layout))


def risk_model(train_dir: str) -> EmbeddingRisk:
    """The train artifact's embedding-risk bank (App. D), once per process."""
    return cached("risk_model", train_dir, lambda: load_risk(train_dir))


@dataclass(frozen=True)
class EvalItem:
    """One (condition, initial state) episode of an evaluation, as a worker receives it: plain values
    only (no callbacks), the baselines' resources resolved by the stage before fan-out (paper App. B)."""
    condition: Condition
    init: dict                          # the audit's initial-state record (task, id, seed, state, ...)
    task_index: int
    save_episode: bool                  # record the episode as MCAP
    camera_size: int
    chunk_length: int                   # H of the VLA's chunks
    stride: int                         # recorded frames' stride (save_episode)
    train_dir: str                      # the train artifact: ULAP members, risk bank
    backend: str                        # local path: torch | onnx | onnx-int8
    threads: int
    policy: str = "teacher"             # the VLA (ulap/jobs/policies.py build_policy)
    history_length: int | None = None   # ULAP's executed-action history (train.horizon); None: chunk_length
    benchmark: str | None = None        # None: the record's
    disturbances: dict | None = None
    act_dir: str | None = None
    rt_cache_dir: str | None = None
    encoder: dict | None = None         # the frame encoder of ACT / RT-Cache
    sp_vla_calibration: dict | None = None

    @property
    def task(self) -> str:
        return self.init["task"]

    @classmethod
    def coerce(cls, item) -> "EvalItem":
        """An EvalItem as is, or one from its dict form (condition as a dict); unknown or missing fields
        are a one-line ValueError."""
        if isinstance(item, cls):
            return item
        if not isinstance(item, dict):
            raise ValueError(f"evaluate item: expected an EvalItem or a dict, got {type(item).__name__}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(item) - names)
        if unknown:
            raise ValueError(f"evaluate item: unknown field(s) {unknown}; expected {sorted(names)}")
        data = dict(item)
        cond = data.get("condition")
        if isinstance(cond, dict):
            data["condition"] = Condition(**cond)
        try:
            return cls(**data)
        except TypeError as exc:
            raise ValueError(f"evaluate item: {exc}") from None


def _named(item: EvalItem):
    """Named per-process resources for controller factories (RT-Cache's memory and frame encoder, the
    SP-VLA variants' frozen calibration, ACT's policy)."""
    def resource(name: str):
        if name == "sp_vla_calibration":
            return item.sp_vla_calibration
        if name == "act_policy" and item.act_dir:   # the act stage's checkpoint (paper App. B)
            return cached("act_policy", (item.act_dir, item.threads),
                          lambda: ACTPolicy(load_act(item.act_dir), item.threads))
        if name == "rt_cache_memory" and item.rt_cache_dir:
            return cached("rt_cache_memory", item.rt_cache_dir, lambda: load_memory(item.rt_cache_dir))
        if name == "frame_encoder" and item.encoder:
            enc = item.encoder
            return encoder_for(enc["name"], enc["grid"], enc["backend"], enc.get("theia_path", ""))
        return None
    return resource


@dataclass(frozen=True)
class EpisodeResources:
    """What one evaluate episode runs on, built in one place from the item's values (each taken from this
    process's bounded caches, ulap/jobs/cache.py): the simulator, the local predictor (none for VLA-only and
    the baselines), the embedding-risk bank (the credit scheduler only), the VLA, and the baselines' named
    resources (built when a controller asks)."""
    env: Any
    local: LocalPredictor | None
    risk: EmbeddingRisk | None
    vla: Any
    named: Callable[[str], Any]

    @classmethod
    def build(cls, item: EvalItem, benchmark: str) -> "EpisodeResources":
        cond, rec = item.condition, item.init
        env = env_for(benchmark, rec["task"], item.camera_size, item.disturbances)
        local = (local_predictor(item.train_dir, cond.members, item.backend, item.threads, env.action)
                 if cond.members else None)
        risk = risk_model(item.train_dir) if cond.kind == "credit" else None
        vla = build_policy(item.policy, max(cond.exec_horizon, item.chunk_length), env)
        return cls(env, local, risk, vla, _named(item))


def evaluate_episode(item: EvalItem | dict) -> dict:
    """One episode at evaluate.threads torch threads, the process's thread count restored after."""
    item = EvalItem.coerce(item)
    with torch_threads(int(item.threads)):
        return _evaluate_episode(item)


def _evaluate_episode(item: EvalItem) -> dict:
    """One (condition, initial state) episode; returns the per-episode row (and MCAP bytes if recorded)."""
    cond, rec = item.condition, item.init
    bench = item.benchmark or record_benchmark(rec)
    if bench != record_benchmark(rec):
        raise ValueError(f"initial state {rec['id']}: a {record_benchmark(rec)} record in a {bench} evaluate item")
    r = EpisodeResources.build(item, bench)
    env, vla = r.env, r.vla
    max_steps = task_info(env)[2]
    factory = controller_factory(cond.family)
    retries = 0
    while True:
        reset_to_record(env, rec)   # the backend's state vector must reproduce the record bit for bit
        ctrl = factory.build(EpisodeSetup(cond, vla, rec["task"], int(rec["seed"]), item.task_index, r.local, r.risk,
                                          r.named, env.action))
        try:
            res = run_episode(env, ctrl, max_steps=max_steps,
                              exec_horizon=None if factory.whole_chunk else cond.exec_horizon,
                              vla_delay_steps=cond.delay_steps,
                              history_length=item.history_length or item.chunk_length,
                              record_stride=item.stride if item.save_episode else None)
            break
        except InfrastructureError:
            if retries >= INFRA_RETRIES:
                raise
            retries += 1
    row = {"task": rec["task"], "init_id": rec["id"], "condition": cond.name, "family": cond.family,
           "rho": cond.rho, "members": cond.members, "delay_steps": cond.delay_steps,
           "exec_horizon": cond.exec_horizon, "seed": int(rec["seed"]), "success": int(res.success),
           "steps": res.steps, "vla_calls": res.vla_calls, "local_calls": res.local_calls,
           "decisions": res.decisions, "schedule": res.schedule, "infra_failure": 0, "infra_retries": retries,
           "risks": " ".join(repr(r) for r in getattr(ctrl, "risks", [])),
           # ULAP passes run for the risk score at VLA decisions (App. D), priced as local calls (costs stage)
           "risk_evals": int(getattr(ctrl, "risk_evals", 0))}
    timing = {"task": rec["task"], "init_id": rec["id"], "condition": cond.name, "vla_calls": len(ctrl.vla_ms),
              "vla_ms_total": sum(ctrl.vla_ms), "local_calls": len(ctrl.local_ms), "local_ms_total": sum(ctrl.local_ms),
              "risk_evals": len(getattr(ctrl, "risk_ms", [])), "risk_ms_total": sum(getattr(ctrl, "risk_ms", [])),
              **{f"{k[:-2]}_ms": 1000 * v for k, v in res.timing.items()}}
    out = {"row": row, "timing": timing}
    if item.save_episode:
        ep = res.to_dict()
        ep["metadata"] = {"task": rec["task"], "split": rec["split"], "init_id": rec["id"], "seed": int(rec["seed"]),
                          "policy": vla.metadata.name, "condition": cond.name, "chunk_length": cond.exec_horizon,
                          **benchmark_metadata(env)}
        out["mcap"] = episode_bytes(ep, image_format="jpeg")
    return out


@dataclass(frozen=True)
class EvalSpec:
    """What every episode of one evaluate run shares: the manifest's benchmark, evaluate and encode
    sections, the VLA (a policy spec: teacher, learned:DIR, remote:URL ...), eval states per task, the
    train artifact's folder, and the backend name and seeded disturbances to put into every item (None:
    the worker takes the records' benchmark and static scenes)."""
    bench: dict
    evaluate: dict
    encode: dict
    policy: str
    eval_count: int
    train_dir: str
    benchmark: str | None = None
    disturbances: dict | None = None


@dataclass(frozen=True)
class EvalResources:
    """Values the baselines need, resolved by the stage before fan-out (paper App. B): the ACT checkpoint's
    folder, RT-Cache's memory folder, SP-VLA x8 / x32's frozen motion band {v_min, v_max}."""
    act_dir: str | None = None
    rt_cache_dir: str | None = None
    sp_vla_calibration: dict | None = None


def planned_conditions(spec: EvalSpec, info: TrainInfo) -> list[tuple[Condition, list, int]]:
    """(condition, tasks, initial states per task) of the grid and the latency-aware runs."""
    ev, H = spec.evaluate, spec.bench["chunk_length"]
    plan = [(c, ev["tasks"], spec.eval_count) for c in grid_conditions(ev, H, info.members)] if ev["tasks"] else []
    if ev.get("latency"):
        lat = ev["latency"]
        plan += [(c, [lat["task"]], lat["episodes"]) for c in latency_conditions(lat, info.members)]
    return plan


def resources_needed(plan) -> set[str]:
    """Which EvalResources fields the planned conditions need."""
    families = {c.family for c, _, _ in plan}
    return ({"act_dir"} if "act" in families else set()) | ({"rt_cache_dir"} if "rt_cache" in families else set()) \
        | ({"sp_vla_calibration"} if any(needs_calibration(c) for c, _, _ in plan) else set())


def evaluation_items(spec: EvalSpec, info: TrainInfo, records: list[dict], resources: EvalResources = EvalResources()):
    """One EvalItem per (condition, eval initial state), the first `recordings_per_condition` of each
    condition recorded; returns (items, tasks per condition, initial states per condition). A condition
    whose resource is missing from `resources` is a one-line ValueError."""
    ev, H = spec.evaluate, spec.bench["chunk_length"]
    by_task: dict[str, list] = {}
    for r in records:
        by_task.setdefault(r["task"], []).append(r)
    plan = planned_conditions(spec, info)
    need = resources_needed(plan)
    missing = sorted(k for k in need if getattr(resources, k) is None)
    if missing:
        raise ValueError(f"evaluation_items: evaluate.baselines needs {', '.join(missing)}, which the stage did not resolve")
    # the local path's history: its trained horizon (train.horizon; paper App. LIBERO-Safety: 5 of a 10-action VLA chunk)
    common = {"camera_size": spec.bench["camera_size"], "chunk_length": H, "history_length": info.horizon,
              "stride": spec.bench["stride"], "policy": spec.policy, "train_dir": spec.train_dir,
              "backend": ev["backend"], "threads": ev["threads"], "benchmark": spec.benchmark,
              "disturbances": dict(spec.disturbances) if spec.disturbances else None}
    if "act_dir" in need:
        common["act_dir"] = resources.act_dir
    if "rt_cache_dir" in need:
        common["rt_cache_dir"] = resources.rt_cache_dir
    if need & {"act_dir", "rt_cache_dir"}:   # both encode the current views
        enc = spec.encode
        common["encoder"] = {"name": enc["encoder"], "grid": enc["grid"], "backend": enc["backend"],
                             "theia_path": enc["theia_path"]}
    if "sp_vla_calibration" in need:
        common["sp_vla_calibration"] = {k: float(resources.sp_vla_calibration[k]) for k in ("v_min", "v_max")}
    items, tasks_of, inits_of = [], {}, {}
    for cond, tasks, count in plan:
        tasks_of[cond.name], inits_of[cond.name] = list(tasks), count
        n = 0
        for task in tasks:
            for rec in by_task[task][:count]:
                items.append(EvalItem(condition=cond, init=rec, task_index=info.task_index(task),
                                      save_episode=n < ev["recordings_per_condition"], **common))
                n += 1
    return items, tasks_of, inits_of
