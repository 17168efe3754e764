"""pyproject.toml declares what `pip install .` needs; requirements.txt is the exact lock the Makefile
installs. Every declared dependency is pinned in the lock, and every pin satisfies its declared range."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]


NO_DEPS_EXTRAS = ("metaworld", "openpi")   # installed --no-deps by the Makefile, not resolved with the lock


def declared(extras_without=NO_DEPS_EXTRAS) -> dict[str, Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"]) + [r for name, extra in project["optional-dependencies"].items()
                                            if name not in extras_without for r in extra]
    return {canonicalize_name(Requirement(r).name): Requirement(r) for r in reqs}


def test_the_no_deps_extras_are_what_the_makefile_installs_without_dependencies():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    makefile = (ROOT / "Makefile").read_text()
    for name in NO_DEPS_EXTRAS:
        for r in extras[name]:
            assert f"--no-deps {r}" in makefile, f"pyproject extra '{name}': {r} is not installed --no-deps by the Makefile"


def pinned() -> dict[str, str]:
    out = {}
    for line in (ROOT / "requirements.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            req = Requirement(line)
            (spec,) = req.specifier
            assert spec.operator == "==", f"requirements.txt: {line}: expected an exact pin"
            out[canonicalize_name(req.name)] = spec.version
    return out


def test_every_declared_dependency_is_pinned_within_its_range():
    pins = pinned()
    for name, req in declared().items():
        assert name in pins, f"{name} is declared in pyproject.toml but not pinned in requirements.txt"
        assert req.specifier.contains(pins[name], prereleases=True), f"{name}=={pins[name]} is outside {req.specifier}"


def test_every_pin_is_declared():
    extra = sorted(set(pinned()) - set(declared()))
    assert not extra, f"pinned in requirements.txt but not declared in pyproject.toml: {extra}"


def test_package_data_ships_the_tables_the_library_reads():
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["ulap"]
    for rel in ("analysis/device_costs.toml", "report/claims_ledger.toml"):
        assert (ROOT / "ulap" / rel).is_file() and any(Path(rel).match(p) for p in data), rel


# ---- what the wheel holds and what an installed copy runs ------------------------------------------------

def test_the_listed_packages_are_the_packages_on_disk():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {".".join(p.parent.relative_to(ROOT).parts)
               for top in ("pipeline", "stages", "ulap") for p in (ROOT / top).rglob("__init__.py")}
    assert set(setuptools["packages"]) == on_disk | {"stages.manifests"}
    assert setuptools["package-dir"] == {"stages.manifests": "manifests"}


def _build_wheel(tmp_path: Path) -> Path:
    """The wheel, built from a copy of the sources: setuptools writes build/ beside pyproject.toml, which
    must not land in the checkout (nor a stale build/ there leak into the wheel)."""
    src, out = tmp_path / "src", tmp_path / "wheel"
    skip = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("pipeline", "stages", "ulap", "manifests"):
        shutil.copytree(ROOT / name, src / name, ignore=skip)
    shutil.copy2(ROOT / "pyproject.toml", src / "pyproject.toml")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(out), str(src)], check=True, capture_output=True, text=True, timeout=600)
    (wheel,) = out.glob("vla_ulap-*.whl")
    return wheel


@pytest.mark.slow
def test_the_wheel_ships_every_module_manifest_and_table(tmp_path):
    wheel = _build_wheel(tmp_path)
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        for top in ("pipeline", "stages", "ulap"):
            for p in (ROOT / top).rglob("*.py"):
                assert p.relative_to(ROOT).as_posix() in names, p
        for m in (ROOT / "manifests").glob("*.toml"):
            assert z.read(f"stages/manifests/{m.name}") == m.read_bytes(), m.name
        for rel in ("ulap/analysis/device_costs.toml", "ulap/report/claims_ledger.toml"):
            assert z.read(rel) == (ROOT / rel).read_bytes(), rel


@pytest.mark.slow
def test_an_installed_copy_runs_from_a_project_folder_with_the_checkouts_keys(tmp_path):
    """The wheel in a fresh virtual environment (its dependencies taken from this one's site-packages, not
    this checkout): `ulap init`, then status of the smoke chain. Against ULAP_SMOKE_REFERENCE (a store the
    checkout built) every stage is up to date, i.e. an installed copy computes the checkout's keys; the
    claims audit runs in the project's own store."""
    wheel = _build_wheel(tmp_path)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    # this environment's packages as a plain path entry: a .pth line adds no further .pth files, so the
    # checkout's editable finder stays out and `import stages` must come from the wheel
    (Path(site) / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                   check=True, capture_output=True, text=True, timeout=600)
    proj = tmp_path / "proj"
    env = {k: v for k, v in os.environ.items() if not k.startswith("ULAP_") and k != "PYTHONPATH"}
    env["MUJOCO_GL"] = "egl"
    ulap = str(venv / "bin" / "ulap")

    def run(*args, cwd=proj, extra=None):
        return subprocess.run([ulap, *args], cwd=cwd, env=dict(env, **(extra or {})), capture_output=True,
                              text=True, timeout=900)

    where = subprocess.run([str(py), "-c", "import stages; print(stages.__file__)"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, check=True).stdout.strip()
    assert where.startswith(site), where
    r = run("init", str(proj), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (proj / "manifests" / "smoke.toml").read_bytes() == (ROOT / "manifests" / "smoke.toml").read_bytes()
    r = run("status", "--manifest", "smoke")
    assert r.returncode == 0, r.stderr[-2000:]
    assert not any(Path(site).glob("*crash*")) and not (Path(site) / "artifacts").exists()
    reference = os.environ.get("ULAP_SMOKE_REFERENCE")
    if reference:
        r = run("status", "--manifest", "smoke", extra={"ULAP_ARTIFACTS": reference})
        assert r.returncode == 0, r.stderr[-2000:]
        out = r.stdout + r.stderr
        assert "up-to-date" in out and not any(w in out for w in ("stale", "missing", "invalid")), out[-3000:]
    r = run("run", "claims", "--manifest", "smoke", "--workers", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    assert any((proj / "artifacts").rglob("*")), "the claims audit wrote nothing into the project's store"
