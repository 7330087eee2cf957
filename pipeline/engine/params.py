"""Stage parameters: each kind declares a dataclass `Params`; values from stages.toml are
checked against its type hints here, with messages that name the offending key.

Supported field types: bool, int, float, str, pathlib.Path, `InputPath` (a file or folder the
stage reads, hashed into the cache key), Literal[...], list[T], tuple[T, ...], dict[str, T],
T | None and nested dataclasses (TOML sub-tables). A number's allowed interval is part of its
type, `Annotated[int, Range(1)]` (or an alias: `PositiveInt`, `Fraction`, ...), and a float is
always finite; a dataclass whose fields constrain each other checks them in a
`check_params(self)` method that raises `ParamError`. So every value is checked when the stages
file is loaded, before any stage runs.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import pathlib
import textwrap
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Union


class _InputPathMarker:
    """Marks a Path parameter as a dependency: its content is hashed into the stage's key."""

    def __repr__(self) -> str:
        return "InputPath"


INPUT_PATH = _InputPathMarker()
InputPath = Annotated[pathlib.Path, INPUT_PATH]
"""A file or folder the stage reads. Relative paths are taken from the stages file's folder."""


@dataclass(frozen=True)
class Range:
    """The interval a number must lie in: `Annotated[float, Range(0, 1)]`. `lo_open` / `hi_open`
    exclude the bound itself; None is unbounded on that side."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def holds(self, x: float) -> bool:
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        return not (self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi))

    def __str__(self) -> str:
        def num(x: float) -> str:
            return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"

        lo = None if self.lo is None else ("> " if self.lo_open else ">= ") + num(self.lo)
        hi = None if self.hi is None else ("< " if self.hi_open else "<= ") + num(self.hi)
        if lo and hi:
            return f"in {'(' if self.lo_open else '['}{num(self.lo)}, {num(self.hi)}{')' if self.hi_open else ']'}"
        return lo or hi or "any"


PositiveInt = Annotated[int, Range(1)]
"""An integer of 1 or more (a count that cannot be zero)."""
NonNegativeInt = Annotated[int, Range(0)]
"""An integer of 0 or more (a count where 0 means none or off)."""
PositiveFloat = Annotated[float, Range(0, lo_open=True)]
"""A number above 0 (a length, a step, a scale)."""
NonNegativeFloat = Annotated[float, Range(0)]
"""A number of 0 or more (a weight where 0 is off)."""
Fraction = Annotated[float, Range(0, 1)]
"""A number from 0 to 1."""


class ParamError(Exception):
    """A parameter value does not fit its declared type. `key` is the dotted key path."""

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key
        self.message = message


def describe(value: Any) -> str:
    kind = {bool: "boolean", int: "integer", float: "number", str: "string",
            list: "array", dict: "table"}.get(type(value), type(value).__name__)
    shown = repr(value)
    if len(shown) > 40:
        shown = shown[:37] + "..."
    return f"{kind} {shown}"


def type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Annotated:
        base, *extra = typing.get_args(tp)
        if INPUT_PATH in extra:
            return "path to an existing file or folder"
        ranges = [str(r) for r in extra if isinstance(r, Range)]
        return " ".join([type_name(base), *ranges])
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(type_name(a) for a in typing.get_args(tp) if a is not type(None))
    if origin is list and typing.get_args(tp):
        return f"array of {type_name(typing.get_args(tp)[0])}"
    if origin is tuple and len(typing.get_args(tp)) == 2 and typing.get_args(tp)[1] is Ellipsis:
        return f"array of {type_name(typing.get_args(tp)[0])}"
    if origin in (list, tuple):
        return "array"
    if origin is dict or dataclasses.is_dataclass(tp):
        return "table"
    return {bool: "boolean", int: "integer", float: "number", str: "string",
            pathlib.Path: "path"}.get(tp, getattr(tp, "__name__", str(tp)))


def coerce(value: Any, tp: Any, key: str, base_dir: pathlib.Path) -> Any:
    """Check `value` (as parsed from TOML) against type `tp`; return the typed value."""

    def fail() -> ParamError:
        return ParamError(key, f"expected {type_name(tp)}, got {describe(value)}")

    origin = typing.get_origin(tp)
    if origin is Annotated:
        base, *extra = typing.get_args(tp)
        if INPUT_PATH in extra:
            if not isinstance(value, str) or not value:
                raise fail()
            path = pathlib.Path(value).expanduser()
            return path if path.is_absolute() else base_dir / path
        typed = coerce(value, base, key, base_dir)
        for r in extra:
            if isinstance(r, Range) and not r.holds(typed):
                raise ParamError(key, f"expected {type_name(tp)}, got {describe(value)}")
        return typed
    if origin is Literal:
        if value in typing.get_args(tp) and type(value) in {type(a) for a in typing.get_args(tp)}:
            return value
        raise fail()
    if origin in (Union, types.UnionType):
        arms = [a for a in typing.get_args(tp) if a is not type(None)]
        errors = []
        for arm in arms:
            try:
                return coerce(value, arm, key, base_dir)
            except ParamError as e:
                if _container(arm) == _container_of(value):
                    errors.append(e)
        if len(errors) == 1:  # one arm of the value's shape (an array, a table): its own, precise error
            raise errors[0]
        raise fail()
    if origin is list:
        (item,) = typing.get_args(tp) or (Any,)
        if not isinstance(value, list):
            raise fail()
        return [coerce(v, item, f"{key}[{i}]", base_dir) for i, v in enumerate(value)]
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise fail()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], f"{key}[{i}]", base_dir) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ParamError(key, f"expected an array of {len(args)} values, got {len(value)}")
        return tuple(coerce(v, a, f"{key}[{i}]", base_dir) for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict:
        _, item = typing.get_args(tp) or (str, Any)
        if not isinstance(value, dict):
            raise fail()
        return {k: coerce(v, item, f"{key}.{k}", base_dir) for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise fail()
        return build(tp, value, base_dir, prefix=f"{key}.")
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise fail()
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise fail()
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ParamError(key, f"expected a finite number, got {value!r}")
            return float(value)
        raise fail()
    if tp is str:
        if isinstance(value, str):
            return value
        raise fail()
    if tp is pathlib.Path:
        if isinstance(value, str) and value:
            return pathlib.Path(value)
        raise fail()
    raise ParamError(key, f"parameter type {tp!r} is not supported by the engine")


def _container(tp: Any) -> str:
    """'array', 'table' or 'value': the TOML shape a type takes."""
    origin = typing.get_origin(tp)
    if origin is Annotated:
        return _container(typing.get_args(tp)[0])
    if origin in (list, tuple):
        return "array"
    return "table" if origin is dict or dataclasses.is_dataclass(tp) else "value"


def _container_of(value: Any) -> str:
    return "array" if isinstance(value, list) else "table" if isinstance(value, dict) else "value"


def hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def build(cls: type, table: dict[str, Any], base_dir: pathlib.Path, prefix: str = "") -> Any:
    """Make an instance of dataclass `cls` from a TOML table, checking every key."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    types_ = hints(cls)
    for key in table:
        if key not in known:
            raise ParamError(prefix + key, "unknown parameter" + did_you_mean(key, known))
    values = {}
    for name, f in known.items():
        if name in table:
            values[name] = coerce(table[name], types_[name], prefix + name, base_dir)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ParamError(prefix + name, "required parameter is missing")
    obj = cls(**values)
    check = getattr(obj, "check_params", None)
    if check is not None:
        try:
            check()
        except ParamError as e:
            raise ParamError(prefix + e.key, e.message) from None
    return obj


