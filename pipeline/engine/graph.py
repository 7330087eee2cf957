"""stages.toml -> a validated DAG of stage instances, and the selections the CLI makes on it.

A `[stages.NAME]` table names a `kind`, its `inputs` and the kind's parameters; `include`
takes stage tables from other stages files. `matrix` expands one table into an instance per
combination of values (`depth@threshold=15`; a parameter that is an array or a table is swept by
named values, `matrix.objects = { mine = [...] }` giving `scene@objects=mine`);
`foreach = "UP"` makes one instance per instance of the upstream stage UP (of those the inputs
name, where they name UP's instances one by one: `inputs = ["UP@seed=0", "UP@seed=1"]`). An input that
names a matrix stage by its base name receives all of its instances, except those whose matrix
values disagree with the receiving instance's own: `execute@object=flask` gets only the
`grasp@object=flask` of a sweep over objects.

Every mistake is reported as a `UserError` naming the file, line, table and key, before
anything runs: types and ranges of every value, the input paths (regular files or folders of
bounded size), the outputs folder (one the engine made, or new) and the kinds (a dotted kind is
imported only once its source shows a stage kind's `Params` and `run`).
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import itertools
import math
import os
import pkgutil
import re
import sys
import tomllib
import types
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.engine import params as P
from pipeline.engine.cache import Store
from pipeline.engine.errors import UserError
from pipeline.engine.hashing import input_problem

STAGE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$")
KIND_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
PIPELINE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
RESERVED_PIPELINE_NAMES = {"cache", "objects", "tmp"}
STAGE_KEYS = {"kind", "inputs", "matrix", "foreach"}
DEVICES = ("auto", "cpu", "cuda")
MAX_INSTANCES = 1000
"""Stage instances a stages file may expand to, all tables' matrices and foreach together."""
MAX_NESTING = 32
"""Tables and arrays within each other in a stages file."""
MAX_SEED = 2**63 - 1


@dataclass(frozen=True)
class InputSlot:
    """One entry of a stage's `inputs`: the reference as written and the instances it means."""

    ref: str
    instances: tuple[str, ...]


@dataclass
class Stage:
    """One stage instance: a kind with validated parameters and resolved inputs."""

    name: str
    base: str
    kind: str
    module: types.ModuleType
    params: Any
    params_json: dict[str, Any]
    inputs: list[InputSlot]
    labels: dict[str, Any] = field(default_factory=dict)
    """Matrix values (own and inherited through foreach) that name this instance."""

    @property
    def upstream(self) -> list[str]:
        return list(dict.fromkeys(n for slot in self.inputs for n in slot.instances))


@dataclass
class Graph:
    file: Path
    root: Path
    name: str
    outputs: Path
    device: str
    seed: int
    stages: dict[str, Stage]
    """Instances in dependency order (file order among independent stages)."""
    bases: dict[str, list[str]]
    """Table name -> its instance names."""

    def resolve(self, ref: str, what: str = "stage") -> list[str]:
        """Instance names meant by `ref`: a table name, an instance name or `base@key=value`."""
        base, _, selector = ref.partition("@")
        if base not in self.bases:
            raise UserError(f"unknown {what} {ref!r}" + P.did_you_mean(base, self.bases))
        if not selector:
            return list(self.bases[base])
        wanted = _parse_selector(selector)
        if wanted is None:
            raise UserError(f"{what} {ref!r}: expected NAME@key=value[,key=value]")
        hits = [n for n in self.bases[base] if _matches(self.stages[n].labels, wanted)]
        if not hits:
            raise UserError(f"{what} {ref!r} matches no instance of {base!r} "
                            f"(instances: {', '.join(self.bases[base])})")
        return hits

    def downstream(self, names: set[str]) -> set[str]:
        """`names` and every instance that depends on them, directly or not."""
        out = set(names)
        for name, stage in self.stages.items():
            if any(u in out for u in stage.upstream):
                out.add(name)
        return out

    def upstream_closure(self, names: set[str]) -> set[str]:
        """`names` and every instance they depend on."""
        out = set(names)
        for name in reversed(list(self.stages)):
            if name in out:
                out.update(self.stages[name].upstream)
        return out


