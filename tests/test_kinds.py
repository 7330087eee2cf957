"""Every stage kind declares its parameters with a docstring under each field."""

import dataclasses

import pytest

from pipeline.engine import graph, params


def _fields_without_docs(cls, prefix=""):
    docs = params.field_docs(cls)
    missing = []
    for f in dataclasses.fields(cls):
        if f.name not in docs:
            missing.append(prefix + f.name)
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        sub = type(default) if dataclasses.is_dataclass(default) else None
        if isinstance(default, list) and default and dataclasses.is_dataclass(default[0]):
            sub = type(default[0])
        if sub is not None:
            missing += _fields_without_docs(sub, f"{prefix}{f.name}.")
    return missing


@pytest.mark.parametrize("kind", graph.known_kinds())
def test_every_parameter_is_documented(kind):
    module = graph.load_kind(kind)
    assert module.__doc__, f"kind {kind} has no module docstring"
    assert _fields_without_docs(module.Params) == []


def test_the_kinds_command_lists_parameters(project):
    code, out, _ = project.cli("kinds", "scene")
    assert code == 0 and "[cameras]" in out and "width = 200" in out and "Image width, pixels." in out
