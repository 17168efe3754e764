"""Closed-loop episode runner shared by `collect` and `evaluate`.

At each chunk boundary the controller decides and returns a chunk [n >= exec_horizon, Da] and its
source ('V' remote VLA, 'L' local ULAP); the runner executes `exec_horizon` of its actions
(paper §3; App. F's longer-chunk baseline simply uses a larger exec_horizon).
exec_horizon=None executes every returned row, whatever its length (SP-VLA, paper App. B: a VLA
chunk executed exactly, then one extrapolated action per decision).

Latency-aware execution (paper §4.5 and App. "LIBERO-Safety x pi0.5"), modelled in control steps,
no clock, with k = `vla_delay_steps` > 0:
  * "Inference is issued before the current interval ends": a 'V' request for the decision that
    starts at boundary T is issued at step T - k with the observation of step T - k, so its reply
    arrives exactly at T. 'L' decisions have delay 0: decided at T on the observation of step T.
  * "execution continues from the previous chunk during the delay": steps T-k .. T-1 are the last k
    of the current interval's own actions; nothing is ever held or filled in after the first chunk.
  * "the elapsed prefix of the arriving chunk is skipped": the reply planned from step T - k, so its
    first k actions are elapsed; rows k .. k + exec_horizon - 1 run at T .. T + exec_horizon - 1
    (the paper's pi0.5 generates ten, skips three, executes five: 3 + 5 <= 10).
  * The first decision (always the VLA under the fixed schedule, App.) has no interval before it: it
    is issued at step 0 and the simulator keeps stepping while the robot holds (zero motion, the
    gripper at the middle of its bounds; source 'H') for k steps; then rows k .. k + exec_horizon - 1.
    Every later interval is exactly exec_horizon steps.
  * Which decisions are 'V' must be known k steps ahead: the controller's `planned_source(decision)`
    ('V' / 'L'; the fixed and VLA-only schedules). A request in flight when the episode ends (success
    or max_steps) was issued and counts as a VLA call.
  * A local decision's executed history must be real actions: its last `history_length` executed
    steps contain no hold and no zero padding (the predictor never trained on either, App.: "the five
    previously executed actions"), else ValueError; use history_length <= exec_horizon.
`issued` (per decision) is the step whose observation it saw, `boundaries` the step its chunk starts
executing; they differ by k for delayed 'V' decisions only.

Widths come from the env (the benchmark interface, ulap/sim/benchmark.py): Da = env.action.dim,
Ds = env.state_dim, the gripper dims = env.action.gripper (robosuite: 7, 8, the last dim). A hold
is zero on every other dim and the middle of the gripper's bounds (robosuite: 0). An env without a
layout (test doubles) is taken to use robosuite's 7-D / 8-D convention.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from ulap.io.observation import IMAGE, STATE, WRIST_IMAGE
from ulap.policies.base import Policy, check_chunk


class Controller(Protocol):
    def needs_images(self, decision: int) -> bool: ...

    def decide(self, decision: int, obs: dict, history: np.ndarray) -> tuple[np.ndarray, str]: ...


class PlannedController(Controller, Protocol):
    """A controller whose schedule is known ahead, as latency-aware execution (vla_delay_steps > 0) needs."""

    def planned_source(self, decision: int) -> str | None:
        """'V' / 'L' of a decision before it is decided (idempotent)."""
        ...


class PolicyController:
    """Every decision calls one Policy (VLA-only execution, teacher collection)."""

    def __init__(self, policy: Policy, source: str = "V"):
        self.policy, self.source = policy, source

    def needs_images(self, decision: int) -> bool:
        return bool(self.policy.metadata.needs_images)

    def planned_source(self, decision: int) -> str:
        return self.source

    def decide(self, decision: int, obs: dict, history: np.ndarray) -> tuple[np.ndarray, str]:
        chunk = check_chunk(self.policy.act(obs), self.policy.metadata, self.policy.metadata.name)
        return chunk.astype(np.float32, copy=False), self.source


@dataclass
class EpisodeResult:
    success: bool
    steps: int
    decisions: int
    schedule: str                 # one char per decision: V or L
    vla_calls: int
    local_calls: int
    actions: np.ndarray           # float32 [T, Da] actions actually executed
    sources: np.ndarray           # <U1 [T]: V, L or H per executed step
    initial_state: np.ndarray     # float64 env.get_state() at reset (flattened simulator state)
    boundaries: np.ndarray        # int64 [decisions]: step at which each decision's chunk starts executing
    chunks: list = field(default_factory=list)   # per decision: {"decision","step" (observed),"source","chunk"}
    frames: list = field(default_factory=list)   # recorded: {"step","state", IMAGE, WRIST_IMAGE}
    states: np.ndarray | None = None              # float32 [T+1, Ds] when recording
    # wall clock (s) by part: simulation (env.step), rendering (observations with images), decide
    # (controller: VLA and local-path calls), total; never part of to_dict() (volatile by nature)
    timing: dict = field(default_factory=dict)
    issued: np.ndarray | None = None  # int64 [decisions]: step whose observation each decision saw (not in to_dict)

    def to_dict(self) -> dict:
        """Plain data (numpy arrays, lists, scalars) for msgpack / MCAP."""
        return {"success": bool(self.success), "steps": int(self.steps), "decisions": int(self.decisions),
                "schedule": self.schedule, "vla_calls": int(self.vla_calls), "local_calls": int(self.local_calls),
                "actions": self.actions, "sources": "".join(self.sources.tolist()),
                "initial_state": self.initial_state, "boundaries": self.boundaries,
                "chunks": self.chunks, "frames": self.frames, "states": self.states}


def _check_args(max_steps, exec_horizon, vla_delay_steps, record_stride, history_length):
    for name, v, lo in (("max_steps", max_steps, 1), ("exec_horizon", exec_horizon, 1),
                        ("vla_delay_steps", vla_delay_steps, 0)):
        if name == "exec_horizon" and v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"run_episode: {name} must be an integer >= {lo}"
                             f"{' or None' if name == 'exec_horizon' else ''}, got {v!r}")
    if exec_horizon is None and history_length is None:
        raise ValueError("run_episode: exec_horizon=None (execute whole chunks) needs an explicit history_length")
    if vla_delay_steps and exec_horizon is None:
        raise ValueError("run_episode: vla_delay_steps > 0 needs a fixed exec_horizon (the delay is issued "
                         "within a fixed interval, paper §4.5)")
    if exec_horizon is not None and vla_delay_steps >= exec_horizon:
        raise ValueError(f"run_episode: vla_delay_steps ({vla_delay_steps}) must be < exec_horizon ({exec_horizon})")
    if record_stride is not None and (isinstance(record_stride, bool) or not isinstance(record_stride, (int, np.integer))
                                      or record_stride < 1):
        raise ValueError(f"run_episode: record_stride must be an integer >= 1 or None, got {record_stride!r}")


ROBOSUITE_DIMS = (7, 8, (6,), (-1.0,), (1.0,))  # action dim, state dim, gripper dims and bounds


def episode_dims(env) -> tuple[int, int, tuple[int, ...], np.ndarray]:
    """(action dim, state dim, gripper dims, the hold's gripper command: the middle of its bounds) of an env."""
    layout = getattr(env, "action", None)
    if layout is None:
        da, ds, grip, low, high = ROBOSUITE_DIMS
    else:
        da, ds, grip = int(layout.dim), int(env.state_dim), tuple(int(g) for g in layout.gripper)
        low, high = ([layout.low[g] for g in grip], [layout.high[g] for g in grip])
    mid = (np.asarray(low, np.float64) + np.asarray(high, np.float64)) / 2
    return da, ds, grip, mid.astype(np.float32)


def _planned(controller, decision: int) -> str:
    """The source of a decision before it is decided (latency-aware execution issues 'V' early)."""
    ask = getattr(controller, "planned_source", None)
    if ask is None:
        raise ValueError(f"run_episode: vla_delay_steps > 0 needs a controller with planned_source(decision) "
                         f"({type(controller).__name__} has none)")
    source = ask(decision)
    if source not in ("V", "L"):
        raise ValueError(f"run_episode: vla_delay_steps > 0 needs the schedule known ahead; decision {decision} "
                         f"has planned source {source!r} (a risk-aware scheduler decides at the boundary)")
    return source


def _history(actions: list, n_hist: int, da: int) -> np.ndarray:
    """The last n_hist executed actions, zero-padded before the first (what the controller sees)."""
    history = np.zeros((n_hist, da), dtype=np.float32)
    if actions:
        past = np.asarray(actions[-n_hist:], dtype=np.float32)
        history[n_hist - len(past):] = past
    return history


def _check_decision(decision: int, chunk: np.ndarray, source: str, issued_early: bool, delay: int,
                    exec_horizon: int | None, da: int) -> None:
    """One line naming the decision when a controller returns something the execution cannot run: a
    chunk needs the `delay` elapsed rows plus the executed ones (at least one row without exec_horizon)."""
    if source not in ("V", "L"):
        raise ValueError(f"run_episode: decision {decision} has source {source!r}, expected 'V' or 'L'")
    if issued_early and source != "V":
        raise ValueError(f"run_episode: decision {decision} was planned 'V' (issued early) but returned {source!r}")
    rows = delay + (exec_horizon or 1)
    if chunk.ndim != 2 or chunk.shape[1] != da or chunk.shape[0] < rows or not np.all(np.isfinite(chunk)):
        raise ValueError(f"run_episode: decision {decision} returned a chunk of shape {chunk.shape}, "
                         f"expected [>= {rows}, {da}] finite values"
                         + (f" ({delay} elapsed + {exec_horizon} executed)" if delay else ""))


def run_episode(env, controller: Controller, *, max_steps: int, exec_horizon: int | None,
                vla_delay_steps: int = 0,
                record_stride: int | None = None, recorder: Callable[[dict], None] | None = None,
                history_length: int | None = None) -> EpisodeResult:
    """Run one episode on an env already `reset`; stops at success or after max_steps control steps.

    exec_horizon: actions executed per decision; None = every row of each returned chunk (n >= 1;
    no delay then).
    vla_delay_steps: k control steps of VLA delay (module docstring; 'V' chunks need >= k + exec_horizon rows).
    history_length: how many executed actions the controller sees (default exec_horizon; required
    when exec_horizon is None).

    Recording (record_stride set): images + state every record_stride steps and at every decision
    (the step its observation is taken), every returned chunk with its source, per-step states.
    `recorder`, if given, also receives each recorded item as it happens ({"kind": "frame"|"chunk", ...}).
    """
    _check_args(max_steps, exec_horizon, vla_delay_steps, record_stride, history_length)
    n_hist = exec_horizon if history_length is None else int(history_length)  # ULAP's H may exceed exec_horizon
    if n_hist < 1:
        raise ValueError(f"run_episode: history_length must be >= 1, got {history_length!r}")
    k = int(vla_delay_steps)
    recording = record_stride is not None
    da, ds, grip, hold_grip = episode_dims(env)
    actions, sources, states, frames, chunks, boundaries, issued, schedule = [], [], [], [], [], [], [], []
    initial_state = env.get_state()
    plan: list = []                 # (action or None for hold, source) left in the current interval
    inflight: np.ndarray | None = None   # a 'V' reply issued k steps before the boundary it arrives at
    t, decision, success = 0, 0, env.success()
    clock = {"sim_s": 0.0, "render_s": 0.0, "decide_s": 0.0}
    t_start = time.perf_counter()
    while t < max_steps and not success:
        boundary = not plan
        # §4.5: the VLA request of the next decision leaves k steps before the current interval ends
        issue = bool(k) and inflight is None and len(plan) == k and _planned(controller, decision) == "V"
        deciding = issue or (boundary and inflight is None)
        need = bool(controller.needs_images(decision)) if deciding else False
        frame_due = recording and (t % record_stride == 0 or deciding)
        if deciding or recording:
            t0 = time.perf_counter()
            obs = env.observe(images=need or frame_due)
            if need or frame_due:
                clock["render_s"] += time.perf_counter() - t0
            if recording:
                states.append(obs[STATE].copy())
            if frame_due:
                fr = {"step": t, "state": obs[STATE].copy(), IMAGE: obs[IMAGE], WRIST_IMAGE: obs[WRIST_IMAGE]}
                frames.append(fr)
                if recorder is not None:
                    recorder({"kind": "frame", **fr})
        if deciding:
            t0 = time.perf_counter()
            chunk, source = controller.decide(decision, obs, _history(actions, n_hist, da))
            clock["decide_s"] += time.perf_counter() - t0
            chunk = np.asarray(chunk, dtype=np.float32)
            delay = k if source == "V" else 0
            _check_decision(decision, chunk, source, issue, delay, exec_horizon, da)
            n_exec = exec_horizon if exec_horizon is not None else chunk.shape[0]
            if k and source == "L" and (len(actions) < n_hist or "H" in sources[-n_hist:]):
                raise ValueError(f"run_episode: local decision {decision} at step {t} would see a history padded "
                                 f"with {'holds' if len(actions) >= n_hist else 'zeros'} (history_length "
                                 f"{n_hist}, {len(actions)} executed); use history_length <= exec_horizon")
            schedule.append(source)
            issued.append(t)
            rec = {"decision": decision, "step": t, "source": source, "chunk": chunk.copy()}
            chunks.append(rec)
            if recorder is not None:
                recorder({"kind": "chunk", **rec})
            decision += 1
            if issue:
                inflight = chunk
            else:   # decided at the boundary: 'L' (delay 0), any source without delay, or the first 'V'
                boundaries.append(t)
                # the first VLA chunk: nothing to continue, so hold while the simulator steps (§4.5)
                plan = [(None, "H")] * delay + [(chunk[j], source) for j in range(delay, delay + n_exec)]
        if boundary and inflight is not None:   # the issued reply arrives: its elapsed prefix is skipped
            boundaries.append(t)
            plan = [(inflight[j], "V") for j in range(k, k + exec_horizon)]
            inflight = None
        action, src = plan.pop(0)
        if action is None:  # hold: no motion, the gripper at the middle of its bounds (nothing executed yet)
            action = np.zeros(da, dtype=np.float32)
            action[list(grip)] = hold_grip
        t0 = time.perf_counter()
        env.step(action)
        clock["sim_s"] += time.perf_counter() - t0
        actions.append(np.asarray(action, dtype=np.float32))
        sources.append(src)
        t += 1
        success = env.success()
    if recording:
        states.append(env.observe(images=False)[STATE].copy())
    return EpisodeResult(
        success=bool(success), steps=t, decisions=decision, schedule="".join(schedule),
        vla_calls=schedule.count("V"), local_calls=schedule.count("L"),
        actions=np.asarray(actions, dtype=np.float32).reshape(-1, da),
        sources=np.asarray(sources, dtype="<U1"), initial_state=initial_state,
        boundaries=np.asarray(boundaries, dtype=np.int64), chunks=chunks, frames=frames,
        states=np.asarray(states, dtype=np.float32).reshape(-1, ds) if recording else None,
        timing=dict(clock, total_s=time.perf_counter() - t_start), issued=np.asarray(issued, dtype=np.int64))