def load(path: str | Path) -> Graph:
    """Read, validate and expand a stages file (with the stage tables it includes)."""
    file = Path(path)
    doc, where = _parse(file)
    root = file.resolve().parent
    settings = _pipeline_settings(doc.get("pipeline", {}), file, where)
    tables, origin = _stage_tables(file, doc, where, frozenset({file.resolve()}))
    for name, table in tables.items():
        w = origin[name][0]
        if not STAGE_NAME.fullmatch(name):
            raise w.error(name, None, "stage names are letters, digits, '_' and '-', starting with a letter")
        if not isinstance(table, dict):
            raise w.error(name, None, f"expected a table, got {P.describe(table)}")

    outputs = _outputs_folder(settings, root, file, where)
    specs = {name: _read_table(name, table, origin[name][0], origin[name][1]) for name, table in tables.items()}
    for spec in specs.values():
        up = specs.get(spec.foreach) if spec.foreach else None
        clash = sorted(set(spec.matrix) & set(up.matrix)) if up is not None else []
        if clash:
            raise spec.where.error(spec.name, f"matrix.{clash[0]}", f"is also a matrix key of {spec.foreach!r}, "
                                   f"whose instances this stage runs once each; rename one")
    order = _dependency_order(specs)
    stages: dict[str, Stage] = {}
    bases: dict[str, list[str]] = {}
    for base in order:
        spec = specs[base]
        count = math.prod(len(v) for v in spec.matrix.values()) * (len(bases[spec.foreach]) if spec.foreach else 1)
        if len(stages) + count > MAX_INSTANCES:
            raise spec.where.error(base, "matrix" if spec.matrix else "foreach",
                                   f"expands the stages file to {len(stages) + count} stage instances; "
                                   f"at most {MAX_INSTANCES} are allowed")
        for stage in _expand(spec, stages, bases, root, outputs):
            stages[stage.name] = stage
            bases.setdefault(base, []).append(stage.name)
    _check_inputs(stages, specs)
    return Graph(file=file, root=root, stages=stages, bases=bases, outputs=outputs,
                 **{k: settings[k] for k in ("name", "device", "seed")})


TOP_LEVEL_KEYS = ("pipeline", "stages", "include")


def _parse(file: Path) -> tuple[dict[str, Any], _Where]:
    """A stages file parsed, and the _Where that names its lines in messages."""
    where = _Where(file)
    try:
        text = file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{file}: no such stages file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{file}: cannot read: {e}") from None
    where.text = text
    try:
        doc = tomllib.loads(text)
    except RecursionError:
        raise UserError(f"{file}: invalid TOML: tables or arrays nested too deeply") from None
    except tomllib.TOMLDecodeError as e:
        msg = str(e)
        m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
        if m:
            msg = msg[: m.start()].strip()
            raise UserError(f"{file}:{m.group(1)}:{m.group(2)}: invalid TOML: {msg}") from None
        raise UserError(f"{file}: invalid TOML: {msg}") from None
    if _nested_deeper_than(doc, MAX_NESTING):
        raise UserError(f"{file}: tables or arrays nested more than {MAX_NESTING} deep")
    for key in doc:
        if key not in TOP_LEVEL_KEYS:
            raise where.error(None, key, "unknown top-level key (expected [pipeline], [stages.NAME] tables and "
                                         "include)")
    return doc, where


