"""Code hash of a stage: its module plus every project module it imports, transitively.

Each module enters the key as the sha256 of its normalized syntax tree (`ast.dump` without
positions, docstrings removed), so comments, docstrings and formatting never change a key while
any real code edit does. Imports are found statically (AST), including imports inside functions,
so lazily imported heavy modules still count; a literal `importlib.import_module("x.y")` or
`__import__("x.y")` counts as an import of x.y. A call with a computed module name cannot be
followed and is refused, unless the app lists the module in `App.dynamic_imports` together with
the modules it may load.

Only modules under the app's code roots are followed; third-party modules are reported by their
top-level names so their distributions' versions can enter the key (see `pipeline.environment`).
Parse results are cached per file by stat in the store's stat cache.
"""
from __future__ import annotations

import ast
import os
import sys
from pathlib import Path

from pipeline.errors import PipelineError
from pipeline.hashing import sha256_text
from pipeline.statcache import StatCache

# The engine's own package is keyed by ENGINE_FORMAT, not by its distribution's version.
ENGINE_PACKAGES = frozenset({"pipeline"})
IMPORT_CALLS = ("import_module", "__import__")


def normalized_dump(source: bytes | str, filename: str = "<source>") -> str:
    """`ast.dump` of the module without line/column attributes and without docstrings."""
    tree = _parse(source, filename)
    _strip_docstrings(tree)
    return ast.dump(tree, annotate_fields=True, include_attributes=False)


def normalized_hash(path: Path) -> str:
    return sha256_text(normalized_dump(Path(path).read_bytes(), str(path)))


def _parse(source, filename: str) -> ast.Module:
    try:
        return ast.parse(source, filename=filename)
    except SyntaxError as exc:
        raise PipelineError(f"{filename}:{exc.lineno}: syntax error: {exc.msg}; the code hash parses every "
                            f"module a stage imports") from None
    except ValueError as exc:  # e.g. null bytes
        raise PipelineError(f"{filename}: cannot parse: {exc}") from None


def _strip_docstrings(tree: ast.AST) -> None:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]


def _absolute(target: str, package: str) -> str | None:
    """`.x` relative to `package` -> `package.x`; None when it climbs above the top level."""
    level = len(target) - len(target.lstrip("."))
    if not level:
        return target
    parts = package.split(".") if package else []
    if level - 1 > len(parts):
        return None
    parts = parts[: len(parts) - (level - 1)]
    rest = target[level:]
    return ".".join(p for p in parts + ([rest] if rest else []) if p)


def module_facts(name: str, path: Path) -> dict:
    """{'ast': normalized hash, 'imports': absolute dotted names, 'dynamic': [[line, call]]}."""
    source = path.read_bytes()
    tree = _parse(source, str(path))
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    found: list[str] = []
    dynamic: list[list] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _absolute("." * node.level + (node.module or ""), package) if node.level else (node.module or "")
            if base is None:
                continue
            if base:
                found.append(base)
            found.extend(f"{base}.{alias.name}" if base else alias.name for alias in node.names if alias.name != "*")
        elif isinstance(node, ast.Call):
            target = _literal_import(node, package)
            if target is True:
                continue
            if target is None:
                dynamic.append([node.lineno, ast.unparse(node)[:120]])
            else:
                found.append(target)
    _strip_docstrings(tree)
    digest = sha256_text(ast.dump(tree, annotate_fields=True, include_attributes=False))
    return {"ast": digest, "imports": sorted(set(found)), "dynamic": dynamic}


def _literal_import(node: ast.Call, package: str):
    """The module a dynamic-import call loads; None if computed at run time; True if not such a call."""
    f = node.func
    fname = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
    if fname not in IMPORT_CALLS:
        return True
    arg = node.args[0] if node.args else next((k.value for k in node.keywords if k.arg == "name"), None)
    if not (isinstance(arg, ast.Constant) and isinstance(arg.value, str)):
        return None
    target = arg.value
    if not target.startswith("."):
        return target
    pkg = node.args[1] if len(node.args) > 1 and fname == "import_module" else \
        next((k.value for k in node.keywords if k.arg == "package"), None)
    if isinstance(pkg, ast.Constant) and isinstance(pkg.value, str):
        return _absolute(target, pkg.value)
    if isinstance(pkg, ast.Name) and pkg.id in ("__package__", "__name__"):
        return _absolute(target, package)
    return None


