"""The manifest schema (one registry of typed, frozen settings; unknown keys rejected)."""
from __future__ import annotations

from typing import Annotated, Literal, get_args, get_origin

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from pipeline import DataPath
from ulap.baselines.conditions import check_baseline
from ulap.control.schedulers import parse_fraction
from ulap.sim.benchmark import closest_error
from ulap.sim.registry import benchmark_names, get_benchmark
from ulap.sim.disturbances import Disturbances
from ulap.sim.robosuite_tasks import task_spec


def _numeric_kind(ann) -> bool:
    args = [a for a in get_args(ann) if a is not type(None)] if get_origin(ann) is not None else [ann]
    return len(args) == 1 and args[0] in (int, float)


class Section(BaseModel):
    # every number of a manifest is finite: nan and inf pass no range check (`lr = inf` would train nothing)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_for_numbers(cls, v, info):
        """TOML `true` is no count or rate (pydantic would read it as 1)."""
        if isinstance(v, bool) and info.field_name in cls.model_fields and \
                _numeric_kind(cls.model_fields[info.field_name].annotation):
            raise ValueError(f"expected a number, got the boolean {str(v).lower()}")
        return v


def _known_task(name: str) -> str:
    task_spec(name)  # one-line ValueError with the closest match
    return name


def _fraction(text: str) -> str:
    parse_fraction(text)
    return text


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
                    _known_task(t)                      # light registry: no simulator import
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


class LeRobotImport(Section):
    """Which features of a LeRobot v3.0 dataset carry our views, state and actions
    (collect.source = "lerobot:PATH"; ulap/io/lerobot.py)."""
    path: DataPath | None = None                        # from collect.source: the dataset's content enters the key
    primary: str = "observation.images.front"           # primary (agent) view: image or video feature [h, w, 3]
    wrist: str = "observation.images.wrist"             # wrist view
    state: str = "observation.state"                    # proprio [8] (ulap/io/observation.py STATE)
    action: str = "action"                              # executed action [7]
    success: str = "next.success"                       # per-frame flag; an episode succeeded if any frame says so
    all_successful: bool = False                        # no success flag: every episode counts as a success
    initial_state: str | None = None                    # feature whose first frame is the flattened sim state (audit)
    task: str | None = None                             # benchmark task of every episode (default: our exported
                                                        # metadata, else the dataset's task text = a task id)

    @field_validator("task")
    @classmethod
    def _task(cls, v):
        return v if v is None else _known_task(v)


class Collect(Section):
    policy: str = "teacher"                             # "learned" (the base stage's policy) or remote:ws://host:port
    attempts: int = Field(50, ge=1)                     # train-split attempts per task
    image_format: Literal["jpeg", "png"] = "jpeg"       # frames in the MCAP files
    min_success_rate: float = Field(0.9, ge=0, le=1)    # teacher acceptance per task
    interleaving_states: int = Field(3, ge=0)           # teacher chains: nudged-teacher check states per task (0: off)
    source: str = "simulator"                           # or "lerobot:PATH": import a LeRobot dataset's episodes
    lerobot: LeRobotImport | None = None                # its feature mapping ([collect.lerobot])

    @model_validator(mode="before")
    @classmethod
    def _lerobot_path(cls, data):
        """collect.source = "lerobot:PATH" fills collect.lerobot.path (a DataPath: content-hashed)."""
        if isinstance(data, dict) and isinstance(data.get("source"), str) and data["source"].startswith("lerobot:"):
            path = data["source"].removeprefix("lerobot:")
            table = data.get("lerobot")
            table = dict(table) if isinstance(table, dict) else {} if table is None else table
            if isinstance(table, dict):
                if table.get("path") not in (None, path):
                    raise ValueError(f"collect.lerobot.path: {table['path']!r} differs from collect.source's {path!r}")
                table["path"] = path
            data = dict(data, lerobot=table)
        return data

    @model_validator(mode="after")
    def _source(self):
        if self.source == "simulator":
            if self.lerobot is not None:
                raise ValueError("collect.lerobot: set, but collect.source is 'simulator' (expected "
                                 "collect.source = \"lerobot:PATH\")")
        elif not self.source.startswith("lerobot:") or not self.source.removeprefix("lerobot:"):
            raise ValueError(f"collect.source: expected 'simulator' or 'lerobot:PATH', got {self.source!r}")
        return self


class Audit(Section):
    tolerance: float = Field(1e-4, gt=0)                # paper App. B (VLA-JEPA): L-inf 1e-4