def _stage_tables(file: Path, doc: dict[str, Any], where: _Where, chain: frozenset[Path]
                  ) -> tuple[dict[str, Any], dict[str, tuple[_Where, Path]]]:
    """The [stages.NAME] tables of a parsed stages file, those it includes first:
    `include = ["FILE", { file = "FILE", stages = ["NAME", ...] }]` takes every stage table of
    FILE (and of what it includes), or those named; its [pipeline] settings are not taken.
    Returns the tables by name and, for each, the _Where of its file and the folder its relative
    paths are taken from. A table defined twice is refused, naming both files."""
    tables: dict[str, Any] = {}
    origin: dict[str, tuple[_Where, Path]] = {}
    includes = doc.get("include", [])
    if isinstance(includes, (str, dict)):
        includes = [includes]
    if not isinstance(includes, list):
        raise where.error(None, "include", f"expected an array of stages files, got {P.describe(includes)}")
    for entry in includes:
        spec = {"file": entry} if isinstance(entry, str) else entry
        if (not isinstance(spec, dict) or not isinstance(spec.get("file"), str) or not spec["file"]
                or set(spec) - {"file", "stages"}):
            raise where.error(None, "include", 'expected "FILE" or { file = "FILE", stages = ["NAME", ...] }, got '
                              + P.describe(entry))
        target = (file.resolve().parent / Path(spec["file"]).expanduser()).resolve()
        if target in chain:
            raise where.error(None, "include", f"{spec['file']} includes this file again (a cycle)")
        if not target.is_file():
            raise where.error(None, "include", f"{spec['file']}: no such stages file ({target})")
        sub_doc, sub_where = _parse(target)
        sub_tables, sub_origin = _stage_tables(target, sub_doc, sub_where, chain | {target})
        wanted = spec.get("stages")
        if wanted is not None:
            if not isinstance(wanted, list) or not all(isinstance(n, str) for n in wanted):
                raise where.error(None, "include", f"stages: expected an array of stage names, got {P.describe(wanted)}")
            for n in wanted:
                if n not in sub_tables:
                    raise where.error(None, "include", f"{spec['file']} has no stage {n!r}"
                                      + P.did_you_mean(n, sub_tables))
            sub_tables = {n: sub_tables[n] for n in wanted}
        for n, t in sub_tables.items():
            if n in tables:
                raise where.error(None, "include", f"stage {n!r} comes from {origin[n][0].file} and from "
                                  f"{sub_origin[n][0].file}; include it once")
            tables[n], origin[n] = t, sub_origin[n]
    own = doc.get("stages", {})
    if not isinstance(own, dict):
        raise where.error(None, "stages", "expected [stages.NAME] tables")
    for n, t in own.items():
        if n in tables:
            raise where.error(n, None, f"is also defined in {origin[n][0].file}, which this file includes; define "
                                       f"it in one place (or leave it out of the include's `stages`)")
        tables[n], origin[n] = t, (where, file.resolve().parent)
    return tables, origin


def _check_inputs(stages: dict[str, Stage], specs: dict[str, _Table]) -> None:
    """Each kind's checks of its parameters against its inputs' (a kind's optional
    `check_inputs(params, upstream)`, upstream being the input instances' Stage objects, raising
    ParamError): a depth stage's m against its train stage's occupancy threshold, a grasp
    stage's depth image against what its input declares."""
    for stage in stages.values():
        check = getattr(stage.module, "check_inputs", None)
        if check is None:
            continue
        try:
            check(stage.params, [stages[u] for u in stage.upstream])
        except P.ParamError as e:
            raise specs[stage.base].where.error(stage.base, _matrix_key(e.key, stage.labels), e.message + (f" (in instance {stage.name})" if stage.labels else "")
                              ) from None


def _outputs_folder(settings: dict[str, Any], root: Path, file: Path, where: _Where) -> Path:
    """The resolved outputs folder, refused unless it is new, empty or the engine's own, and
    unless this stages file may use its pipeline folder."""
    given = root / settings["outputs"]
    outputs = given.resolve()
    store = Store(outputs)
    problem = (f"{given} is a broken symbolic link" if given.is_symlink() and not given.exists() else
               store.check_folder() or store.check_owner(settings["name"], file))
    if problem:
        key = "outputs" if "outputs" in where.pipeline_keys else None
        raise where.error(None, key, problem, table="pipeline" if key else None)
    return outputs


def _nested_deeper_than(value: Any, limit: int) -> bool:
    """Whether tables and arrays nest more than `limit` deep in a parsed TOML value (walked
    without recursion, so that any depth is safe)."""
    todo = [(value, 1)]
    while todo:
        v, depth = todo.pop()
        for child in v.values() if isinstance(v, dict) else v:
            if isinstance(child, (dict, list)):
                if depth + 1 > limit:
                    return True
                todo.append((child, depth + 1))
    return False


# ---------------------------------------------------------------------------------------------


@dataclass
class _Table:
    """A [stages.NAME] table split into its parts, before expansion."""

    name: str
    kind: str
    module: types.ModuleType
    inputs: list[str]
    matrix: dict[str, Any]
    """Dotted key -> an array of values, or a table of named values (name -> value)."""
    foreach: str | None
    params: dict[str, Any]
    where: _Where
    """Names lines of the file the table is written in (an included one's own)."""
    root: Path
    """The folder of that file: the table's relative paths are taken from it."""


