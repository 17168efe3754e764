"""The whole manifest: every section, and the checks that span sections."""
from __future__ import annotations

from pydantic import model_validator

from stages.config.act import Act
from stages.config.audit import Audit
from stages.config.base import Base
from stages.config.benchmark import Experiment, Benchmark, InitialStates
from stages.config.claims import Claims
from stages.config.collect import Collect
from stages.config.costs import Costs
from stages.config.encode import Encode
from stages.config.evaluate import Evaluate
from stages.config.plan import Plan
from stages.config.replay import Replay
from stages.config.report import Report
from stages.config.section import Section
from stages.config.train import Train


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
