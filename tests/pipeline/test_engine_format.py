"""ENGINE_FORMAT must change whenever engine code that shapes keys or artifacts changes.

Engine code is deliberately not part of every key (a refactor would invalidate hours of artifacts);
instead this test pins the normalized syntax trees (comments, docstrings and formatting ignored) of
the modules that compute keys, hash files, build the stage context and publish artifacts, together
with ENGINE_FORMAT. When it fails: if the change can alter any key or any artifact byte, bump
ENGINE_FORMAT in pipeline/app.py; then put the printed (format, hash) pair into PINNED.
"""
from pathlib import Path

from pipeline.app import ENGINE_FORMAT
from pipeline.codehash import normalized_hash
from pipeline.hashing import sha256_text

PIPELINE = Path(__file__).resolve().parents[2] / "pipeline"
# cli, explain (status text), maintenance (verify/gc/show), locks, progress, errors: not artifact-shaping
SHAPING = ("app.py", "codehash.py", "engine.py", "environment.py", "executors.py", "hashing.py",
           "manifest.py", "params.py", "ray_cluster.py", "ray_transfer.py", "stage.py", "statcache.py", "store.py")
PINNED = (4, '4bb7287811a1ade5822f1d48c2d8c723141e48d03ca465f329b6ed13fe2da46c')


def shaping_hash() -> str:
    return sha256_text("".join(f"{name}\0{normalized_hash(PIPELINE / name)}\n" for name in SHAPING))


def test_engine_format_pinned_with_the_code_that_shapes_artifacts():
    now = (ENGINE_FORMAT, shaping_hash())
    if now == PINNED:
        return
    if ENGINE_FORMAT == PINNED[0]:
        raise AssertionError(
            f"pipeline code that shapes keys or artifacts changed ({', '.join(SHAPING)}): bump ENGINE_FORMAT in "
            f"pipeline/app.py if the change can alter a key or an artifact byte, then set PINNED = {now!r} in {__file__}")
    raise AssertionError(f"ENGINE_FORMAT is {ENGINE_FORMAT}, pinned {PINNED[0]}: set PINNED = {now!r} in {__file__}")


def test_every_module_is_classified():
    others = {"__init__.py", "cli.py", "errors.py", "explain.py", "locks.py", "maintenance.py", "memory.py", "progress.py"}
    assert {p.name for p in PIPELINE.glob("*.py")} == set(SHAPING) | others, \
        "new pipeline module: add it to SHAPING (if it can change keys or artifact bytes) or to the others"