class _Where:
    """Builds 'file:line: [stages.NAME] key: message' errors."""

    def __init__(self, file: Path):
        self.file = file
        self.text = ""
        self.pipeline_keys: set[str] = set()

    def line_of(self, table: str | None, key: str | None) -> int | None:
        lines = self.text.splitlines()
        header = re.compile(r"^\s*\[\s*" + re.escape(table or "") + r"\s*\]") if table else None
        start = 0
        if header:
            for i, line in enumerate(lines):
                if header.match(line):
                    start = i
                    break
            else:
                return None
        if key:
            key_re = re.compile(r"^\s*" + re.escape(key.split(".")[0].split("[")[0]) + r"\s*=")
            for i in range(start + (1 if header else 0), len(lines)):
                if header and re.match(r"^\s*\[", lines[i]):
                    break
                if key_re.match(lines[i]):
                    return i + 1
        return start + 1 if header else None

    def error(self, stage: str | None, key: str | None, message: str, table: str | None = None) -> UserError:
        table = table or (f"stages.{stage}" if stage else None)
        head, dot, rest = (key or "").partition(".")
        if table and dot and "[" not in head and self.line_of(f"{table}.{head}", None) is not None:
            return self.error(None, rest, message, table=f"{table}.{head}")  # a [stages.NAME.sub] table's key
        line = self.line_of(table, key)
        parts = [f"{self.file}:{line}:" if line else f"{self.file}:"]
        if table:
            parts.append(f"[{table}]")
        if key:
            parts.append(f"{key}:")
        elif table:
            parts[-1] += ":"
        return UserError(" ".join(parts) + " " + message)


def _pipeline_settings(table: Any, file: Path, where: _Where) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise where.error(None, "pipeline", "expected a [pipeline] table")
    out = {"name": file.stem, "outputs": "outputs", "device": "auto", "seed": 0}
    where.pipeline_keys = set(table)
    for key, value in table.items():
        err = lambda msg: where.error(None, key, msg, table="pipeline")  # noqa: E731
        if key not in out:
            raise err("unknown key" + P.did_you_mean(key, out))
        if key == "seed":
            if not isinstance(value, int) or isinstance(value, bool):
                raise err(f"expected integer, got {P.describe(value)}")
            if not 0 <= value <= MAX_SEED:
                raise err(f"expected an integer from 0 to 2^63 - 1, got {value}")
        elif not isinstance(value, str) or not value:
            raise err(f"expected string, got {P.describe(value)}")
        elif unprintable(value):
            raise err(f"{value!r} holds unprintable characters (control, format or unassigned)")
        if key == "device" and value not in DEVICES:
            raise err(f"expected one of {', '.join(DEVICES)}, got {value!r}")
        if key == "name" and (not PIPELINE_NAME.fullmatch(value) or value in RESERVED_PIPELINE_NAMES
                              or len(value) > 100):
            raise err(f"{value!r} is not a usable pipeline name (letters, digits, '_', '-', '.'; "
                      f"not {', '.join(sorted(RESERVED_PIPELINE_NAMES))})")
        out[key] = value
    if not PIPELINE_NAME.fullmatch(out["name"]) or out["name"] in RESERVED_PIPELINE_NAMES:
        raise where.error(None, None, f"the file's name {file.stem!r} is not a usable pipeline name; "
                          f"set [pipeline] name", table="pipeline" if table else None)
    return out


def unprintable(text: str) -> bool:
    """Whether a text holds control, format, surrogate, unassigned or line-separator characters:
    never shown or used as a name."""
    return any(unicodedata.category(c)[0] == "C" or unicodedata.category(c) in ("Zl", "Zp") for c in text)


def known_kinds() -> list[str]:
    import pipeline.stages

    return sorted(m.name for m in pkgutil.iter_modules(pipeline.stages.__path__) if not m.name.startswith("_"))


def _module_source(modname: str) -> Path | None:
    """The source file of a module, found on sys.path without importing it or its packages."""
    *packages, last = modname.split(".")
    for entry in sys.path:
        folder = Path(entry or os.getcwd()).joinpath(*packages)
        for candidate in (folder / f"{last}.py", folder / last / "__init__.py"):
            if candidate.is_file():
                return candidate
    return None


