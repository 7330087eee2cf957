"""Each kind declares what it writes (pipeline/engine/artifacts.py): a stage that does not write a
declared output fails naming it, consumers choose inputs by what they declare, and the shipped
kinds' declarations hold together."""

import pytest

from pipeline.engine.artifacts import Artifact, Outputs
from pipeline.engine.graph import known_kinds, load_kind

FORGETFUL = '''
"""Test kind: declares a table (and, with `extra`, a second file) and writes what `write` lists."""
from dataclasses import dataclass, field

from pipeline.engine.artifacts import Artifact, Outputs


@dataclass
class Params:
    write: list[str] = field(default_factory=list)
    """Files to write."""
    extra: bool = False
    """Declare extra.txt as written too."""


OUTPUTS = Outputs(table=Artifact("table.csv", "a table"),
                  extra=Artifact("extra.txt", "an extra file", when=lambda p: p.extra),
                  maybe=Artifact("maybe.txt", "written when it can be", optional=True))


def run(ctx, p):
    for name in p.write:
        (ctx.out / name).write_text("1")
'''

READER = '''
"""Test kind: reads the table of the input that declares one."""
from dataclasses import dataclass


@dataclass
class Params:
    pass


def run(ctx, p):
    inp = ctx.provider("table", "list a forgetful stage")
    (ctx.out / "copy.csv").write_text(inp.path("table").read_text())
'''


def _stages(project, write: str, extra: bool = False, reader: bool = False) -> None:
    text = (f'[pipeline]\nname = "t"\n[stages.a]\nkind = "kinds.forgetful"\nwrite = {write}\n'
            f'extra = {str(extra).lower()}\n')
    if reader:
        text += '[stages.b]\nkind = "kinds.reader"\ninputs = ["a"]\n'
    project.stages(text)


def test_a_stage_that_skips_a_declared_output_fails_naming_it(project):
    project.write("kinds/forgetful.py", FORGETFUL)
    _stages(project, "[]")
    code, _, err = project.cli("run", "--rerun", "off")
    assert code != 0
    assert "stage a (kind kinds.forgetful) did not write its declared output table.csv (table)" in err, err
    assert "Traceback" not in err
    assert not (project.root / "outputs" / "t" / "a").exists()

    _stages(project, '["table.csv"]', extra=True)  # extra.txt is declared now, and missing
    code, _, err = project.cli("run", "--rerun", "off")
    assert code != 0 and "extra.txt (extra)" in err and "table.csv" not in err.split("did not write")[-1], err

    _stages(project, '["table.csv", "extra.txt"]', extra=True)  # maybe.txt is optional
    assert project.cli("run", "--rerun", "off")[0] == 0


def test_a_consumer_finds_its_input_by_what_it_declares(project):
    project.write("kinds/forgetful.py", FORGETFUL)
    project.write("kinds/reader.py", READER)
    _stages(project, '["table.csv"]', reader=True)
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    assert (project.root / "outputs" / "t" / "b" / "copy.csv").read_text() == "1"

    project.stages('[pipeline]\nname = "t"\n[stages.c]\nkind = "kinds.counter"\n'
                   '[stages.b]\nkind = "kinds.reader"\ninputs = ["c"]\n')
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 2
    assert "no input declares 'table'; list a forgetful stage (inputs: c (kinds.counter))" in err, err


def test_outputs_expand_their_fields_from_the_params():
    class P:
        methods = ["a", "b"]

    out = Outputs(pic=Artifact("{method}_color.png", "a picture", each=lambda p: [{"method": m} for m in p.methods]),
                  ckpt=Artifact("ck/model_{iteration:05d}.npz", "a checkpoint", optional=True))
    assert out.expected(P()) == [("pic", "a_color.png"), ("pic", "b_color.png")]
    assert out["ckpt"].resolve(iteration=42) == "ck/model_00042.npz"
    with pytest.raises(ValueError, match="needs its fields"):
        out["ckpt"].resolve()


@pytest.mark.parametrize("kind", known_kinds())
def test_every_shipped_kind_declares_its_outputs_consistently(kind):
    module = load_kind(kind)
    outputs = module.OUTPUTS
    assert isinstance(outputs, Outputs) and "metrics" in outputs, kind
    paths = [a.path for _, a in outputs.items()]
    assert len(paths) == len(set(paths)), f"{kind} declares a path twice"
    defaults = module.Params()
    for name, a in outputs.items():
        assert a.about, f"{kind}.{name} says nothing of what it holds"
        assert not a.path.startswith("/") and ".." not in a.path
        if a.camera is not None:
            assert a.camera in outputs, f"{kind}.{name}'s camera {a.camera!r} is not declared"
        if a.when is not None:
            assert isinstance(a.when(defaults), bool)


def _string_constants(source: str) -> list[str]:
    """Every string constant of a module's code, docstrings left out."""
    import ast

    tree = ast.parse(source)
    docstrings = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list):
            for stmt in body:
                if isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant) and isinstance(stmt.value.value, str):
                    docstrings.add(id(stmt.value))
    return [n.value for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docstrings]


def test_no_stage_module_spells_another_kinds_file_names():
    """Consumers read other kinds' outputs through their declarations: no string in a stage
    module's code holds a file name that another kind declares and its own kind does not."""
    from pathlib import Path

    kinds = known_kinds()
    declared = {k: {a.path.split("{")[0] for _, a in load_kind(k).OUTPUTS.items()} for k in kinds}

    def file_names(paths):  # names with an extension, and their last parts ("sensor/depth.npy" -> "depth.npy")
        return {p for path in paths if "." in path for p in (path, path.rsplit("/", 1)[-1])}

    found = []
    for k in kinds:
        strings = _string_constants(Path(load_kind(k).__file__).read_text())
        own = file_names(declared[k])
        theirs = set().union(*(file_names(declared[o]) for o in kinds if o != k)) - own
        found += [(k, name, s) for s in strings for name in theirs if name in s]
    assert not found, found
