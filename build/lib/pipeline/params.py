"""Stage parameters: declared dotted keys, canonical values, read-only views, data-path fields.

A stage declares the manifest keys it reads (`Stage.params`, dotted: "collect.policy"; a key naming
a table means its whole subtree). Only those values enter its key, after the app's
`canonicalize(dotted_key, value)` hook, and only those reach the stage: `ctx.params` is a read-only
nested mapping in which reading anything undeclared raises a PipelineError naming stage and key.

`DataPath` marks a manifest field holding a file or directory path whose *content* enters the key
of every stage that declares the field (directly or through an enclosing table).
"""
from __future__ import annotations

import json
import typing
from typing import Annotated, Any, Callable

from pipeline.errors import PipelineError
from pipeline.hashing import canonical_json


class _DataPathMarker:
    def __repr__(self) -> str:
        return "pipeline.DataPath"


DATA_PATH = _DataPathMarker()
DataPath = Annotated[str, DATA_PATH]   # use as a pydantic field type: `theia_path: DataPath`


def normalize_keys(keys) -> tuple[str, ...]:
    """Sorted, de-duplicated, with keys inside another declared table dropped ("a" covers "a.b")."""
    keys = sorted(set(keys))
    out = []
    for k in keys:
        if not k or any(not part for part in k.split(".")):
            raise ValueError(f"parameter key {k!r}: expected dotted names like 'section.field'")
        if not any(k.startswith(o + ".") for o in out):
            out.append(k)
    return tuple(out)


_MISSING = object()


def lookup(data: dict, dotted: str):
    """Value at `dotted`; None when an enclosing table is None (an unset optional section);
    _MISSING when a key does not exist."""
    node = data
    for part in dotted.split("."):
        if node is None:
            return None
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    return node


def canonical_values(data: dict, keys: tuple[str, ...], canonicalize: Callable[[str, Any], Any] | None,
                     where: str, stage: str) -> dict[str, Any]:
    """{dotted key: canonical value} for the declared keys."""
    out = {}
    for k in keys:
        value = lookup(data, k)
        if value is _MISSING:
            raise PipelineError(f"{where}: stage '{stage}' declares parameter '{k}', which the manifest does not have")
        value = _canon(k, value, canonicalize) if canonicalize else value
        try:
            out[k] = json.loads(canonical_json(value))   # a private copy, proven hashable
        except (TypeError, ValueError) as exc:
            raise PipelineError(f"{where}: {k}: value {value!r} cannot enter a key ({exc}); parameters "
                                f"(after App.canonicalize) must be JSON data") from None
    return out


def _canon(dotted: str, value, hook):
    """Post-order: a table's children are canonical before the hook sees the table itself."""
    if isinstance(value, dict):
        value = {k: _canon(f"{dotted}.{k}", v, hook) for k, v in value.items()}
    return hook(dotted, value)


def nest(flat: dict[str, Any]) -> dict:
    """{"a.b": 1, "c": {...}} -> {"a": {"b": 1}, "c": {...}}."""
    out: dict = {}
    for k, v in flat.items():
        node = out
        parts = k.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return out


class ParamView(dict):
    """Read-only nested parameters of one stage.

    A table declared as a whole behaves like a plain (read-only) dict. A table of which only some
    keys were declared raises PipelineError for any other key, so a stage cannot read a value that
    is not in its key. `dict(view)` / `view.copy()` give plain mutable copies; views pickle and
    serialise to JSON like dicts.
    """

    __slots__ = ("_declared", "_prefix", "_stage", "_whole")

    def __init__(self, data: dict, stage: str, prefix: str = "", whole: bool = False,
                 declared: frozenset = frozenset()):
        super().__init__()
        self._stage, self._prefix, self._whole, self._declared = stage, prefix, whole, declared
        for k, v in data.items():
            full = f"{prefix}{k}"
            child_whole = whole or full in declared
            dict.__setitem__(self, k, _wrap(v, stage, f"{full}.", child_whole, declared))

    def _undeclared(self, key):
        return PipelineError(f"stage '{self._stage}' read parameter '{self._prefix}{key}' that it did not declare "
                             f"(add it to Stage.params)")

    def __getitem__(self, key):
        if dict.__contains__(self, key):
            return dict.__getitem__(self, key)
        if self._whole:
            raise KeyError(key)
        raise self._undeclared(key)

    def get(self, key, default=None):
        if dict.__contains__(self, key) or self._whole:
            return dict.get(self, key, default)
        raise self._undeclared(key)

    def __contains__(self, key):
        if dict.__contains__(self, key) or self._whole:
            return dict.__contains__(self, key)
        raise self._undeclared(key)

    def _readonly(self, *a, **k):
        raise PipelineError(f"stage '{self._stage}': parameters are read-only (copy with dict(...) to modify)")

    __setitem__ = __delitem__ = clear = pop = popitem = setdefault = update = __ior__ = _readonly

    def __reduce__(self):
        return (ParamView, (plain(self), self._stage, self._prefix, self._whole, self._declared))

    def __repr__(self):
        return f"ParamView({dict.__repr__(self)})"


