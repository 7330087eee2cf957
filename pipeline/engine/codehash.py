"""The code part of a stage's cache key: its kind's module and every first-party module it
imports (kernels included), each reduced to a normalized AST so that comments, docstrings and
formatting do not count while any change to what the code does does.

First-party means a module whose file lies in this project (the folder holding `pipeline/` and
`kernels/`) or beside the kind's own top-level package, and not in site-packages. The engine's
own modules are left out: how the engine runs a stage does not change what the stage makes,
and engine changes that would are covered by the cache's SCHEMA_VERSION.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import pkgutil
import sys
from functools import lru_cache
from pathlib import Path

from pipeline.engine.hashing import DigestCache

PROJECT_ROOT = Path(__file__).resolve().parents[2]
ENGINE_MODULES = frozenset(
    {"pipeline", "pipeline.__main__", "pipeline.engine"}
    | {f"pipeline.engine.{m.name}" for m in pkgutil.iter_modules([str(Path(__file__).resolve().parent)])})
"""Every module of the pipeline.engine package, the package itself, and `python -m pipeline`."""


def normalized_digest(path: Path) -> str:
    """Digest of a Python file's AST without docstrings or other bare string statements."""
    tree = ast.parse(path.read_bytes(), filename=str(path))
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list):
            kept = [s for s in body if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant)
                                             and isinstance(s.value.value, str))]
            node.body = kept or [ast.Pass()]
    dump = ast.dump(tree, annotate_fields=False, include_attributes=False)
    return hashlib.blake2b(dump.encode(), digest_size=16).hexdigest()


def _outside_packages(path: Path) -> bool:
    parts = set(path.parts)
    return "site-packages" not in parts and "dist-packages" not in parts


@lru_cache(maxsize=None)
def _top_root(top: str) -> Path | None:
    """The folder a top-level module or package lives in, when it is first-party; else None."""
    if top in sys.stdlib_module_names or top in sys.builtin_module_names:
        return None
    try:
        spec = importlib.util.find_spec(top)
    except (ImportError, ValueError):
        return None
    if spec is None:
        return None
    if spec.submodule_search_locations:
        locs = list(spec.submodule_search_locations)
        if not locs:
            return None
        where = Path(locs[0]).resolve().parent
    elif spec.origin and spec.origin.endswith(".py"):
        where = Path(spec.origin).resolve().parent
    else:
        return None
    return where if _outside_packages(where) else None


def _module_file(name: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError, AttributeError):
        return None
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        return None
    return Path(spec.origin).resolve()


def _imports(tree: ast.AST, modname: str, is_package: bool) -> list[tuple[str, list[str]]]:
    """(module, names taken from it) for each import in a module's code, at top level or
    inside functions; `import a.b` gives ('a.b', [])."""
    package = modname if is_package else modname.rpartition(".")[0]
    found: list[tuple[str, list[str]]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((a.name, []) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            try:
                base = importlib.util.resolve_name("." * node.level + (node.module or ""), package) \
                    if node.level else (node.module or "")
            except ImportError:
                continue
            if base:
                found.append((base, [a.name for a in node.names if a.name != "*"]))
    return found


def code_digests(modname: str, cache: DigestCache) -> dict[str, str]:
    """{file relative to its root: normalized digest} for a module and its first-party imports."""
    roots = {PROJECT_ROOT}
    top_root = _top_root(modname.partition(".")[0])
    if top_root is not None:
        roots.add(top_root)

    def first_party(name: str) -> bool:
        root = _top_root(name.partition(".")[0])
        return root is not None and root in roots

    out: dict[str, str] = {}
    seen: set[str] = set()
    queue = [modname]
    while queue:
        name = queue.pop()
        if name in seen:
            continue
        seen.add(name)
        if name in ENGINE_MODULES or not first_party(name):
            continue
        path = _module_file(name)
        if path is None:
            continue
        root = _top_root(name.partition(".")[0])
        rel = path.relative_to(root).as_posix() if root and path.is_relative_to(root) else str(path)
        out[rel] = cache.cached(path, "ast", normalized_digest)
        # Parents of a submodule run on import too (`import pipeline.formats.x` runs
        # pipeline/formats/__init__.py).
        parent = name.rpartition(".")[0]
        if parent:
            queue.append(parent)
        tree = ast.parse(path.read_bytes())
        for base, names in _imports(tree, name, path.name == "__init__.py"):
            queue.append(base)
            # `from pkg import x` may name a submodule; `from module import x` names an
            # attribute, and looking it up as a submodule would import (run) the module.
            if names and first_party(base):
                base_file = _module_file(base)
                if base_file is not None and base_file.name == "__init__.py":
                    queue.extend(f"{base}.{n}" for n in names)
    return dict(sorted(out.items()))
