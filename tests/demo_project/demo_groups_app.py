"""The demonstration DAG with two instance groups and an order-only dependency:
numbers -> squares -> total, `check` (numbers) before squares as an order-only gate,
`compare` gathering [variants.*] only, `overview` gathering [suites.*] only."""
import dataclasses
import sys

from demo.stage_compare import run as run_compare
from demo.stage_gate import run as run_check
from demo_app import APP as BASE_APP

from pipeline import Stage
from pipeline.cli import main as pipeline_main

numbers, squares, total = BASE_APP.stages
APP = dataclasses.replace(BASE_APP, instance_groups=("suites", "variants"), stages=[
    numbers,
    Stage("check", run_check, params=("numbers", "total.label")),
    dataclasses.replace(squares, after=("check",)),
    total,
    Stage("compare", run_compare, deps_all_variants=("total",), gather_groups=("variants",), params=("total.label",)),
    Stage("overview", run_compare, deps_all_variants=("total",), gather_groups=("suites",), params=("total.label",)),
])

if __name__ == "__main__":
    sys.exit(pipeline_main(APP))
