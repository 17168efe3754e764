"""Chunk-boundary controllers and their registry by condition family.

A controller answers two questions at each chunk boundary of `run_episode`: does this decision
need camera images (`needs_images`, idempotent for a given decision), and which chunk to execute
(`decide`, returning the chunk and its source 'V' or 'L'). Families register a factory with
`register_controller`; the evaluate worker looks the family up instead of branching on names.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ulap.control.conditions import Condition
from ulap.control.schedulers import CreditScheduler, FixedScheduler
from ulap.io.observation import IMAGE, STATE, WRIST_IMAGE
from ulap.policies.base import Policy, check_chunk


@dataclass
class EpisodeSetup:
    """What a controller factory may use for one episode. `resource(name)` hands out per-process
    resources the worker owns (e.g. "rt_cache_memory", "frame_encoder"), built on first use."""
    cond: Condition
    vla: Policy
    task: str
    seed: int
    task_index: int = 0
    local: Any = None                    # LocalPredictor (members > 0)
    risk: Any = None                     # EmbeddingRisk (credit scheduler)
    resource: Callable[[str], Any] = field(default=lambda name: None)
    action: Any = None                   # the env's ActionLayout (ulap/sim/benchmark.py); None: robosuite's 7-D

    def layout(self) -> "Layout":
        """Which action dims are position / rotation / gripper and their bounds: the env's layout,
        else robosuite's convention sized to the VLA's actions (xyz first, the gripper last)."""
        if self.action is not None:
            return Layout(tuple(self.action.position), tuple(self.action.rotation), tuple(self.action.gripper),
                          tuple(self.action.low), tuple(self.action.high))
        m = self.vla.metadata
        d = int(m.action_dim)
        return Layout((0, 1, 2), tuple(range(3, d - 1)), (d - 1,), tuple(m.action_low), tuple(m.action_high))


@dataclass(frozen=True)
class Layout:
    """The parts of an ActionLayout the baselines' controllers read (plain tuples)."""
    position: tuple[int, ...]
    rotation: tuple[int, ...]
    gripper: tuple[int, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]


@dataclass(frozen=True)
class ControllerFactory:
    build: Callable[[EpisodeSetup], Any]
    whole_chunk: bool = False            # run_episode executes every returned row (exec_horizon=None)


CONTROLLERS: dict[str, ControllerFactory] = {}


def register_controller(*families: str, whole_chunk: bool = False):
    """Decorator: `build(setup) -> controller` serves the named condition families."""
    def wrap(build: Callable[[EpisodeSetup], Any]):
        for fam in families:
            CONTROLLERS[fam] = ControllerFactory(build, whole_chunk)
        return build
    return wrap


def controller_factory(family: str) -> ControllerFactory:
    if family not in CONTROLLERS:
        raise ValueError(f"condition family {family!r}: no controller registered (known: {', '.join(sorted(CONTROLLERS))})")
    return CONTROLLERS[family]