class Encode(Section):
    encoder: str = "efficientnet-lite0"                 # embedded default; paper: theia-tiny
    theia_path: DataPath | None = None                  # local copy of theia-tiny (content enters the key)
    grid: Literal[1, 7, 14] = 7                         # paper App. (token grid): 7x7
    backend: Literal["torch", "onnx"] = "onnx"          # same numbers within 1e-3; ONNX ~4x faster here


class TrainModel(Section):
    """Predictor ablations (paper App. "Ablation studies", input ablations); the token grid is encode.grid."""
    state_mlp: bool = True                              # False: no state MLP branch (trunk summary only)
    history: bool = True                                # False: no executed-action history in either branch


class Train(Section):
    model: TrainModel = TrainModel()
    members: int = Field(2, ge=1, le=8)                 # paper: 2 (4 for CALVIN)
    epochs: int = Field(120, ge=1)                      # paper: 120
    warmup_epochs: int = Field(8, ge=0)                 # paper: 8
    batch_size: int = Field(96, ge=1)
    lr: float = Field(6e-4, gt=0)
    weight_decay: float = Field(0.05, ge=0)
    seed: int = 0
    split_seed: int = 0
    threads: int = Field(2, ge=1)
    max_train_examples: int = Field(0, ge=0)            # 0 = all; caps CPU time in small profiles
    # predictor horizon: actions predicted = executed actions in its history; None = benchmark.chunk_length.
    # Paper App. "LIBERO-Safety x pi0.5": five from the five previously executed (VLA chunks of ten)
    horizon: int | None = Field(None, ge=1, le=64)

    @model_validator(mode="after")
    def _warmup(self):
        if self.warmup_epochs >= self.epochs:
            raise ValueError(f"train.warmup_epochs: expected < train.epochs ({self.epochs}), got {self.warmup_epochs}")
        return self


class Latency(Section):
    """Latency-aware execution (paper §4.5, App. "LIBERO-Safety x pi0.5"): VLA-only vs VLA-ULAP under a
    VLA delay of `delay_steps` control steps (local delay 0), the VLA's chunk length benchmark.chunk_length
    (paper: ten generated), `exec_horizon` executed by both paths; needs a predictor of that horizon
    (train.horizon), trained on rollouts with these chunks (manifests/latency.toml)."""
    task: str = "lift_moving"                           # a dynamic task (paper: LIBERO-Safety obstacle avoidance)
    delay_steps: int = Field(3, ge=0)                   # paper App.: "three injected delay steps for the VLA"
    exec_horizon: int = Field(5, ge=1)                  # paper App.: "both paths execute five per decision"
    rho: str = "0.5"                                    # paper App.: "a fixed 50% local schedule"
    episodes: int = Field(100, ge=1)                    # per condition (paper: 50 initial states x 4 = 200)

    @field_validator("rho")
    @classmethod
    def _rho(cls, v):
        return _fraction(v)


class Evaluate(Section):
    tasks: list[str] = Field(default_factory=list)       # empty: every benchmark task without an exec_horizon
                                                        # override ([] for manifests/latency.toml: the latency block only)
    fractions: list[str] = Field(default_factory=lambda: [f"{i / 10:.1f}" for i in range(2, 11)], min_length=1)
    families: list[Literal["single", "ensemble"]] = Field(default_factory=lambda: ["single", "ensemble"], min_length=1)
    risk_aware: bool = False
    risk_ensemble: bool = False                         # App. D credit scheduler on the K-member ensemble (beyond the paper)
    longer_chunks: list[int] = Field(default_factory=list)   # H' > H (paper App. F)
    baselines: list[str] = Field(default_factory=list)  # paper §4.2: sp_vla_{official,x8,x32}, rt_cache_L{4..16}
    recordings_per_condition: int = Field(1, ge=0)      # MCAP (+ `ulap view` -> rerun) per condition
    backend: Literal["torch", "onnx"] = "onnx"          # local path (ulap/predictor/local_path.py); match encode.backend
    threads: int = Field(1, ge=1)                       # torch/ORT threads per worker (fixed: results
                                                        # must not depend on the worker count)
    latency: Latency | None = None                      # [evaluate.latency]: its own predictor, manifests/latency.toml
    # false: evaluate on undisturbed scenes although benchmark.disturbances shaped the training rollouts
    # (the longer-chunk comparison with and without disturbances, paper App. F)
    disturbances: bool = True

    @field_validator("latency", mode="before")
    @classmethod
    def _latency_off(cls, v):
        return None if v is False else v                # `latency = false`: no latency-aware runs

    @field_validator("fractions")
    @classmethod
    def _fractions(cls, v):
        return [_fraction(f) for f in v]

    @field_validator("baselines")
    @classmethod
    def _baselines(cls, v):
        if len(set(v)) != len(v):
            raise ValueError(f"evaluate.baselines: duplicate entries in {v}")
        return [check_baseline(b) for b in v]


