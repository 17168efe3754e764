"""SP-VLA, RT-Cache and ACT as closed-loop `evaluate` conditions (paper §4.2, App. B "ACT, SP-VLA, and
RT-Cache comparison"): condition names, the RT-Cache memory built from the encode/train artifacts,
and the per-episode controller.

Counting (both families): vla_calls = VLA chunks, local_calls = local decisions (SP-VLA: one
extrapolated action each; RT-Cache: one retrieval each), decisions = vla_calls + local_calls.

RT-Cache memory keys: the primary camera's frozen grid features [C, g, g] mean-pooled over the grid
to one C-vector. RT-Cache keys on global image embeddings (DINOv2 + SigLIP, 2,176-D, App. B), and the
grid mean is this encoder's global embedding (the one its classifier head pools); flattening the
grid would instead key on spatial layout. The query goes through the same encoder, the same float16
rounding as the encode stage, then the same pooling. Memory frames are the recorded frames (every
`stride` steps and at every decision) of the training-split successful teacher episodes only.

SP-VLA x8 / x32 (App. B: "calibrated on 160 successful training/validation trajectories disjoint from
evaluation, then frozen"): `calibrate_sp_vla` fits their base motion band on the executed actions of
training/validation successful teacher episodes (see ulap.baselines.sp_vla for what is calibrated); the
evaluate stage freezes it in sp_vla_calibration.json and hands it to these conditions' controllers.
"""
from __future__ import annotations

import difflib
import json
from pathlib import Path
from typing import Callable, Iterable, Mapping

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from ulap.baselines.act.conditions import ACT_BASELINES, act_condition, act_fraction
from ulap.baselines.rt_cache import (
    CHUNK_LENGTHS,
    RTCache,
    RTCacheController,
    following_chunks,
)
from ulap.baselines.sp_vla import (
    CALIBRATED,
    CALIBRATION_TRAJECTORIES,
    PRESETS,
    SPVLAController,
    calibrate_motion_band,
    preset,
)
from ulap.control.conditions import Condition
from ulap.control.controllers import EpisodeSetup, Timed, register_controller
from ulap.io.observation import IMAGE

SP_VLA_PREFIX, RT_CACHE_PREFIX = "sp_vla_", "rt_cache_L"
BASELINES = tuple(f"{SP_VLA_PREFIX}{p}" for p in ("official", "x8", "x32")) + \
    tuple(f"{RT_CACHE_PREFIX}{n}" for n in CHUNK_LENGTHS) + ACT_BASELINES   # ACT: any act_rho<r>, r in (0, 1]
MEMORY_FILE, MEMORY_META = "memory.safetensors", "memory.json"
PRIMARY_VIEW = 0  # features [F, V, C, g, g]: view 0 = primary (agent-view) camera (ulap.io.observation.VIEWS)


def check_baseline(name: str) -> str:
    """`name` if it is one of BASELINES or an ACT condition (act_rho<r>), else a one-line ValueError with the
    closest match."""
    if act_fraction(str(name)) is not None:
        return name
    if name not in BASELINES:
        close = difflib.get_close_matches(str(name), BASELINES, n=1, cutoff=0.0)
        raise ValueError(f"evaluate.baselines: unknown baseline {name!r}; closest: {close[0]!r} "
                         f"(known: {', '.join(BASELINES)})")
    return name


def baseline_conditions(names: Iterable[str], horizon: int) -> list[Condition]:
    """One Condition per name. SP-VLA: exec_horizon = H, the VLA chunk executed exactly (App. B: exact
    chunks), each later step its own decision; RT-Cache: exec_horizon = the retrieved chunk length; ACT: the fixed
    scheduler at rho, H actions per query (ulap.baselines.act.conditions)."""
    out = []
    for name in names:
        check_baseline(name)
        if act_fraction(name) is not None:
            out.append(act_condition(name, horizon))
        elif name.startswith(SP_VLA_PREFIX):
            preset(name[len(SP_VLA_PREFIX):])
            out.append(Condition(name, "sp_vla", "sp_vla", horizon))
        else:
            out.append(Condition(name, "rt_cache", "rt_cache", int(name[len(RT_CACHE_PREFIX):])))
    return out


