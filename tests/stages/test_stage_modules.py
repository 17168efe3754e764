"""Each stage module, called directly (not through the engine) on the inputs and parameters recorded in a
smoke store, writes the same non-volatile bytes and the same counts as the artifact the engine built.

The store is ULAP_SMOKE_REFERENCE (.ci/run builds it) or, without one, the smoke base chain and the
robosuite learned base built here.
Items run in this process, one after another, so a module whose output depended on the executor, the
worker count or anything outside its recorded inputs and parameters would fail here. Each map call's
placement (fresh or retired workers, `PLACEMENT`) is checked too."""
from __future__ import annotations

import hashlib
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.params import params_view
from pipeline.stage import Context, InputArtifact, ManifestGuard

ROOT = Path(__file__).resolve().parents[2]
# every stage but the gathering ones (report, variants: their inputs are every chain's) and the slow
# closed-loop ones (collect, evaluate), which the determinism tests rebuild end to end
STAGES = ["base", "audit", "encode", "train", "act", "replay", "plan", "costs", "figures", "claims"]
CASES = [(s, "") for s in STAGES] + [("base", "robosuite_learned")]   # (stage, chain): a learned base too
# where each stage's map calls run, by desc: `fresh` (new workers: nothing an earlier map left sits under
# them) and `retire` (closed after: what they load sits under nothing after them). Worker memory depends
# on these, and no output bytes do, so only this check would notice one dropped.
PLACEMENT = {
    "train": {"members": {"fresh", "retire"}},
    "figures": {"figures": {"retire"}},
    "plan": {"fleet plan": {"retire"}},
    "costs": {"latencies": {"fresh"}},
    "act": {"ACT training": {"fresh"}},
    "base:robosuite_learned": {"demonstration features": {"fresh"}, "base training": {"fresh"}},
}


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    reference = os.environ.get("ULAP_SMOKE_REFERENCE")
    if reference and Path(reference).is_dir():
        return Path(reference)
    root = tmp_path_factory.mktemp("smoke")
    env = dict(os.environ, ULAP_ARTIFACTS=str(root / "artifacts"), ULAP_REPORTS=str(root / "reports"), MUJOCO_GL="egl")
    proc = subprocess.run([sys.executable, "-m", "stages.cli", "run", "--manifest", "smoke", "figures", "claims", "plan",
                           "base:robosuite_learned"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=2400)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return root / "artifacts"


def _meta(store: Path, stage: str, key: str) -> dict:
    return json.loads((store / stage / key[:16] / "manifest.json").read_text())


def _input(store: Path, label: str, key: str) -> InputArtifact:
    meta = _meta(store, label, key)
    volatile = frozenset(meta.get("volatile", ()))
    return InputArtifact(stage=label, key=key, path=store / label / key[:16],
                         files={rel: o["sha256"] for rel, o in meta["outputs"].items() if rel not in volatile},
                         counts=meta["counts"], volatile=volatile)


class _Named:
    def __init__(self, name: str):
        self.name = name


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.slow
@pytest.mark.parametrize("stage,chain", CASES)
def test_stage_module_reproduces_its_artifact(stage, chain, store, tmp_path):
    reproduce(stage, chain, store, tmp_path / "out")


@pytest.mark.slow
@pytest.mark.parametrize("order", [("encode", "train"), ("train", "encode")])
def test_two_stages_in_one_process_reproduce_their_artifacts_in_either_order(order, store, tmp_path):
    """No stage leaves process-global state (torch threads, RNG, dtype) that changes the next one's bytes:
    encode and train, one after the other in this process, both ways round (F1 was encode's thread count
    changing train's risk calibration)."""
    for stage in order:
        reproduce(stage, "", store, tmp_path / stage)


def reproduce(stage: str, chain: str, store: Path, out: Path) -> None:
    """Run the stage module on the store's recorded inputs into `out`; assert it matches the artifact."""
    from stages.app import STAGES as DAG

    spec = next(s for s in DAG if s.name == stage)
    latest = store / stage / (f"latest-smoke@{chain}.json" if chain else "latest-smoke.json")
    meta = _meta(store, stage, json.loads(latest.read_text())["key"])
    inputs = {label: _input(store, label, key) for label, key in meta["input_keys"].items()}
    out.mkdir()
    placed: dict[str, set] = {}

    def mapper(fn, items, desc, **kw):
        placed.setdefault(desc.removeprefix(f"{stage}: "), set()).update(k for k, v in kw.items() if v)
        return [fn(i) for i in items]

    ctx = Context(stage=stage, out=out, params=params_view(meta["parts"]["params"], stage),
                  manifest=ManifestGuard(_Named(meta["manifest"]), stage, spec.reads_manifest_name),
                  inputs=inputs, mapper=mapper, key=meta["key"], root=ROOT,
                  variant=meta.get("variant", ""), declared=(*spec.outputs, *spec.optional_outputs))
    module, _, function = spec.run.partition(":")
    getattr(importlib.import_module(module), function)(ctx)

    volatile = set(meta.get("volatile", ()))
    assert sorted(ctx.volatile) == sorted(volatile)
    want = {rel: o["sha256"] for rel, o in meta["outputs"].items() if rel not in volatile}
    got = {p.relative_to(out).as_posix(): _sha(p) for p in sorted(out.rglob("*")) if p.is_file()
           and p.relative_to(out).as_posix() not in volatile}
    assert sorted(got) == sorted(want), f"{stage}: files differ: {sorted(set(got) ^ set(want))[:5]}"
    differ = [rel for rel in want if got[rel] != want[rel]]
    assert not differ, f"{stage}: bytes differ: {differ[:5]}"
    if stage != "costs":   # costs' counts include this machine's latencies (its volatile measurement)
        assert ctx.counts == meta["counts"]
    want_placed = PLACEMENT.get(f"{stage}:{chain}" if chain else stage, {})
    assert {d: k for d, k in placed.items() if k} == want_placed, f"{stage}: map placement {placed}"
