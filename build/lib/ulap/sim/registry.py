"""The benchmark backends by name (robosuite, MetaWorld, SO-101), each imported on first use.

The registry sits above the interface (ulap/sim/benchmark.py) and the backends that implement it, so
nothing imports back into it; a backend's heavy dependencies (MetaWorld, the SO-101 scene) load only
when that benchmark is asked for: `get_benchmark("robosuite")` does not import MetaWorld.
"""
from __future__ import annotations

from ulap.sim.benchmark import Benchmark, BenchmarkEnv, TaskInfo, closest_error


def _robosuite() -> Benchmark:
    from ulap.sim.robosuite_backend import RobosuiteBenchmark   # imports robosuite
    return RobosuiteBenchmark()


def _metaworld() -> Benchmark:
    from ulap.sim.metaworld_env import MetaWorldBenchmark       # imports metaworld
    return MetaWorldBenchmark()


def _so101() -> Benchmark:
    from ulap.sim.so101_env import SO101Benchmark               # imports the SO-101 scene package
    return SO101Benchmark()


BACKENDS = {"robosuite": _robosuite, "metaworld": _metaworld, "so101": _so101}
_LOADED: dict[str, Benchmark] = {}


def benchmark_names() -> list[str]:
    return sorted(BACKENDS)


def get_benchmark(name: str) -> Benchmark:
    """The benchmark of that name; an unknown name is a one-line ValueError with the closest match."""
    if name not in BACKENDS:
        raise closest_error("benchmark", name, BACKENDS)
    if name not in _LOADED:
        _LOADED[name] = BACKENDS[name]()
    return _LOADED[name]


def get_task(benchmark: str, task: str) -> TaskInfo:
    """A task's description; unknown benchmark or task names give one-line closest-match errors."""
    return get_benchmark(benchmark).task(task)


def make_env(benchmark: str, task: str, camera_size: int = 224, **kwargs) -> BenchmarkEnv:
    return get_benchmark(benchmark).make_env(task, camera_size, **kwargs)
