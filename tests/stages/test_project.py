"""The project folder is the user's, never the installed code's: where `ulap` looks for manifests, keeps its
store, reports and crash logs, and how `ulap init` makes one (stages/app.py, stages/project.py)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline import App
from stages.app import PROJECT_MARKER, ROOT, build_app, packaged_manifests, project_root
from stages.cli import split_project
from stages.project import cli_main, init_project


@pytest.fixture
def away(tmp_path, monkeypatch):
    """A working directory outside any project, with ULAP_PROJECT unset."""
    monkeypatch.delenv("ULAP_PROJECT", raising=False)
    monkeypatch.delenv("ULAP_ARTIFACTS", raising=False)
    monkeypatch.delenv("ULAP_REPORTS", raising=False)
    d = tmp_path / "elsewhere"
    d.mkdir()
    monkeypatch.chdir(d)
    return d


def test_project_is_flag_then_env_then_nearest_marker_then_the_working_directory(away, tmp_path, monkeypatch):
    assert project_root() == away
    proj = tmp_path / "proj"
    (proj / "deep" / "er").mkdir(parents=True)
    (proj / PROJECT_MARKER).write_text("[project]\n")
    monkeypatch.chdir(proj / "deep" / "er")
    assert project_root() == proj
    monkeypatch.setenv("ULAP_PROJECT", str(away))
    assert project_root() == away
    assert project_root(tmp_path) == tmp_path


def test_a_source_checkout_is_its_own_project(monkeypatch):
    monkeypatch.delenv("ULAP_PROJECT", raising=False)
    monkeypatch.chdir(ROOT / "ulap" / "report")
    assert project_root() == ROOT


def test_store_reports_and_manifests_live_in_the_project(away):
    app = build_app(away)
    assert (app.project, app.store_dir, app.reports_dir) == (away, away / "artifacts", away / "reports")
    assert app.manifests_dir == packaged_manifests()          # no manifests/ of its own: the packaged ones
    assert app.root == ROOT                                   # the code stays where it is
    init_project(away)
    assert build_app(away).manifests_dir == away / "manifests"


def test_init_copies_the_packaged_manifests_and_keeps_edits(away):
    names = init_project(away)
    packaged = sorted(p.name for p in packaged_manifests().glob("*.toml"))
    assert names == packaged and "smoke.toml" in names and "default.toml" in names
    for n in names:
        assert (away / "manifests" / n).read_bytes() == (packaged_manifests() / n).read_bytes()
    assert (away / PROJECT_MARKER).is_file() and (away / "artifacts").is_dir() and (away / "reports").is_dir()
    init_project(away)                                        # unchanged copies: a second init is fine
    (away / "manifests" / "smoke.toml").write_text("# mine\n")
    with pytest.raises(ValueError, match="smoke.toml differ from the packaged manifests.*--force"):
        init_project(away)
    assert (away / "manifests" / "smoke.toml").read_text() == "# mine\n"   # nothing overwritten
    assert cli_main([str(away)]) == 2
    assert cli_main([str(away), "--force"]) == 0
    assert (away / "manifests" / "smoke.toml").read_bytes() == (packaged_manifests() / "smoke.toml").read_bytes()


def test_init_refuses_a_file_as_the_project(away):
    (away / "f").write_text("x")
    with pytest.raises(ValueError, match="is not a folder"):
        init_project(away / "f")


def test_project_flag_anywhere_on_the_line():
    assert split_project(["run", "--project", "/p", "-m", "smoke"]) == ("/p", ["run", "-m", "smoke"])
    assert split_project(["--project=/q", "status"]) == ("/q", ["status"])
    assert split_project(["status"]) == (None, ["status"])
    with pytest.raises(SystemExit, match="--project needs a folder"):
        split_project(["status", "--project"])


def test_relative_data_files_prefer_the_project_then_the_shipped_copy(away):
    app = build_app(away)
    rel = "ulap/analysis/device_costs.toml"
    assert app.data_path(rel) == ROOT / rel                   # the project has none: the code's copy
    (away / "ulap" / "analysis").mkdir(parents=True)
    (away / rel).write_text("# my profiles\n")
    assert app.data_path(rel) == away / rel                   # the project's own wins
    assert app.data_path("missing.toml") == away / "missing.toml"   # errors name the project's path
    assert app.data_path(str(ROOT / rel)) == ROOT / rel


def test_data_labels_are_the_same_for_a_checkout_and_an_installation(tmp_path, monkeypatch):
    """A packaged table and an installed distribution's weights get one label whether the code is a
    checkout with its own virtual environment or site-packages itself, so both give one key."""
    checkout, site_a = tmp_path / "repo", tmp_path / "repo" / ".venv" / "lib" / "site-packages"
    site_b, project = tmp_path / "env" / "site-packages", tmp_path / "proj"
    for site, code in ((site_a, checkout), (site_b, site_b)):
        (site / "weights_pkg" / "models").mkdir(parents=True)
        (code / "ulap" / "analysis").mkdir(parents=True, exist_ok=True)
    project.mkdir()
    monkeypatch.setattr(sys, "path", [str(checkout), str(site_a), str(site_b)])
    a = App(name="t", root=checkout, stages=[], schema=dict, packages=("ulap",))
    b = App(name="t", root=site_b, project=project, stages=[], schema=dict, packages=("ulap",))
    table = "ulap/analysis/device_costs.toml"
    assert a.portable_label(checkout / table) == b.portable_label(site_b / table) == table
    assert a.portable_label(site_a / "weights_pkg" / "models") == b.portable_label(site_b / "weights_pkg" / "models") \
        == "sys.path:weights_pkg/models"
    assert b.portable_label(project / "data" / "x") == "data/x"
    assert a.portable_label(checkout / "data" / "x") == "data/x"


def test_status_from_another_folder_with_the_project_flag(away):
    init_project(away / "p")
    env = {k: v for k, v in os.environ.items() if k not in ("ULAP_PROJECT", "ULAP_ARTIFACTS", "ULAP_REPORTS")}
    proc = subprocess.run([sys.executable, "-m", "stages.cli", "--project", str(away / "p"), "status", "--manifest", "smoke"],
                          cwd=away, env=dict(env, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-800:]
    assert proc.stdout.split()[:2] == ["base", "missing"]
    assert not (away / "artifacts").exists()                  # nothing written outside the project
