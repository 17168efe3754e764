"""Manifests: TOML experiment definitions validated by the app's pydantic schema.

Every error is one line: `<file>: <key.path>: <what was expected>` (unknown keys get the closest
valid key suggested, openpi style).

A manifest may start with `extends = "NAME"` (a manifest in the same directory, or a path relative
to the file): the parent is loaded first (it may extend another; cycles are rejected), the child's
tables are merged into it key by key (arrays and scalars replace), and the merged result is
validated, so a derived manifest states only what differs.

Instances (paper App. "Ablation studies": one experiment, several settings compared on the same
initial states; several benchmarks in one experiment): `[variants.NAME]` tables (and the tables of any
other instance group the app declares, e.g. `[benchmarks.NAME]`) hold overrides (nested tables or dotted keys, e.g.
`[variants.no_state_mlp] train = { model = { state_mlp = false } }` or `"train.epochs" = 30`).
Each is merged into the (extends-merged) manifest like a child manifest and the result is validated
by the schema on its own, so an error names the manifest, the variant and the key. The engine runs
every variant as instances `stage:NAME` of the stages (pipeline/app.py `App.instances`); names are
unique across groups.

Merging (extends and overrides alike): tables merge key by key, arrays and scalars replace, and an
empty table (`exec_horizon = {}`) clears the inherited one. `benchmarks.NAME = false` in a derived
manifest drops the inherited instance NAME.
"""
from __future__ import annotations

import difflib
import fnmatch
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import PipelineError


VARIANT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")   # no ':' (instance names) or '@' (latest pointers)


@dataclass(frozen=True)
class Variant:
    name: str
    group: str         # the manifest table it came from ("variants", "benchmarks", ...)
    overrides: dict    # {dotted key: value}: the leaves the variant sets, as written
    model: object      # the validated pydantic model of manifest + overrides
    data: dict         # validated, defaults filled, JSON-ready


@dataclass(frozen=True)
class Manifest:
    name: str          # e.g. "default" (file stem)
    path: Path
    model: object      # the validated pydantic model
    data: dict         # validated, defaults filled, JSON-ready
    variants: dict = field(default_factory=dict)   # name -> Variant, in declaration order

    def data_for(self, variant: str = "") -> dict:
        """The validated data of the base manifest ("") or of one variant."""
        return self.variants[variant].data if variant else self.data

    def section(self, dotted: str):
        """The value at a dotted key (engine use; stages read ctx.params)."""
        node = self.data
        for part in dotted.split("."):
            if not isinstance(node, dict) or part not in node:
                raise PipelineError(f"{self.path}: missing section [{dotted}]")
            node = node[part]
        return node


def _excluded(stem: str, exclude) -> bool:
    return any(fnmatch.fnmatchcase(stem, pat) for pat in exclude)


def resolve_path(name_or_path: str, manifests_dir: Path, exclude: tuple[str, ...] = ()) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or "/" in name_or_path:
        if not p.is_file():
            raise PipelineError(f"{p}: manifest file not found")
        if _excluded(p.stem, exclude) and p.resolve().parent == Path(manifests_dir).resolve():
            raise PipelineError(f"{p}: not an experiment manifest (the app excludes '{p.stem}' from manifests)")
        return p
    candidate = manifests_dir / f"{name_or_path}.toml"
    if _excluded(name_or_path, exclude):
        raise PipelineError(f"{candidate}: '{name_or_path}' is not an experiment manifest "
                            f"(the app excludes it from manifests)")
    if candidate.is_file():
        return candidate
    known = sorted(q.stem for q in manifests_dir.glob("*.toml") if not _excluded(q.stem, exclude))
    hint = difflib.get_close_matches(name_or_path, known, n=1)
    tip = f" (did you mean '{hint[0]}'?)" if hint else ""
    raise PipelineError(f"{candidate}: no manifest named '{name_or_path}'{tip}; known: {', '.join(known) or 'none'}")


def load_manifest(name_or_path: str, manifests_dir: Path, schema, exclude: tuple[str, ...] = (),
                  groups: tuple[str, ...] = ("variants",)) -> Manifest:
    path = resolve_path(name_or_path, manifests_dir, exclude)
    raw = load_raw(path, manifests_dir, exclude)
    tables = {g: raw.pop(g, None) for g in groups}
    model = validate(raw, schema, path)
    data = model.model_dump(mode="json")
    variants: dict[str, Variant] = {}
    for group in groups:
        for name, overrides in _variant_tables(tables[group], path, group, groups).items():
            if name in variants:
                raise PipelineError(f"{path}: {group}.{name}: the name is already used by "
                                    f"[{variants[name].group}.{name}] (instance names must be unique)")
            vmodel = validate(deep_merge(raw, overrides), schema, path, where=f"{group.removesuffix('s')} '{name}': ")
            variants[name] = Variant(name=name, group=group, overrides=flatten(overrides), model=vmodel,
                                     data=vmodel.model_dump(mode="json"))
    return Manifest(name=path.stem, path=path, model=model, data=data, variants=variants)


