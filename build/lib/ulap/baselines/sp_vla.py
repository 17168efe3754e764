"""SP-VLA scheduling baseline (paper §4.2, App. B "ACT, SP-VLA, and RT-Cache comparison"; Li et al.).

Token pruning is disabled; only SP-VLA's action-aware scheduling is used. A VLA call executes its chunk
exactly ("seven-step exact chunks" with VLA-JEPA's H = 7). Afterwards every control step is its own
decision: either the VLA is called again, or the local branch extrapolates ONE action:
  * ridge regression (lambda = 1e-4, intercept not penalized) of each action dimension on time over the
    last six executed actions, evaluated one step ahead (App. B);
  * the gripper dims are copied from the last executed action (App. B, §A "Action reuse and
    extrapolation"); position and rotation dims are extrapolated;
  * position step limit: each translational component may move at most `max_pos_step` from the last
    action (None: the largest step-to-step change inside the six-action buffer), then action bounds.
Gates for extrapolating (all must pass), as in SP-VLA's published rule LWM = [a_{t-1} in [v_min, v_max]]
and [N_G / N_A large enough]:
  * warm-up: at least six executed actions;
  * freshness (official): at least four exact (VLA) actions among the last six;
  * motion: the last action's translational speed ||a_xyz|| lies in [v_min/s, v_max*s], s = motion_scale;
  * cap (aggressive variants): fewer than `max_consecutive` extrapolations in a row.
The aggressive variants scale the motion thresholds by x8 / x32 and replace freshness by caps of 4 / 8.
Which dims are position and gripper comes from the benchmark's action layout (`for_layout`;
ulap/sim/benchmark.py ActionLayout): robosuite 0-2 / 6, MetaWorld and SO-101 0-2 / 3.

Interpretation notes (the official code was not reachable here): v_min/v_max defaults are this project's
choice for actions normalized to [-1, 1]; the band applies to the translational speed (a per-component
band rejected almost every teacher action, whose chunk ends often have one axis near zero);
"scaling a threshold by s" widens the band by s on both sides;
the buffer-adaptive step limit is this project's reading of "position step limited".

Calibration of the x8 / x32 variants (`calibrate_motion_band`). What the paper states (App. B "ACT,
SP-VLA, and RT-Cache comparison"): the variants scale the official motion thresholds by x8 and x32, cap
consecutive extrapolation at 4 and 8 steps, and "were calibrated on 160 successful training/validation
trajectories disjoint from evaluation, then frozen". It does not say which quantity was fitted; the
scales and caps it prints are used as printed. Our reading: what must be calibrated in a port to
another action space is the base band [v_min, v_max] that the scales multiply, since SP-VLA's official
thresholds are in its own action units. We set it to the CALIBRATION_QUANTILES (10th and 90th
percentiles) of the per-step translational speed ||a_xyz|| of the executed teacher actions of up to
CALIBRATION_TRAJECTORIES successful training/validation trajectories (the test split and the evaluation
initial states excluded), freeze it in the evaluate artifact (sp_vla_calibration.json) and use it for
the x8 / x32 conditions. The official setting keeps its constant band (the official gates are not
calibrated in the paper). The PRESETS' x8 / x32 v_min / v_max are placeholders for unit use; the
evaluate conditions always replace them with the calibrated band.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ulap.policies.base import Policy, check_chunk

VLA, LOCAL = "V", "L"
REASONS = ("warmup", "cap", "freshness", "motion")


@dataclass(frozen=True)
class SPVLAConfig:
    name: str = "official"
    history: int = 6                    # App. B: one action from six previous actions
    ridge_lambda: float = 1e-4          # App. B: lambda = 1e-4
    v_min: float = 0.05                 # motion band lower bound, |a_i| of translational components
    v_max: float = 1.0                  # motion band upper bound
    motion_scale: float = 1.0           # App. B variants: x8, x32
    min_exact: int | None = 4           # official freshness: four exact actions among the last six
    max_consecutive: int | None = None  # App. B variants: consecutive extrapolation capped at 4 / 8
    max_pos_step: float | None = None   # None: largest step-to-step change inside the buffer
    vla_steps: int | None = None        # exact actions executed per VLA call; None: the whole VLA chunk
    pos_dims: tuple[int, ...] = (0, 1, 2)
    gripper_dims: tuple[int, ...] = (-1,)

    def __post_init__(self):
        if self.history < 2:
            raise ValueError(f"SPVLAConfig.history: expected >= 2 actions, got {self.history}")
        if not self.ridge_lambda >= 0:
            raise ValueError(f"SPVLAConfig.ridge_lambda: expected >= 0, got {self.ridge_lambda}")
        if not (0 <= self.v_min <= self.v_max) or not self.motion_scale > 0:
            raise ValueError(f"SPVLAConfig: expected 0 <= v_min <= v_max and motion_scale > 0, got "
                             f"{self.v_min}, {self.v_max}, {self.motion_scale}")
        if self.min_exact is not None and not 0 <= self.min_exact <= self.history:
            raise ValueError(f"SPVLAConfig.min_exact: expected 0..{self.history} or None, got {self.min_exact}")
        if self.max_consecutive is not None and self.max_consecutive < 1:
            raise ValueError(f"SPVLAConfig.max_consecutive: expected >= 1 or None, got {self.max_consecutive}")
        if self.vla_steps is not None and self.vla_steps < 1:
            raise ValueError(f"SPVLAConfig.vla_steps: expected >= 1 or None, got {self.vla_steps}")
        if not self.pos_dims:
            raise ValueError("SPVLAConfig.pos_dims: expected at least one position dim (the motion gate's speed)")

    def for_layout(self, layout) -> "SPVLAConfig":
        """This config with the position and gripper dims of an action layout (ActionLayout or
        ulap.control.controllers.Layout); rotation dims are extrapolated like position dims."""
        return replace(self, pos_dims=tuple(int(d) for d in layout.position),
                       gripper_dims=tuple(int(d) for d in layout.gripper))


PRESETS = {  # App. B: the three plotted settings
    "official": SPVLAConfig(),
    "x8": SPVLAConfig(name="x8", motion_scale=8.0, min_exact=None, max_consecutive=4),
    "x32": SPVLAConfig(name="x32", motion_scale=32.0, min_exact=None, max_consecutive=8),
}


CALIBRATED = ("x8", "x32")             # App. B: the variants calibrated on training/validation trajectories
CALIBRATION_TRAJECTORIES = 160         # App. B: "160 successful training/validation trajectories"
CALIBRATION_QUANTILES = (0.10, 0.90)   # our reading (module docstring): the band's percentiles of teacher speed


def calibrate_motion_band(trajectories, pos_dims=(0, 1, 2), quantiles=CALIBRATION_QUANTILES) -> dict:
    """Base motion band of the calibrated variants from executed teacher actions ([T, Da] per trajectory):
    v_min / v_max = the `quantiles` of the per-step translational speed ||a_xyz|| (the quantity the motion
    gate tests), linear interpolation; also the numbers of trajectories and actions used."""
    arrs = [np.asarray(t, dtype=np.float64) for t in trajectories]
    if not arrs:
        raise ValueError("trajectories: expected at least one executed-action trajectory to calibrate on")
    for i, a in enumerate(arrs):
        if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] <= max(pos_dims) or not np.all(np.isfinite(a)):
            raise ValueError(f"trajectories[{i}]: expected finite executed actions [T >= 1, Da], got shape {a.shape}")
    lo_q, hi_q = (float(q) for q in quantiles)
    if not 0 <= lo_q <= hi_q <= 1:
        raise ValueError(f"quantiles: expected 0 <= low <= high <= 1, got {quantiles!r}")
    speeds = np.concatenate([np.linalg.norm(a[:, list(pos_dims)], axis=1) for a in arrs])
    v_min, v_max = np.quantile(speeds, [lo_q, hi_q])
    return {"v_min": float(v_min), "v_max": float(v_max), "quantiles": [lo_q, hi_q],
            "pos_dims": list(pos_dims), "trajectories": len(arrs), "actions": int(speeds.size)}


def preset(name: str, **overrides) -> SPVLAConfig:
    """One of PRESETS ('official', 'x8', 'x32'), optionally with fields replaced (e.g. v_min=...)."""
    if name not in PRESETS:
        raise ValueError(f"sp_vla preset: expected one of {sorted(PRESETS)}, got {name!r}")
    return replace(PRESETS[name], **overrides)


def ridge_extrapolate(actions, lam: float = 1e-4) -> np.ndarray:
    """Per-dimension ridge fit a ~ w t + b on t = 0..n-1 (intercept unpenalized), evaluated at t = n.
    Closed form: w = sum (t - tm)(a - am) / (sum (t - tm)^2 + lam), b = am - w tm. actions: [n, Da]."""
    arr = np.asarray(actions, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] < 2:
        raise ValueError(f"actions: expected [n >= 2, Da] executed actions, got shape {arr.shape}")
    n = arr.shape[0]
    t = np.arange(n, dtype=np.float64)
    tc = t - t.mean()
    mean = arr.mean(axis=0)
    w = (tc @ (arr - mean)) / (tc @ tc + lam)
    return mean + w * (n - t.mean())


def extrapolate_action(actions, config: SPVLAConfig, low, high) -> np.ndarray:
    """SP-VLA local branch: next action from the last `history` executed actions [n, Da]."""
    buf = np.asarray(actions, dtype=np.float64)[-config.history:]
    pred = ridge_extrapolate(buf, config.ridge_lambda)
    last = buf[-1]
    pos = list(config.pos_dims)
    if config.max_pos_step is None:
        limit = np.max(np.abs(np.diff(buf[:, pos], axis=0)), axis=0)
    else:
        limit = np.full(len(pos), float(config.max_pos_step))
    pred[pos] = np.clip(pred[pos], last[pos] - limit, last[pos] + limit)  # position step limit
    grip = list(config.gripper_dims)
    pred[grip] = last[grip]                                             # gripper copied from the last action
    return np.clip(pred, low, high).astype(np.float32)


def gate(actions, exact, consecutive: int, config: SPVLAConfig) -> str | None:
    """None when the next step may be extrapolated, else the first failing gate (one of REASONS)."""
    acts = np.asarray(actions, dtype=np.float64)
    flags = np.asarray(exact, dtype=bool)
    if acts.ndim != 2 or flags.shape != (acts.shape[0],):
        raise ValueError(f"actions/exact: expected [n, Da] and [n], got {acts.shape} and {flags.shape}")
    if acts.shape[0] < config.history:
        return "warmup"
    if config.max_consecutive is not None and consecutive >= config.max_consecutive:
        return "cap"
    if config.min_exact is not None and int(flags[-config.history:].sum()) < config.min_exact:
        return "freshness"
    speed = float(np.linalg.norm(acts[-1, list(config.pos_dims)]))  # LWM: a speed, i.e. a magnitude
    lo, hi = config.v_min / config.motion_scale, config.v_max * config.motion_scale
    if not lo <= speed <= hi:
        return "motion"
    return None


class SPVLAController:
    """Closed-loop SP-VLA controller. Each decision returns (chunk [n, Da], source): a VLA chunk executed
    exactly (source 'V', n = vla_steps or the VLA's chunk length) or ONE extrapolated action (source 'L',
    n = 1). The runner must execute the returned rows unchanged and then ask for the next decision;
    the controller keeps its own record of the actions it returned (and which were exact)."""

    def __init__(self, vla: Policy, config: SPVLAConfig = PRESETS["official"], action_low=None, action_high=None):
        """action_low / action_high: the robot's action bounds (default: the VLA's)."""
        self.vla = vla
        self.config = config
        meta = vla.metadata
        self.low = np.asarray(meta.action_low if action_low is None else action_low, dtype=np.float64)
        self.high = np.asarray(meta.action_high if action_high is None else action_high, dtype=np.float64)
        self._reset_state()

    def _reset_state(self) -> None:
        self.actions = np.zeros((0, self.vla.metadata.action_dim), dtype=np.float32)
        self.exact = np.zeros(0, dtype=bool)
        self.consecutive = 0
        self._plan: tuple[str, str | None] | None = None
        self.stats = {"decisions": 0, "vla_calls": 0, "local_calls": 0, "exact_actions": 0,
                      "longest_local_run": 0, **{f"rejected_{r}": 0 for r in REASONS}}

    def reset(self, task: str, seed: int) -> None:
        self.vla.reset(task, seed)
        self._reset_state()

    @property
    def counters(self) -> dict:
        """vla_calls, local_calls (= extrapolated actions), decisions, exact_actions, longest_local_run and
        rejected_<gate> counts (local extrapolation refused by that gate)."""
        return dict(self.stats)

    def _next_source(self) -> tuple[str, str | None]:
        if self._plan is None:
            reason = gate(self.actions, self.exact, self.consecutive, self.config)
            self._plan = (LOCAL if reason is None else VLA, reason)
        return self._plan

    def needs_images(self, decision: int) -> bool:
        """Only VLA decisions need camera images; extrapolation uses the action history alone."""
        return self._next_source()[0] == VLA

    def decide(self, decision: int, obs: dict, history=None) -> tuple[np.ndarray, str]:
        """`history` is accepted for the runner's interface and not needed (see class docstring)."""
        source, reason = self._next_source()
        self._plan = None
        self.stats["decisions"] += 1
        if source == VLA:
            chunk = check_chunk(self.vla.act(obs), self.vla.metadata, "sp_vla: VLA chunk")
            if self.config.vla_steps is not None:
                chunk = chunk[:self.config.vla_steps]
            self.stats["vla_calls"] += 1
            self.stats["exact_actions"] += chunk.shape[0]
            if reason is not None:
                self.stats[f"rejected_{reason}"] += 1
            self.consecutive = 0
            flags = np.ones(chunk.shape[0], dtype=bool)
        else:
            chunk = extrapolate_action(self.actions, self.config, self.low, self.high)[None]
            self.stats["local_calls"] += 1
            self.consecutive += 1
            self.stats["longest_local_run"] = max(self.stats["longest_local_run"], self.consecutive)
            flags = np.zeros(1, dtype=bool)
        keep = max(64, self.config.history)  # bounded record; gates only look at the last `history`
        self.actions = np.concatenate([self.actions, chunk.astype(np.float32)])[-keep:]
        self.exact = np.concatenate([self.exact, flags])[-keep:]
        return chunk, source