def _declares_kind(source: Path) -> str | None:
    """Why a module's source is not a stage kind (no top-level `Params` class or `run`
    function), read without executing it; None if it is one."""
    try:
        tree = ast.parse(source.read_bytes(), filename=str(source))
    except (OSError, SyntaxError, ValueError) as e:
        return f"cannot be read: {type(e).__name__}: {e}"
    classes = {n.name for n in tree.body if isinstance(n, ast.ClassDef)}
    functions = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
    missing = [what for what, ok in (("`Params` class", "Params" in classes), ("`run(ctx, params)` function",
                                     "run" in functions)) if not ok]
    return f"is not a stage kind: {source} has no {' and no '.join(missing)}" if missing else None


def load_kind(kind: str) -> types.ModuleType:
    """Import a kind's module: `NAME` is pipeline/stages/NAME.py; a dotted name is a module of
    the user's, imported only if its source (read first, not run) defines `Params` and `run`."""
    modname = kind if "." in kind else f"pipeline.stages.{kind}"
    if "." in kind and not kind.startswith("pipeline.stages."):
        source = _module_source(modname)
        if source is None:
            raise UserError(f"unknown kind {kind!r}: no module file {kind.replace('.', '/')}.py on the Python path"
                            + P.did_you_mean(kind, known_kinds()))
        problem = _declares_kind(source)
        if problem:
            raise UserError(f"kind {kind!r} {problem}")
    try:
        module = importlib.import_module(modname)
    except ModuleNotFoundError as e:
        if e.name and (modname == e.name or modname.startswith(e.name + ".")):
            raise UserError(f"unknown kind {kind!r}" + P.did_you_mean(kind, known_kinds())
                            + f" (known kinds: {', '.join(known_kinds()) or 'none'})") from None
        raise UserError(f"kind {kind!r} could not be imported: {e}") from None
    except Exception as e:  # a broken kind module is reported, not dumped
        raise UserError(f"kind {kind!r} failed to import: {type(e).__name__}: {e}") from None
    if not (isinstance(getattr(module, "Params", None), type) and dataclasses.is_dataclass(module.Params)):
        raise UserError(f"kind {kind!r} ({module.__file__}) has no `Params` dataclass")
    if not callable(getattr(module, "run", None)):
        raise UserError(f"kind {kind!r} ({module.__file__}) has no `run(ctx, params)` function")
    return module


def _read_table(name: str, table: dict[str, Any], where: _Where,
                root: Path) -> _Table:
    kind = table.get("kind")
    if kind is None:
        raise where.error(name, None, "missing key 'kind' (the stage kind, a module in pipeline/stages/)")
    if not isinstance(kind, str) or not KIND_NAME.fullmatch(kind):
        raise where.error(name, "kind", f"expected a kind name, got {P.describe(kind)}")
    try:
        module = load_kind(kind)
    except UserError as e:
        raise where.error(name, "kind", str(e)) from None

    inputs = table.get("inputs", [])
    if not isinstance(inputs, list) or not all(isinstance(i, str) for i in inputs):
        raise where.error(name, "inputs", f"expected an array of stage names, got {P.describe(inputs)}")
    if len(set(inputs)) != len(inputs):
        raise where.error(name, "inputs", "lists a stage twice")

    fields = {f.name for f in dataclasses.fields(module.Params)}
    matrix = table.get("matrix", {})
    if not isinstance(matrix, dict):
        raise where.error(name, "matrix", f"expected a table of arrays, got {P.describe(matrix)}")
    # { cameras.grid_n = [...] } sweeps a nested parameter; { objects = { a = [...], b = [...] } }
    # sweeps a parameter that is itself an array or a table, each value named.
    matrix = _matrix_entries(matrix, module.Params)
    for key, values in matrix.items():
        head = key.split(".")[0]
        if head not in fields:
            raise where.error(name, f"matrix.{key}", f"not a parameter of kind {kind!r}" + P.did_you_mean(head, fields))
        if _nested_get(table, key) is not None:
            raise where.error(name, f"matrix.{key}", "is also set as a plain parameter; set it in one place")
        if isinstance(values, dict):  # named values: the names label the instances
            if not values:
                raise where.error(name, f"matrix.{key}", "expected at least one named value, got an empty table")
            labels = list(values)
        elif not isinstance(values, list) or not values:
            raise where.error(name, f"matrix.{key}", f"expected a non-empty array, got {P.describe(values)}")
        else:
            for v in values:
                if not isinstance(v, (str, int, float, bool)):
                    raise where.error(name, f"matrix.{key}", f"an array's values must be strings, numbers or booleans "
                                      f"(they name the instances), got {P.describe(v)}; give arrays and tables by "
                                      f"name instead: matrix.{key} = {{ NAME = VALUE, ... }}")
            labels = [_label(v) for v in values]
        for text in labels:
            if unprintable(text) or not text:
                raise where.error(name, f"matrix.{key}", f"{text!r}: a matrix value names stage instances and may "
                                  f"not be empty or hold unprintable characters (control, format or unassigned)")
        if len(set(labels)) != len(labels):
            raise where.error(name, f"matrix.{key}", "lists a value twice")

    foreach = table.get("foreach")
    if foreach is not None:
        if not isinstance(foreach, str):
            raise where.error(name, "foreach", f"expected a stage name, got {P.describe(foreach)}")
        if "@" in foreach:
            raise where.error(name, "foreach", "takes a stage's table name, without '@' (name its instances in "
                                               "inputs)")
        if not any(ref.partition("@")[0] == foreach for ref in inputs):
            raise where.error(name, "foreach", f"{foreach!r} must also be listed in inputs (whole, or instances of "
                                               f"it)")

    params = {k: v for k, v in table.items() if k not in STAGE_KEYS}
    return _Table(name, kind, module, inputs, matrix, foreach, params, where, root)


