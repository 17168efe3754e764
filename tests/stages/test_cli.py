"""What the `ulap` command loads: a worker started by `spawn` imports the command's module as its main
module, so that module loads no stage; the stages load no simulator package until one is built."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _loaded(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys\nprint(' '.join(sorted({m.split('.')[0] "
                          "for m in sys.modules})))"], cwd=ROOT, capture_output=True, text=True, timeout=120, check=True)
    return set(out.stdout.split())


def test_a_spawned_worker_of_the_command_loads_no_stage_and_no_heavy_library():
    # what multiprocessing's spawn does with the parent's main module `stages.cli`
    loaded = _loaded("import runpy; runpy.run_module('stages.cli', run_name='__mp_main__')")
    assert "stages" in loaded and not loaded & {"torch", "mujoco", "robosuite", "numba"}
    assert "ulap" not in loaded


def test_the_stages_load_no_simulator_package_until_one_is_built():
    loaded = _loaded("import importlib, pkgutil, stages\n"
                     "for m in pkgutil.iter_modules(stages.__path__): importlib.import_module('stages.' + m.name)")
    assert not loaded & {"robosuite", "numba", "metaworld", "cvxpy", "vl_convert"}