def primary_keys(features) -> np.ndarray:
    """[N, C, g, g] primary-camera grid features -> [N, C] float32 global keys (mean over the grid)."""
    arr = np.asarray(features)
    if arr.ndim != 4:
        raise ValueError(f"features: expected [N, C, g, g] grid features, got shape {arr.shape}")
    return arr.astype(np.float32).mean(axis=(2, 3), dtype=np.float64).astype(np.float32)


def build_memory(feature_dir, feature_rows: Iterable[Mapping], train_ids: Iterable[str],
                 tasks: Iterable[str]) -> tuple[RTCache, dict]:
    """RT-Cache memory of the training-split episodes among `feature_rows` (the encode stage's
    features.csv rows: task, init_id, file). Returns the cache and {task: [episode ids]}."""
    train, wanted = set(map(str, train_ids)), list(tasks)
    keys: dict[str, list] = {t: [] for t in wanted}
    chunks: dict[str, list] = {t: [] for t in wanted}
    episodes: dict[str, list] = {t: [] for t in wanted}
    for row in sorted(feature_rows, key=lambda r: (str(r["task"]), str(r["init_id"]))):
        task, eid = str(row["task"]), str(row["init_id"])
        if task not in keys or eid not in train:
            continue
        arr = load_file(str(Path(feature_dir) / row["file"]))
        feats, steps, acts = arr["features"], arr["frame_steps"].astype(np.int64), arr["actions"]
        if feats.ndim != 5 or feats.shape[0] != steps.shape[0]:
            raise ValueError(f"{row['file']}: expected features [F, V, C, g, g] with F = {steps.shape[0]} "
                             f"frame steps, got {feats.shape}")
        ok = (steps >= 0) & (steps < len(acts))  # a frame needs at least one following action
        keys[task].append(primary_keys(feats[ok, PRIMARY_VIEW]))
        chunks[task].append(following_chunks(acts, max(CHUNK_LENGTHS))[steps[ok]])
        episodes[task].append(eid)
    empty = [t for t in wanted if not episodes[t]]
    if empty:
        raise ValueError(f"RT-Cache memory: no training-split successful episodes for task(s) {empty}")
    cache = RTCache.build({t: np.concatenate(keys[t]) for t in wanted},
                          {t: np.concatenate(chunks[t]) for t in wanted})
    return cache, episodes


def needs_calibration(cond: Condition) -> bool:
    """Whether `cond` is an SP-VLA variant whose motion band is calibrated (App. B: x8 and x32)."""
    return cond.family == "sp_vla" and cond.name[len(SP_VLA_PREFIX):] in CALIBRATED


def calibrate_sp_vla(feature_dir, feature_rows: Iterable[Mapping], calibration_ids: Iterable[str],
                     tasks: Iterable[str], limit: int = CALIBRATION_TRAJECTORIES) -> dict:
    """The x8 / x32 motion band from up to `limit` successful training/validation teacher episodes among
    `feature_rows` (the encode stage's features.csv rows, whose files hold each episode's executed
    `actions`): episodes sorted by id per task, taken round robin over `tasks` so every task counts.
    Returns the calibrated band, the scaled band of each variant and the episode ids used (JSON-able)."""
    ids, wanted = set(map(str, calibration_ids)), list(tasks)
    pool: dict[str, list] = {t: [] for t in wanted}
    for row in sorted(feature_rows, key=lambda r: (str(r["task"]), str(r["init_id"]))):
        if str(row["task"]) in pool and str(row["init_id"]) in ids:
            pool[str(row["task"])].append(row)
    empty = [t for t in wanted if not pool[t]]
    if empty:
        raise ValueError(f"SP-VLA calibration: no training/validation episodes for task(s) {empty}")
    chosen, depth = [], 0
    while len(chosen) < limit and any(depth < len(pool[t]) for t in wanted):
        chosen += [pool[t][depth] for t in wanted if depth < len(pool[t])][:limit - len(chosen)]
        depth += 1
    trajectories = []
    for row in chosen:
        with safe_open(str(Path(feature_dir) / row["file"]), framework="numpy") as f:
            trajectories.append(f.get_tensor("actions"))
    band = calibrate_motion_band(trajectories)
    variants = {}
    for name in CALIBRATED:
        cfg = preset(name, v_min=band["v_min"], v_max=band["v_max"])
        variants[name] = {"motion_scale": cfg.motion_scale, "max_consecutive": cfg.max_consecutive,
                          "band": [cfg.v_min / cfg.motion_scale, cfg.v_max * cfg.motion_scale]}
    episodes = {t: [str(r["init_id"]) for r in chosen if str(r["task"]) == t] for t in wanted}
    return {"format": "ulap.sp_vla_calibration.v1", **band, "limit": limit, "episodes": episodes,
            "variants": variants,
            "paper": "App. B: x8 / x32 motion thresholds and caps 4 / 8, calibrated on 160 successful "
                     "training/validation trajectories disjoint from evaluation, then frozen",
            "reading": f"base band [v_min, v_max] = the {band['quantiles'][0]:g} / {band['quantiles'][1]:g} "
                       "quantiles of the executed teacher actions' translational speed ||a_xyz||; each variant "
                       "gates on [v_min / scale, v_max * scale]"}


