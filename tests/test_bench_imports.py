"""The benchmarks never run in the test suite, so a renamed project function would break `make bench`
unseen: every name a bench script imports from the project, at module level or inside a function,
must exist."""
import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("ulap", "pipeline", "stages")
SCRIPTS = sorted((ROOT / "bench").glob("*.py"))


def project_imports(path: Path) -> list[tuple[str, str | None, int]]:
    """(module, name or None for `import module`, line) of every project import in a script."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] in PROJECT:
            out += [(node.module, a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names if a.name.split(".")[0] in PROJECT]
    return out


def test_there_are_bench_scripts_importing_the_project():
    assert len(SCRIPTS) >= 5 and any(project_imports(p) for p in SCRIPTS)


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.name)
def test_every_project_name_a_bench_imports_exists(path):
    missing = []
    for module, name, line in project_imports(path):
        mod = importlib.import_module(module)
        if name is not None and not hasattr(mod, name):
            try:
                importlib.import_module(f"{module}.{name}")   # a submodule
            except ImportError:
                missing.append(f"{path.name}:{line}: {module}.{name}")
    assert not missing, missing


def test_a_missing_name_is_found(tmp_path):
    script = tmp_path / "bench_x.py"
    script.write_text("def f():\n    from ulap.sim.robosuite_tasks import get_task\n")
    (module, name, line), = project_imports(script)
    assert (module, name, line) == ("ulap.sim.robosuite_tasks", "get_task", 2)
    assert not hasattr(importlib.import_module(module), name)
