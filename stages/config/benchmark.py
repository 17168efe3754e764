"""What a chain runs on, read by most stages: [experiment], [benchmark] (with its disturbances) and
[initial_states]."""
from __future__ import annotations

from pydantic import Field, model_validator

from stages.config.section import Section, known_task
from ulap.sim.benchmark import closest_error
from ulap.sim.disturbances import Disturbances
from ulap.sim.registry import benchmark_names, get_benchmark


class Experiment(Section):
    name: str
    description: str = ""


class DisturbanceSettings(Section):
    """Seeded scene changes while chunks execute (ulap/sim/disturbances.py), the same in the training
    rollouts and in evaluation: object pushes at random steps, slow object drift, actuation noise."""
    pushes: int = Field(0, ge=0)
    push_distance: float = Field(0.04, ge=0)            # m per push
    push_time: float = Field(0.2, gt=0)                 # s over which a push moves the object
    push_window: tuple[int, int] = (10, 120)            # control steps the push starts are drawn from
    drift_speed: float = Field(0.0, ge=0)               # m/s while the object rests untouched
    drift_turn: float = Field(1.0, ge=0)                # rad/s
    action_noise: float = Field(0.0, ge=0)              # std in action units on position/rotation deltas
    salt: int = 0

    @model_validator(mode="after")
    def _check(self):
        Disturbances.from_dict(self.model_dump())       # one-line ValueError on inconsistent settings
        return self


class Benchmark(Section):
    """The embedded benchmark: robosuite (default), MetaWorld or SO-101 (ulap/sim/benchmark.py), with
    scripted privileged-state teachers standing in for the VLA."""
    name: str = "robosuite"
    suite: str = ""                                     # e.g. "mt10": the suite's tasks when `tasks` is empty
    tasks: list[str] = Field(default_factory=list)
    camera_size: int = Field(224, ge=32, le=512)
    chunk_length: int = Field(16, ge=1, le=64)          # H (paper App. B: 16 for GR00T)
    stride: int = Field(4, ge=1)                        # frames every `stride` steps (paper: four)
    exec_horizon: dict[str, int] = Field(default_factory=dict)  # per task: actions executed per call (<= H)
    disturbances: DisturbanceSettings | None = None

    @model_validator(mode="after")
    def _tasks(self):
        if self.name not in benchmark_names():
            raise ValueError(f"benchmark.name: {closest_error('benchmark', self.name, benchmark_names())}")
        if self.suite:
            if self.name == "robosuite":
                raise ValueError("benchmark.suite: robosuite has no suites; list benchmark.tasks")
            try:
                suite_tasks = list(get_benchmark(self.name).suite(self.suite))
            except ValueError as exc:
                raise ValueError(f"benchmark.suite: {exc}") from None
            if not self.tasks:
                object.__setattr__(self, "tasks", suite_tasks)
        if not self.tasks:
            raise ValueError("benchmark.tasks: expected at least one task (or benchmark.suite)")
        for t in self.tasks:
            try:
                if self.name == "robosuite":
                    known_task(t)                      # light registry: no simulator import
                else:
                    get_benchmark(self.name).task(t)
            except ValueError as exc:
                raise ValueError(f"benchmark.tasks: {exc}") from None
        return self

    @model_validator(mode="after")
    def _exec(self):
        for t, n in self.exec_horizon.items():
            if t not in self.tasks:
                raise ValueError(f"benchmark.exec_horizon: '{t}' is not in benchmark.tasks {self.tasks}")
            if not 1 <= n <= self.chunk_length:
                raise ValueError(f"benchmark.exec_horizon.{t}: expected 1..{self.chunk_length}, got {n}")
        return self


class InitialStates(Section):
    """Seeds of each set are hashed from (task, set name, index, base seed): disjoint by design,
    and the audit stage proves it. Naming the same set and seed for both makes them overlap."""
    train_set: str = Field("train", pattern=r"^[A-Za-z0-9_.-]+$")
    eval_set: str = Field("eval", pattern=r"^[A-Za-z0-9_.-]+$")
    train_seed: int = 1000
    eval_seed: int = 2000
    eval_count: int = Field(20, ge=1)                   # eval initial states per task
    train_placement: str = "id"                         # SO-101: "id" train placements, "ood" held out
    eval_placement: str = "id"