class Replay(Section):
    fractions: list[str] = Field(default_factory=lambda: [f"{i / 10:.1f}" for i in range(2, 10)], min_length=1)
    oracle: bool = True                                  # exact MILP bound (cvxpy + HiGHS)

    @field_validator("fractions")
    @classmethod
    def _fractions(cls, v):
        return [_fraction(f) for f in v]


class Plan(Section):
    """An example fleet for the planner (beyond the paper; §1 only illustrates the question)."""
    robots: dict[str, Annotated[int, Field(ge=0)]] = Field(default_factory=dict)   # task -> robots; empty = skip planning
    capacity: float = Field(10.0, gt=0)                    # server VLA calls per second
    decision_rate: float = Field(1.25, gt=0)               # decisions/s per robot: 20 Hz control / H = 16
    retention: float = Field(0.95, gt=0, le=1)
    families: list[Literal["single", "ensemble"]] = Field(default_factory=lambda: ["single", "ensemble"])


class Costs(Section):
    table: DataPath = "ulap/analysis/device_costs.toml"   # device cost profiles (relative to the project)
    profiles: list[str] = Field(default_factory=lambda: ["paper_groot_a6000_jetson", "this_machine"])
    # prior-method comparison (paper the prior-methods comparison figure): local path -> profile pricing it (one shared VLA)
    comparison_profiles: dict[Literal["ulap", "act", "sp_vla", "rt_cache"], str] = Field(
        default_factory=lambda: {"ulap": "paper_jepa_a6000_ulap", "act": "paper_jepa_a6000_act",
                                 "sp_vla": "paper_jepa_a6000_spvla"})
    warmup_calls: int = Field(5, ge=0)
    blocks: int = Field(5, ge=1)
    calls_per_block: int = Field(10, ge=1)


class Claims(Section):
    ledger: DataPath = "ulap/report/claims_ledger.toml"    # the paper's printed numbers and their primitives


class Report(Section):
    title: str = "VLA-ULAP on the embedded robosuite benchmark"


class Act(Section):
    """The ACT baseline (paper §4.2, App. B "ACT, SP-VLA, and RT-Cache comparison"; ulap/baselines/act): trained
    by the `act` stage on the encode stage's frozen features with ULAP's split (train.split_seed), used by
    evaluate's `act_rho<r>` baselines. Disabled: the stage writes an empty artifact."""
    enabled: bool = False
    size: Literal["reduced", "paper"] = "reduced"       # paper: width 512, LeRobot's layer counts (51.6M with ResNet18)
    epochs: int = Field(120, ge=1)                      # paper: ULAP's 120-epoch budget
    batch_size: int = Field(8, ge=1)                    # LeRobot's default
    lr: float = Field(1e-5, gt=0)                       # LeRobot's ACT preset (AdamW)
    weight_decay: float = Field(1e-4, ge=0)
    kl_weight: float = Field(10.0, ge=0)                # paper / LeRobot: beta = 10
    seed: int = 0
    threads: int = Field(2, ge=1)
    max_train_examples: int = Field(0, ge=0)            # 0 = all; a seeded subset caps CPU time


class Base(Section):
    """The learned base policy of a chain (ulap/learned; the `base` stage), used when collect.policy =
    "learned": a visuomotor chunk policy behaviour-cloned on `demos` scripted-teacher rollouts per task
    (train-side initial states of set `demo_set`, audited against the eval states like the collect ones),
    generating `chunk` actions per call from the two views, proprioception and the task only (README
    "Learned base policies")."""
    demos: int = Field(60, ge=1)                        # teacher demonstrations per task
    demo_set: str = Field("demo", pattern=r"^[A-Za-z0-9_.-]+$")
    architecture: Literal["mlp", "act"] = "mlp"         # ulap/learned/model.py (why: its docstring); act: ACT-style CVAE
    # the base's own frozen vision encoder (a VLA's vision tower is not ULAP's: ULAP's encoder ablations
    # leave the base alone); the embedded default is ULAP's default encoder
    encoder: Literal["efficientnet-lite0", "efficientnet-lite2"] = "efficientnet-lite0"
    grid: Literal[1, 7, 14] = 7
    backend: Literal["torch", "onnx"] = "onnx"
    size: Literal["base", "tiny"] = "base"             # ulap/learned/config.py ARCHITECTURES; tiny: tests and smoke
    chunk: int = Field(48, ge=1, le=128)                # actions per call (paper App. F: up to 48 executed)
    stride: int = Field(4, ge=1)                        # recorded frames / examples every `stride` control steps
    epochs: int = Field(30, ge=1)
    batch_size: int = Field(64, ge=1)
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    kl_weight: float = Field(10.0, ge=0)                # ACT's beta
    seed: int = 0
    threads: int = Field(2, ge=1)
    max_train_examples: int = Field(0, ge=0)            # 0 = all; a seeded subset caps CPU time