def _dependency_order(specs: dict[str, _Table]) -> list[str]:
    deps: dict[str, list[str]] = {}
    for name, spec in specs.items():
        where = spec.where
        deps[name] = []
        for ref in spec.inputs:
            base = ref.partition("@")[0]
            if base not in specs:
                raise where.error(name, "inputs", f"unknown stage {ref!r}" + P.did_you_mean(base, specs))
            if base == name:
                raise where.error(name, "inputs", "a stage cannot take itself as input")
            deps[name].append(base)

    order: list[str] = []
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done

    def visit(name: str, path: list[str]) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            cycle = path[path.index(name):] + [name]
            raise specs[cycle[0]].where.error(cycle[0], "inputs", "dependency cycle: " + " -> ".join(cycle))
        state[name] = 1
        for up in deps[name]:
            visit(up, path + [name])
        state[name] = 2
        order.append(name)

    for name in specs:
        visit(name, [])
    return order


def _expand(spec: _Table, done: dict[str, Stage], bases: dict[str, list[str]], root: Path, outputs: Path):
    """The instances of one table. `root` is the stages file's folder (the cache key's paths are
    relative to it); the table's own relative paths are taken from its file's (spec.root)."""
    where = spec.where
    upstream_choices: list[list[tuple[str | None, dict[str, Any]]]] = [[(None, {})]]
    if spec.foreach:
        chosen: list[str] = []
        for ref in spec.inputs:
            if ref.partition("@")[0] == spec.foreach:
                chosen += [n for n in _instances(ref, spec, done, bases) if n not in chosen]
        upstream_choices = [[(n, done[n].labels) for n in chosen]]
    keys = list(spec.matrix)
    choices = [list(v.items()) if isinstance(v, dict) else [(_label(x), x) for x in v]
               for v in (spec.matrix[k] for k in keys)]
    combos = list(itertools.product(*choices))
    for (fe_instance, fe_labels), combo in itertools.product(upstream_choices[0], combos):
        own = {k: value for k, (_, value) in zip(keys, combo)}
        named = {k: label if isinstance(spec.matrix[k], dict) else value for k, (label, value) in zip(keys, combo)}
        labels = {**fe_labels, **named}
        name = spec.name + ("@" + ",".join(f"{k}={_label(v)}" for k, v in labels.items()) if labels else "")
        try:
            params = P.build(spec.module.Params, _with_values(spec.params, own), spec.root)
        except P.ParamError as e:
            raise where.error(spec.name, _matrix_key(e.key, own), e.message + (f" (in instance {name})" if labels else "")
                              ) from None
        for key, path in P.input_paths(params).items():
            problem = input_problem(path, outputs)
            if problem:
                raise where.error(spec.name, _matrix_key(key, own), problem + (f" (in instance {name})" if labels else ""))
        slots = []
        for ref in spec.inputs:
            base = ref.partition("@")[0]
            instances = _instances(ref, spec, done, bases)
            if base == spec.foreach:
                # Of the foreach stage, this instance's own, under the ref(s) that name it.
                if fe_instance in instances:
                    slots.append(InputSlot(ref, (fe_instance,)))
                continue
            if labels:
                instances = [n for n in instances if _agrees(done[n].labels, labels)]
                if not instances:
                    raise where.error(spec.name, "inputs", f"{ref!r}: no instance of {base!r} agrees with {name} "
                                      f"on its matrix values (instances: {', '.join(bases[base])})")
            slots.append(InputSlot(ref, tuple(instances)))
        yield Stage(name=name, base=spec.name, kind=spec.kind, module=spec.module, params=params,
                    params_json=P.to_json(params, root), inputs=slots, labels=labels)