class CodeIndex:
    """Resolves dotted module names to files under `root` for the given top-level packages."""

    def __init__(self, root: Path, packages: tuple[str, ...], cache: StatCache | None = None,
                 dynamic_imports: dict[str, tuple[str, ...]] | None = None):
        self.root = Path(root)
        self.packages = tuple(packages)
        self.cache = cache or StatCache(None)
        self.dynamic_imports = {k: tuple(v) for k, v in (dynamic_imports or {}).items()}
        self._facts: dict[str, dict] = {}
        self._files: dict[str, Path | None] = {}

    def module_file(self, name: str) -> Path | None:
        if name in self._files:
            return self._files[name]
        found = None
        if name.split(".")[0] in self.packages:
            base = self.root.joinpath(*name.split("."))
            if os.path.isfile(str(base) + ".py"):
                found = base.with_suffix(".py")
            elif (base / "__init__.py").is_file():
                found = base / "__init__.py"
        self._files[name] = found
        return found

    def facts(self, name: str) -> dict:
        if name not in self._facts:
            path = self.module_file(name)
            abspath = Path(os.path.abspath(path))
            st = os.stat(abspath)
            got = self.cache.lookup("code", abspath, st)
            if got is None:
                got = module_facts(name, path)
                self.cache.put("code", abspath, st, got)
            self._facts[name] = got
        return self._facts[name]

    def _project_imports(self, name: str) -> list[str]:
        out = []
        for mod in list(self.facts(name)["imports"]) + list(self.dynamic_imports.get(name, ())):
            parts = mod.split(".")
            # importing a.b.c also executes a/__init__ and a/b/__init__
            for i in range(1, len(parts) + 1):
                sub = ".".join(parts[:i])
                if self.module_file(sub) is not None:
                    out.append(sub)
        return out

    def modules(self, module: str) -> list[str]:
        """`module` and every project module it imports, transitively (sorted names)."""
        seen: set[str] = set()
        parts = module.split(".")
        todo = [module] + [".".join(parts[:i]) for i in range(1, len(parts))]
        while todo:
            name = todo.pop()
            if name in seen or self.module_file(name) is None:
                continue
            seen.add(name)
            todo.extend(self._project_imports(name))
        return sorted(seen)

    def closure(self, module: str) -> list[Path]:
        """Files of `module` and everything it imports from the project, sorted."""
        return sorted({self.module_file(n) for n in self.modules(module)})

    def code_hash(self, module: str, stage: str = "") -> dict[str, str]:
        """{relative path: normalized-AST sha256} of the module's closure."""
        out = {}
        for name in self.modules(module):
            facts = self.facts(name)
            if facts["dynamic"] and name not in self.dynamic_imports:
                line, call = facts["dynamic"][0]
                rel = self.module_file(name).relative_to(self.root).as_posix()
                who = f"stage '{stage}'" if stage else f"module '{module}'"
                raise PipelineError(
                    f"{rel}:{line}: `{call}` imports a module chosen at run time, which the code hash of {who} "
                    f"cannot follow; use a literal module name, or list '{name}' in App.dynamic_imports with "
                    f"the modules it may load")
            out[self.module_file(name).relative_to(self.root).as_posix()] = facts["ast"]
        return out

    def third_party(self, module: str) -> list[str]:
        """Top-level names of non-project, non-stdlib modules imported anywhere in the closure."""
        tops = set()
        for name in self.modules(module):
            for mod in self.facts(name)["imports"]:
                top = mod.split(".")[0]
                if top and top not in self.packages and top not in ENGINE_PACKAGES \
                        and top not in sys.stdlib_module_names and top not in sys.builtin_module_names:
                    tops.add(top)
        return sorted(tops)