class HybridController:
    """VLA at scheduled decisions, ULAP at the others (paper §3 "Scheduling and closed-loop execution").

    The source of each decision is drawn from the scheduler once and remembered, so `needs_images`
    can be asked any number of times; the credit scheduler decides inside `decide`, after the risk
    of the current observation is known (paper App. D).

    Timing and counts (timing.csv, the cost model): `vla_ms` per VLA call; `local_ms` per local decision,
    including the ULAP pass that the credit scheduler ran for the risk before choosing 'L' (that pass IS
    the local call); `risk_evals` / `risk_ms` the ULAP passes run for the risk at decisions that then went
    to the VLA (App. D: "ULAP computes the risk embedding at every post-initial boundary") -- local-path
    work that executes no local chunk, priced as a local call each (App. B cost model)."""

    def __init__(self, vla, local, cond: Condition, task_index: int, risk=None, task: str = ""):
        self.vla, self.local, self.cond, self.task_index = vla, local, cond, task_index
        self.risk, self.task = risk, task
        if cond.kind == "fixed":
            self.sched = FixedScheduler(cond.rho)
        elif cond.kind == "credit":
            self.sched = CreditScheduler(cond.rho)
        else:
            self.sched = None
        self._planned: tuple[int, str | None] | None = None
        self.risks: list[float] = []
        self.vla_ms: list[float] = []    # wall time of each VLA call (a round trip when remote)
        self.local_ms: list[float] = []  # wall time of each local-path call
        self.risk_ms: list[float] = []   # wall time of each risk-only ULAP pass (a VLA decision followed)
        self.risk_evals = 0              # ULAP passes at VLA decisions, for the risk score only

    def planned_source(self, decision: int) -> str | None:
        """'V' / 'L' for this decision, or None while the credit scheduler waits for the risk."""
        if self._planned is None or self._planned[0] != decision:
            if self.sched is None:
                source = "V"
            elif decision == 0:
                source = self.sched.next()
            elif self.cond.kind == "credit":
                source = None
            else:
                source = self.sched.next()
            self._planned = (decision, source)
        return self._planned[1]

    def needs_images(self, decision: int) -> bool:
        source = self.planned_source(decision)
        # the risk score needs ULAP's embedding at every post-initial boundary
        return source is None or source == "L" or bool(self.vla.metadata.needs_images)

    def decide(self, decision: int, obs: dict, history: np.ndarray):
        source = self.planned_source(decision)
        local_chunk, pass_ms = None, 0.0
        if source is None:
            t0 = time.perf_counter()
            local_chunk, emb = self.local.predict([obs[IMAGE], obs[WRIST_IMAGE]], obs[STATE], history, self.task_index)
            pass_ms = 1000 * (time.perf_counter() - t0)
            r = float(self.risk.risk(self.task, emb[0]))  # member 0's embedding is the risk signal (App. D)
            self.risks.append(r)
            source = self.sched.next(r)
            if source == "V":   # the pass served the risk score only
                self.risk_evals += 1
                self.risk_ms.append(pass_ms)
        self._planned = None
        t0 = time.perf_counter()
        if source == "L":
            if local_chunk is None:
                local_chunk, _ = self.local.predict([obs[IMAGE], obs[WRIST_IMAGE]], obs[STATE], history, self.task_index)
            self.local_ms.append(pass_ms + 1000 * (time.perf_counter() - t0))
            return np.asarray(local_chunk, np.float32), "L"
        chunk = self.vla.act(obs)
        self.vla_ms.append(1000 * (time.perf_counter() - t0))
        return check_chunk(chunk, self.vla.metadata, self.vla.metadata.name), "V"


@register_controller("vla_only", "single", "ensemble", "risk", "risk_ensemble", "longer_chunk", "latency_vla_only",
                     "latency_ulap")
def _hybrid(setup: EpisodeSetup) -> HybridController:
    setup.vla.reset(setup.task, setup.seed)
    return HybridController(setup.vla, setup.local, setup.cond, setup.task_index, setup.risk, setup.task)


class Timed:
    """Wraps a controller with its own rules (SP-VLA, RT-Cache): wall time of each VLA and local call
    (timing.csv, as HybridController), and VLA decisions render images only if the VLA needs them."""

    def __init__(self, inner, vla, vla_needs_images_only: bool = False):
        self.inner, self.vla, self.vla_needs_images_only = inner, vla, vla_needs_images_only
        self.vla_ms: list[float] = []
        self.local_ms: list[float] = []

    def needs_images(self, decision: int) -> bool:
        need = bool(self.inner.needs_images(decision))
        if self.vla_needs_images_only:
            need = need and bool(self.vla.metadata.needs_images)
        return need

    def decide(self, decision: int, obs: dict, history=None):
        t0 = time.perf_counter()
        chunk, source = self.inner.decide(decision, obs, history)
        (self.vla_ms if source == "V" else self.local_ms).append(1000 * (time.perf_counter() - t0))
        return chunk, source

    @property
    def counters(self) -> dict:
        return self.inner.counters
