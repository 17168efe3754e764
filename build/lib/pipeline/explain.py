"""`status`: one row per stage with its state and the reasons, and the key-difference explainer.

States:
* up-to-date  the current key's artifact is intact                      -> [key16]
* invalid     the current key's artifact exists but is damaged          -> [the damaged file and how]
* stale       an artifact was built for this manifest under another key -> [what changed]
              or an upstream stage has no intact current artifact       -> ["upstream 'x' ..."]
* missing     no artifact for the current key: never built for this manifest, or
              "artifact removed from the store (last built key …)"

With variants, one row per instance (`train:no_state_mlp`); an instance whose key equals the base
instance's says it shares that artifact, and a variant instance never built says how its key
differs from the base instance's.
"""
from __future__ import annotations

STATES = ("up-to-date", "invalid", "stale", "missing")


def status_rows(engine) -> list[tuple[str, str, list[str]]]:
    rows = []
    store = engine.store
    for name in engine.order:
        inst = engine.instance(name)
        stage, mname = inst.stage, engine.latest_name(name)
        res = engine.resolve(name)
        base = engine.resolve(stage) if inst.variant else None
        shares = base is not None and res.key is not None and base.key == res.key
        latest_key = store.latest_key(stage, mname)
        if res.key is None:
            rows.append((name, "stale" if latest_key else "missing", [res.blocked_why]))
        elif res.record is not None:
            rows.append((name, "up-to-date", [res.key[:16]] + ([f"same key as '{stage}' (shared artifact)"] if shares else [])
                         + _built(res.record.meta)))
        elif res.invalid:
            rows.append((name, "invalid", [store.rel_text(res.problem), "`run` rebuilds it (the damaged copy goes to .trash/)"]))
        elif latest_key is None:
            if shares:
                rows.append((name, "missing", [f"same key as '{stage}' (shared artifact)"]))
            elif base is not None and base.parts is not None:
                rows.append((name, "missing", [f"never built for variant '{inst.variant}'; differs from '{stage}': "
                                               + "; ".join(explain({"parts": base.parts}, res.parts) or ["key"])]))
            else:
                rows.append((name, "missing", ["never built for this manifest"]))
        elif latest_key == res.key:
            rows.append((name, "missing", [f"artifact removed from the store (last built key {latest_key[:16]}…)"]))
        else:
            latest = store.latest(stage, mname)
            if latest is None:
                rows.append((name, "stale", [(f"key changed; the last artifact built for this manifest "
                                              f"(key {latest_key[:16]}…) was removed from the store")]))
            else:
                rows.append((name, "stale", explain(latest.meta, res.parts) or ["key changed"]))
    engine.app.cache.save()
    return rows


def _built(meta: dict) -> list[str]:
    """How the artifact was built: wall time and peak resident memory (provenance, never in a key)."""
    peaks = meta.get("peak_rss_mb")
    if not isinstance(peaks, dict) or "wall_s" not in meta:
        return []
    workers = peaks.get("workers") or []
    per_worker = f", workers {'/'.join(f'{mb:.0f}' for mb in workers)} MB" if workers else ""
    return [f"built in {meta['wall_s']:.0f} s, peak {peaks.get('main', 0):.0f} MB main{per_worker}"]


def _old_parts(meta: dict) -> dict:
    """Key parts recorded in a manifest.json (ENGINE_FORMAT >= 2), or reconstructed from format 1."""
    if isinstance(meta.get("parts"), dict):
        return meta["parts"]
    return {"engine_format": meta.get("engine_format"), "params": meta.get("params", {}),
            "inputs": {d: i.get("files", {}) for d, i in meta.get("inputs", {}).items()},
            "code": meta.get("code", {}).get("files", {}), "versions": meta.get("versions", {}),
            "data": meta.get("data", {}), "python": meta.get("python")}


def _diff(a: dict, b: dict) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k, _UNSET) != b.get(k, _UNSET))


_UNSET = object()


def _show(v) -> str:
    return "<unset>" if v is _UNSET or v is None else repr(v)


def explain(old_meta: dict, parts: dict) -> list[str]:
    """Why the artifact recorded in `old_meta` no longer matches the current key parts."""
    old = _old_parts(old_meta)
    why = []
    if old.get("engine_format") != parts["engine_format"]:
        why.append(f"engine format {old.get('engine_format')} -> {parts['engine_format']}")
    if old.get("entry", parts.get("entry")) != parts.get("entry"):
        why.append(f"stage function {old.get('entry')} -> {parts.get('entry')}")
    a, b = _flatten(old.get("params", {})), _flatten(parts["params"])
    changed = _diff(a, b)
    if changed:
        why.append("parameters changed: " + ", ".join(
            f"{k} ({a.get(k, '<unset>')!r} -> {b.get(k, '<unset>')!r})".replace("'<unset>'", "<unset>")
            for k in changed[:6]) + (" ..." if len(changed) > 6 else ""))
    for dep, files in parts["inputs"].items():
        before = old.get("inputs", {}).get(dep, {})
        diff = _diff(before, files)
        if diff:
            why.append(f"input '{dep}' changed: {', '.join(diff[:4])}" + (f" and {len(diff) - 4} more" if len(diff) > 4 else ""))
    for dep, counts in parts.get("input_counts", {}).items():
        before = old.get("input_counts", {}).get(dep, counts if "input_counts" not in old else {})
        cdiff = _diff(before, counts)
        if cdiff:
            why.append(f"input '{dep}' counts changed: {', '.join(cdiff[:4])}" + (" ..." if len(cdiff) > 4 else ""))
    ddiff = _diff(old.get("data", {}), parts["data"])
    if ddiff:
        why.append("data changed: " + ", ".join(ddiff))
    before, now = old.get("code", {}), parts["code"]
    edited = sorted(f for f in set(before) & set(now) if before[f] != now[f])
    added, removed = sorted(set(now) - set(before)), sorted(set(before) - set(now))
    if edited:
        why.append("code changed: " + ", ".join(edited))
    if added:
        why.append("code added: " + ", ".join(added))
    if removed:
        why.append("code removed: " + ", ".join(removed))
    va, vb = old.get("versions", {}), parts["versions"]
    vdiff = _diff(va, vb)
    if vdiff:
        why.append("package versions changed: " + ", ".join(
            f"{k} {va.get(k, 'not imported')} -> {vb.get(k, 'not imported')}" for k in vdiff))
    if old.get("python") != parts["python"]:
        why.append(f"python {old.get('python')} -> {parts['python']}")
    ea, eb = old.get("env", {}), parts["env"]
    ediff = _diff(ea, eb)
    if ediff:
        why.append("environment changed: " + ", ".join(
            f"{k} ({_show(ea.get(k, _UNSET))} -> {_show(eb.get(k, _UNSET))})" for k in ediff))
    if old.get("manifest_name") != parts.get("manifest_name"):
        why.append(f"manifest name {old.get('manifest_name')} -> {parts.get('manifest_name')}")
    return why


def _flatten(d, prefix: str = "") -> dict:
    out = {}
    if isinstance(d, dict) and d:
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
    elif prefix:
        out[prefix[:-1]] = d
    return out