def _instances(ref: str, spec: _Table, done: dict[str, Stage], bases: dict[str, list[str]]) -> list[str]:
    """The instances an input ref names: every instance of a table, or those a selector picks."""
    base, _, selector = ref.partition("@")
    instances = bases[base]
    if not selector:
        return list(instances)
    wanted = _parse_selector(selector)
    if wanted is None:
        raise spec.where.error(spec.name, "inputs", f"{ref!r}: expected NAME@key=value[,key=value]")
    found = [n for n in instances if _matches(done[n].labels, wanted)]
    if not found:
        raise spec.where.error(spec.name, "inputs", f"{ref!r} matches no instance of {base!r} "
                               f"(instances: {', '.join(bases[base])})")
    return found


def _matrix_entries(matrix: dict[str, Any], cls: type | None, prefix: str = "") -> dict[str, Any]:
    """A matrix table as {dotted key: array of values, or table of named values}: a table goes
    one level down where its key names a nested dataclass of `cls` (or a key `cls` does not
    know, for the caller to refuse), and is a table of named values where the parameter is
    anything else (an array of objects, a table)."""
    out = {}
    types_ = P.hints(cls) if cls is not None and dataclasses.is_dataclass(cls) else {}
    for key, value in matrix.items():
        tp = types_.get(key)
        inner = _dataclass_of(tp) if tp is not None else None
        if isinstance(value, dict) and (inner is not None or tp is None):
            out.update(_matrix_entries(value, inner, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _dataclass_of(tp: Any) -> type | None:
    """The dataclass a parameter's type is (or is optionally), else None."""
    import typing

    if dataclasses.is_dataclass(tp):
        return tp
    if typing.get_origin(tp) is typing.Annotated:
        return _dataclass_of(typing.get_args(tp)[0])
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        found = [_dataclass_of(a) for a in typing.get_args(tp) if a is not type(None)]
        return found[0] if len(found) == 1 else None
    return None


def _matrix_key(key: str, own: dict[str, Any]) -> str:
    """A parameter's key as the stages file gives it: under `matrix.` when a matrix value holds it."""
    for k in own:
        if key == k or key.startswith(k + ".") or key.startswith(k + "["):
            return f"matrix.{key}"
    return key


def _nested_get(table: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        if not isinstance(table, dict) or part not in table:
            return None
        table = table[part]
    return table


def _with_values(params: dict[str, Any], values: dict[str, Any]) -> dict[str, Any]:
    """A copy of a table's parameters with matrix values set, dotted keys into nested tables."""
    out = dict(params)
    for dotted, value in values.items():
        *path, last = dotted.split(".")
        node = out
        for part in path:
            child = node.get(part)
            node[part] = dict(child) if isinstance(child, dict) else {}
            node = node[part]
        node[last] = value
    return out


def _label(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _parse_selector(selector: str) -> dict[str, str] | None:
    wanted = {}
    for part in selector.split(","):
        key, eq, value = part.partition("=")
        if not eq or not key:
            return None
        wanted[key.strip()] = value.strip()
    return wanted


def _agrees(theirs: dict[str, Any], ours: dict[str, Any]) -> bool:
    """Whether two instances' matrix values agree on every key they share."""
    return all(_label(theirs[k]) == _label(ours[k]) for k in theirs.keys() & ours.keys())


def _matches(labels: dict[str, Any], wanted: dict[str, str]) -> bool:
    for key, text in wanted.items():
        if key not in labels:
            return False
        value = labels[key]
        if _label(value) == text:
            continue
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                if float(text) == float(value):
                    continue
            except ValueError:
                pass
        return False
    return True
