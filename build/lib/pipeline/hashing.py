"""Canonical JSON and sha256 helpers shared by keys, manifests and verification."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

CHUNK = 1 << 20


def canonical_json(obj) -> str:
    """Sorted keys, no whitespace, UTF-8; NaN/inf refused so keys are well defined."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False, default=_default)


def _default(obj):
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if hasattr(obj, "item"):  # numpy scalar
        return obj.item()
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(CHUNK):
            h.update(block)
    return h.hexdigest()


def key_of(parts: dict) -> str:
    """sha256 over delimited canonical JSON of the named parts (sorted by name)."""
    h = hashlib.sha256()
    for name in sorted(parts):
        blob = canonical_json(parts[name]).encode("utf-8")
        h.update(name.encode("utf-8") + b"\x00" + str(len(blob)).encode() + b"\x00" + blob + b"\x00")
    return h.hexdigest()


def check_finite(obj, where: str = "") -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"{where}: non-finite number {obj}")
    if isinstance(obj, dict):
        for k, v in obj.items():
            check_finite(v, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            check_finite(v, f"{where}[{i}]")