def is_input_path(tp: Any) -> bool:
    """True for `InputPath` and `InputPath | None`."""
    if typing.get_origin(tp) in (Union, types.UnionType):
        return any(is_input_path(a) for a in typing.get_args(tp))
    return typing.get_origin(tp) is Annotated and INPUT_PATH in typing.get_args(tp)[1:]


def input_paths(params: Any, prefix: str = "") -> dict[str, pathlib.Path]:
    """The `InputPath` fields of a params instance (nested ones included), by dotted key."""
    found: dict[str, pathlib.Path] = {}
    types_ = hints(type(params))
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        tp = types_[f.name]
        if is_input_path(tp):
            if value is not None:
                found[prefix + f.name] = pathlib.Path(value)
        elif dataclasses.is_dataclass(value):
            found.update(input_paths(value, prefix + f.name + "."))
        elif isinstance(value, (list, tuple)):
            for i, item in enumerate(value):
                if dataclasses.is_dataclass(item):
                    found.update(input_paths(item, f"{prefix}{f.name}[{i}]."))
    return found


def to_json(params: Any, base_dir: pathlib.Path | None = None) -> Any:
    """Params as plain JSON values, for the cache key and for `status` diffs.

    Paths under `base_dir` are written relative to it, so that moving the project folder does
    not change any key.
    """
    if dataclasses.is_dataclass(params):
        return {f.name: to_json(getattr(params, f.name), base_dir) for f in dataclasses.fields(params)}
    if isinstance(params, (list, tuple)):
        return [to_json(v, base_dir) for v in params]
    if isinstance(params, dict):
        return {str(k): to_json(v, base_dir) for k, v in params.items()}
    if isinstance(params, pathlib.PurePath):
        if base_dir is not None and params.is_absolute():
            try:
                return params.relative_to(base_dir).as_posix()
            except ValueError:
                pass
        return params.as_posix()
    return params


def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass (the nerfstudio convention),
    those of the dataclasses it extends included."""
    docs = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not dataclasses.is_dataclass(klass):
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        body = ast.parse(source).body[0].body
        for stmt, nxt in zip(body, body[1:] + [None]):
            if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
                if (isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                        and isinstance(nxt.value.value, str)):
                    docs[stmt.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


def did_you_mean(word: str, choices) -> str:
    """' (did you mean 'x'?)' for the closest of `choices`, or '' when none is close."""
    import difflib

    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""