class ManifestSchema(Section):
    experiment: Experiment
    benchmark: Benchmark
    initial_states: InitialStates = InitialStates()
    collect: Collect = Collect()
    audit: Audit = Audit()
    encode: Encode = Encode()
    train: Train = Train()
    evaluate: Evaluate
    replay: Replay = Replay()
    plan: Plan = Plan()
    costs: Costs = Costs()
    claims: Claims = Claims()
    report: Report = Report()
    act: Act = Act()
    base: Base = Base()

    @model_validator(mode="after")
    def _cross(self):
        if self.collect.policy == "learned":
            if self.collect.source != "simulator":
                raise ValueError("collect.policy: 'learned' trains its base on simulator demonstrations; "
                                 "expected collect.source = 'simulator'")
            longest = max([self.benchmark.chunk_length, *self.evaluate.longer_chunks])
            if longest > self.base.chunk:
                raise ValueError(f"base.chunk: the learned base generates {self.base.chunk} actions per call, but "
                                 f"the evaluation executes up to {longest} (benchmark.chunk_length / "
                                 f"evaluate.longer_chunks); expected base.chunk >= {longest}")
        if not self.evaluate.tasks and self.evaluate.latency is None:   # with a latency block: latency runs only
            object.__setattr__(self.evaluate, "tasks",
                               [t for t in self.benchmark.tasks if t not in self.benchmark.exec_horizon])
        for t in self.evaluate.tasks:
            if t not in self.benchmark.tasks:
                raise ValueError(f"evaluate.tasks: '{t}' is not in benchmark.tasks {self.benchmark.tasks}")
        for h in self.evaluate.longer_chunks:
            if h <= self.benchmark.chunk_length:
                raise ValueError(f"evaluate.longer_chunks: expected H' > benchmark.chunk_length "
                                 f"({self.benchmark.chunk_length}), got {h}")
        self._check_latency()
        acts = [b for b in self.evaluate.baselines if b.startswith("act_rho")]
        if acts and not self.act.enabled:
            raise ValueError(f"evaluate.baselines: {acts[0]} needs the ACT baseline trained (set act.enabled = true)")
        for t in self.evaluate.tasks:
            if t in self.benchmark.exec_horizon:
                raise ValueError(f"evaluate.tasks: '{t}' has a benchmark.exec_horizon override; the grid executes "
                                 f"H = {self.benchmark.chunk_length} actions per call (use the latency block)")
        return self

    def _check_latency(self):
        """The latency block's chunk arithmetic (paper App. "LIBERO-Safety x pi0.5": 10 generated, 3 elapsed,
        5 executed; ULAP predicts 5 from the 5 previously executed) and who may use a shorter predictor."""
        lat, H = self.evaluate.latency, self.benchmark.chunk_length
        horizon = self.train.horizon or H
        if not self.evaluate.tasks and lat is None:
            raise ValueError("evaluate.tasks: empty and evaluate.latency is off: nothing to evaluate")
        if horizon != H and self.evaluate.tasks:
            raise ValueError(f"train.horizon: {horizon} differs from benchmark.chunk_length ({H}); the grid executes "
                             f"H actions of each local chunk: only the latency block may use it (evaluate.tasks = [])")
        if lat is None:
            return
        if lat.task not in self.benchmark.tasks:
            raise ValueError(f"evaluate.latency.task: '{lat.task}' is not in benchmark.tasks {self.benchmark.tasks}")
        if not lat.delay_steps < lat.exec_horizon or lat.delay_steps + lat.exec_horizon > H:
            raise ValueError(f"evaluate.latency: expected delay_steps < exec_horizon and delay_steps + exec_horizon <= "
                             f"benchmark.chunk_length ({H}: the VLA's chunk holds the skipped prefix and the executed "
                             f"actions), got {lat.delay_steps} and {lat.exec_horizon}")
        if horizon != lat.exec_horizon:
            raise ValueError(f"evaluate.latency.exec_horizon: expected the predictor horizon {horizon} (train.horizon, "
                             f"else benchmark.chunk_length): ULAP predicts the executed actions from as many previously "
                             f"executed ones, never a padded history (paper: five from five), got {lat.exec_horizon}")
