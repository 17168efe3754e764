"""The manifest schema: one registry of typed, frozen settings (unknown keys rejected), one module per
manifest section, named after the stage it configures (stages/evaluate.py reads [evaluate], defined in
stages/config/evaluate.py); the sections every chain shares are in stages/config/benchmark.py and the
checks across sections in stages/config/manifest.py."""
from stages.config.act import Act
from stages.config.audit import Audit
from stages.config.base import Base
from stages.config.benchmark import Experiment, DisturbanceSettings, Benchmark, InitialStates
from stages.config.claims import Claims
from stages.config.collect import LeRobotImport, Collect
from stages.config.costs import Costs
from stages.config.encode import Encode
from stages.config.evaluate import Latency, Evaluate
from stages.config.manifest import ManifestSchema
from stages.config.plan import Plan
from stages.config.replay import Replay
from stages.config.report import Report
from stages.config.section import Section
from stages.config.train import TrainModel, Train

__all__ = ["Act", "Audit", "Base", "Benchmark", "Claims", "Collect", "Costs", "DisturbanceSettings", "Encode", "Evaluate", "Experiment", "InitialStates", "Latency", "LeRobotImport", "ManifestSchema", "Plan", "Replay", "Report", "Section", "Train", "TrainModel"]