def save_memory(cache: RTCache, episodes: Mapping[str, list], directory) -> Path:
    """memory.safetensors (keys/chunks per task) + memory.json (format, tasks, episode ids)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    arrays, meta = cache.to_arrays()
    save_file(arrays, str(d / MEMORY_FILE))
    meta = dict(meta, key="primary camera grid features, mean over the grid, l2-normalized",
                episodes={t: list(v) for t, v in sorted(episodes.items())},
                frames={t: int(cache.keys[t].shape[0]) for t in cache.tasks})
    (d / MEMORY_META).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return d


def load_memory(directory) -> RTCache:
    """The memory saved by `save_memory`."""
    d = Path(directory)
    if not (d / MEMORY_FILE).is_file() or not (d / MEMORY_META).is_file():
        raise ValueError(f"{d}: expected {MEMORY_FILE} and {MEMORY_META} (RT-Cache memory)")
    return RTCache.from_arrays(load_file(str(d / MEMORY_FILE)), json.loads((d / MEMORY_META).read_text()))


def primary_featurizer(encoder) -> Callable[[dict], np.ndarray]:
    """obs -> [C] key of the current primary view, through the encode stage's path (float16 on disk)."""
    def featurize(obs: dict) -> np.ndarray:
        feats = np.asarray(encoder.encode(np.asarray(obs[IMAGE])[None]), dtype=np.float32).astype(np.float16)
        return primary_keys(feats)[0]
    return featurize


@register_controller("sp_vla", whole_chunk=True)
def _sp_vla(setup: EpisodeSetup) -> Timed:
    """Every returned row is executed: the exact VLA chunk, then one extrapolated action per decision."""
    name = setup.cond.name[len(SP_VLA_PREFIX):]
    if name not in PRESETS:
        raise ValueError(f"condition {setup.cond.name}: expected an SP-VLA preset {sorted(PRESETS)}")
    config = preset(name)
    if name in CALIBRATED:   # App. B: the variants' band is calibrated on training/validation trajectories
        cal = setup.resource("sp_vla_calibration")
        if not cal or "v_min" not in cal or "v_max" not in cal:
            raise ValueError(f"condition {setup.cond.name}: the evaluate item has no SP-VLA calibration "
                             f"(sp_vla_calibration.json with v_min, v_max)")
        config = preset(name, v_min=float(cal["v_min"]), v_max=float(cal["v_max"]))
    layout = setup.layout()   # position dims gate and extrapolate, gripper dims are held
    ctrl = SPVLAController(setup.vla, config.for_layout(layout), layout.low, layout.high)
    ctrl.reset(setup.task, setup.seed)
    return Timed(ctrl, setup.vla, vla_needs_images_only=True)  # extrapolation never needs images


@register_controller("rt_cache")
def _rt_cache(setup: EpisodeSetup) -> Timed:
    memory, encoder = setup.resource("rt_cache_memory"), setup.resource("frame_encoder")
    if memory is None or encoder is None:
        raise ValueError(f"condition {setup.cond.name}: the evaluate item has no RT-Cache memory or encoder")
    layout = setup.layout()   # the robot's action bounds and gripper dims, as the ULAP ensemble uses (App. B)
    ctrl = RTCacheController(memory, setup.cond.exec_horizon, primary_featurizer(encoder),
                             action_low=layout.low, action_high=layout.high, gripper_dims=layout.gripper,
                             gripper_bounds=(layout.low, layout.high) if setup.action is not None else (-1.0, 1.0))
    ctrl.reset(setup.task, setup.seed)
    return Timed(ctrl, setup.vla)
