"""The `ulap` command: the engine's run/status/verify/show/gc plus the method library's tools.

`--project DIR` (anywhere on the line) picks the project folder (stages/app.py project_root)."""
from __future__ import annotations

import importlib
import sys

from pipeline.cli import main as pipeline_main

TOOLS = {
    "schedule": ("print a scheduler's V/L decision string", "ulap.cli.schedule"),
    "params": ("trainable parameters of a ULAP preset, per module", "ulap.cli.params"),
    "claims": ("audit the paper's reported numbers against their primitives", "ulap.cli.claims"),
    "energy": ("idle-subtracted energy per call from a power trace", "ulap.cli.energy"),
    "view": ("convert an episode MCAP into a rerun recording", "ulap.cli.view"),
    "serve": ("serve a policy over the openpi websocket protocol", "ulap.cli.serve"),
    "proxy": ("VLA-ULAP as a transparent openpi proxy in front of a VLA server", "ulap.deploy.proxy"),
    "plan": ("fleet planner: local fraction per task under a server budget", "ulap.cli.plan"),
    "export": ("export a collect/evaluate artifact as a LeRobot v3.0 dataset", "ulap.cli.export"),
    "init": ("make a project folder (manifests, artifact store, reports) for an installed pipeline", "stages.project"),
}


def _tool(module: str):
    def run(argv: list[str]) -> int:
        return importlib.import_module(module).cli_main(argv)
    return run


def split_project(argv: list[str]) -> tuple[str | None, list[str]]:
    """`--project DIR` (or `--project=DIR`), wherever it stands in argv, and the rest of argv."""
    rest, project, i = [], None, 0
    while i < len(argv):
        a = argv[i]
        if a == "--project":
            if i + 1 >= len(argv):
                raise SystemExit("ulap: error: --project needs a folder")
            project, i = argv[i + 1], i + 2
            continue
        if a.startswith("--project="):
            project = a.split("=", 1)[1]
        else:
            rest.append(a)
        i += 1
    return project, rest


def main(argv: list[str] | None = None) -> int:
    # imported here, not at the top: a worker process started by `spawn` imports the `ulap` script (this
    # module) as its main module, and should not load the stages' libraries (torch, MuJoCo) with it
    from stages.app import build_app

    project, argv = split_project(list(sys.argv[1:] if argv is None else argv))
    app = build_app(project)
    app.tools = {name: (help_text, _tool(mod)) for name, (help_text, mod) in TOOLS.items()}
    return pipeline_main(app, argv)


if __name__ == "__main__":
    sys.exit(main())