def _wrap(v, stage, prefix, whole, declared):
    if isinstance(v, dict):
        return ParamView(v, stage, prefix, whole, declared)
    if isinstance(v, list):
        return [_wrap(x, stage, prefix, True, declared) for x in v]
    return v


def plain(v):
    if isinstance(v, dict):
        return {k: plain(x) for k, x in dict.items(v)}
    if isinstance(v, list):
        return [plain(x) for x in v]
    return v


def params_view(flat: dict[str, Any], stage: str) -> ParamView:
    return ParamView(nest(flat), stage, "", False, frozenset(flat))


# ---- schema walking --------------------------------------------------------------------------
def _model_of(ann):
    if hasattr(ann, "model_fields"):
        return ann
    for arg in typing.get_args(ann) or ():
        found = _model_of(arg)
        if found is not None:
            return found
    return None


def field_annotation(schema, dotted: str):
    """The annotation of `dotted` in a pydantic schema; raises KeyError naming the first unknown part;
    returns typing.Any below a field that is not a model (a free-form table)."""
    model, ann = schema, schema
    for i, part in enumerate(dotted.split(".")):
        fields = getattr(model, "model_fields", None)
        if fields is None:
            return Any
        if part not in fields:
            raise KeyError(".".join(dotted.split(".")[: i + 1]))
        f = fields[part]
        ann = Annotated[(f.annotation, *f.metadata)] if f.metadata else f.annotation
        model = _model_of(f.annotation)
        if model is None and i < len(dotted.split(".")) - 1:
            return Any
    return ann


def _is_data_path(ann) -> bool:
    return typing.get_origin(ann) is Annotated and any(m is DATA_PATH for m in ann.__metadata__)


def data_path_values(ann, value, dotted: str) -> list[tuple[str, str]]:
    """(label, path) for every DataPath value inside `value`, whose schema annotation is `ann`."""
    out: list[tuple[str, str]] = []
    _walk(ann, value, dotted, out)
    return out


def _walk(ann, value, label, out) -> None:
    if value is None or ann is Any or ann is None:
        return
    if _is_data_path(ann):
        if isinstance(value, str) and value:   # "" means unset, like None
            out.append((label, value))
        return
    origin = typing.get_origin(ann)
    args = typing.get_args(ann)
    if origin is Annotated:
        _walk(args[0], value, label, out)
        return
    if hasattr(ann, "model_fields") and isinstance(value, dict):
        for name, f in ann.model_fields.items():
            if name in value:
                sub = Annotated[(f.annotation, *f.metadata)] if f.metadata else f.annotation
                _walk(sub, value[name], f"{label}.{name}", out)
        return
    if origin in (list, tuple, set, frozenset) and isinstance(value, list):
        inner = args[0] if args else Any
        for i, v in enumerate(value):
            _walk(args[i] if origin is tuple and len(args) == len(value) else inner, v, f"{label}[{i}]", out)
        return
    if origin is dict and isinstance(value, dict):
        inner = args[1] if len(args) == 2 else Any
        for k, v in value.items():
            _walk(inner, v, f"{label}.{k}", out)
        return
    if args:   # Union / Optional: whichever member matches the value
        for a in args:
            if a is type(None):
                continue
            before = len(out)
            _walk(a, value, label, out)
            if len(out) > before:
                return