def _variant_tables(tables, path: Path, group: str = "variants", groups: tuple[str, ...] = ("variants",)) -> dict[str, dict]:
    """{name: nested overrides} of the `[<group>.NAME]` tables; one-line errors for malformed ones."""
    if tables is None:
        return {}
    if not isinstance(tables, dict):
        raise PipelineError(f"{path}: {group}: expected tables [{group}.NAME] of overrides, got {tables!r}")
    out = {}
    for name, table in tables.items():
        if not VARIANT_NAME.match(name):
            raise PipelineError(f"{path}: {group}.{name}: a variant name must match {VARIANT_NAME.pattern} "
                                f"(it becomes part of instance names like 'stage:{name}')")
        if table is False:     # `NAME = false` drops an inherited instance (a smaller derived manifest)
            continue
        if not isinstance(table, dict):
            raise PipelineError(f"{path}: {group}.{name}: expected a table of overrides (or false to drop an "
                                f"inherited one), got {table!r}")
        nested = nest_dotted(table)
        for reserved in tuple(groups) + ("extends",):
            if reserved in nested:
                raise PipelineError(f"{path}: {group}.{name}: {reserved}: not allowed inside [{group}.{name}]")
        out[name] = nested
    return out


def nest_dotted(table: dict) -> dict:
    """Quoted dotted keys ("train.epochs" = 30) as nested tables, merged with the others."""
    out: dict = {}
    for k, v in table.items():
        v = nest_dotted(v) if isinstance(v, dict) else v
        parts = k.split(".")
        for p in reversed(parts[1:]):
            v = {p: v}
        out = deep_merge(out, {parts[0]: v})
    return out


def flatten(d: dict, prefix: str = "") -> dict:
    """{"a": {"b": 1}} -> {"a.b": 1}; an empty table stays as {} at its key."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _read_toml(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise PipelineError(f"{path}: malformed TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise PipelineError(f"{path}: not UTF-8 text ({exc.reason})") from None


def load_raw(path: Path, manifests_dir: Path, exclude: tuple[str, ...] = (), _chain: tuple[Path, ...] = ()) -> dict:
    """The manifest's tables with every `extends` parent merged in (not yet validated)."""
    here = path.resolve()
    if here in _chain:
        cycle = " -> ".join(p.name for p in _chain + (here,))
        raise PipelineError(f"{path}: extends: cycle {cycle}")
    raw = _read_toml(path)
    parent = raw.pop("extends", None)
    if parent is None:
        return raw
    if not isinstance(parent, str) or not parent:
        raise PipelineError(f"{path}: extends: expected the name of a manifest, got {parent!r}")
    if parent.endswith(".toml") or "/" in parent:
        parent_path = path.parent / parent
        if not parent_path.is_file():
            raise PipelineError(f"{path}: extends: no file {parent_path}")
    else:
        try:
            parent_path = resolve_path(parent, path.parent if (path.parent / f"{parent}.toml").is_file()
                                       else manifests_dir, exclude)
        except PipelineError as exc:
            raise PipelineError(f"{path}: extends: {exc}") from None
    return deep_merge(load_raw(parent_path, manifests_dir, exclude, _chain + (here,)), raw)


def deep_merge(base: dict, override: dict) -> dict:
    """`override` on top of `base`: tables merge key by key, an empty table clears the inherited one,
    anything else replaces."""
    out = dict(base)
    for k, v in override.items():
        merge = isinstance(v, dict) and v and isinstance(out.get(k), dict)
        out[k] = deep_merge(out[k], v) if merge else v
    return out


def validate(raw: dict, schema, path: Path, where: str = ""):
    from pydantic import ValidationError

    try:
        return schema.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise PipelineError(f"{path}: {where}{describe(err, schema)}") from None
    except ValueError as exc:  # raised by model validators outside pydantic's wrapping
        raise PipelineError(f"{path}: {where}{exc}") from None


def describe(err: dict, schema) -> str:
    loc = [str(p) for p in err.get("loc", ())]
    key = ".".join(loc) or "(top level)"
    kind = err.get("type", "")
    if kind == "extra_forbidden":
        fields = _fields_at(schema, loc[:-1])
        hint = difflib.get_close_matches(loc[-1], fields, n=1, cutoff=0.5)
        tip = f"; did you mean '{'.'.join(loc[:-1] + [hint[0]])}'?" if hint else f"; valid keys: {', '.join(fields)}"
        return f"{key}: unknown key{tip}"
    if kind == "missing":
        return f"{key}: required key is missing"
    msg = err.get("msg", "invalid value").removeprefix("Value error, ")
    if not loc:  # whole-manifest rule; the message names its own keys
        return msg
    got = err.get("input")
    got_s = repr(got) if not isinstance(got, dict) else "a table"
    return f"{key}: {msg} (got {got_s})"


def _fields_at(schema, loc: list[str]) -> list[str]:
    model = schema
    for part in loc:
        field = getattr(model, "model_fields", {}).get(part)
        if field is None:
            return []
        ann = field.annotation
        model = _model_of(ann)
        if model is None:
            return []
    return sorted(getattr(model, "model_fields", {}))


def _model_of(ann):
    if hasattr(ann, "model_fields"):
        return ann
    for arg in getattr(ann, "__args__", ()) or ():
        found = _model_of(arg)
        if found is not None:
            return found
    return None
