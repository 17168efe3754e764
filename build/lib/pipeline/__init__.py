"""Generic experiment engine: a DAG of stages, content-hashed artifacts, locks, executors, CLI.

It knows nothing about robots; an application hands it an `App` (stages, manifest schema, paths).
"""
from pipeline.app import ENGINE_FORMAT, App
from pipeline.errors import CheckFailed, PipelineError
from pipeline.params import DataPath
from pipeline.stage import Context, Stage

__all__ = ["App", "CheckFailed", "Context", "DataPath", "ENGINE_FORMAT", "PipelineError", "Stage"]
