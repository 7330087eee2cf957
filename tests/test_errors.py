"""Malformed stages files and bad flags: exit status 2, one line naming file, table and key,
no traceback."""

import subprocess
import sys

import pytest

from conftest import REPO

OK_A = '[stages.a]\nkind = "kinds.counter"\n'

# (stages.toml text, substrings the one-line message must hold)
CASES = [
    ("[pipeline\nname = 'x'\n", ["stages.toml:1:", "invalid TOML"]),
    ("[pipeline]\nname = \n", ["stages.toml:2:", "invalid TOML"]),
    ("[pipeline]\nname = 'a'\nname = 'b'\n", ["stages.toml:3:", "invalid TOML"]),
    (OK_A + "value = \n", ["stages.toml:3:", "invalid TOML"]),
    ('[pipeline]\nname = "open\n', ["stages.toml:2:", "invalid TOML"]),
    ("foo = 1\n" + OK_A, ["foo:", "unknown top-level key"]),
    ("[pipeline]\nnmae = 'x'\n", ["[pipeline] nmae:", "did you mean 'name'"]),
    ("[pipeline]\nseed = 'zero'\n", ["stages.toml:2: [pipeline] seed:", "expected integer"]),
    ("[pipeline]\ndevice = 'gpu'\n", ["[pipeline] device:", "auto, cpu, cuda"]),
    ("[pipeline]\nname = 'cache'\n", ["[pipeline] name:", "not a usable pipeline name"]),
    ("[pipeline]\nname = 5\n", ["[pipeline] name:", "expected string"]),
    ("pipeline = 5\n", ["pipeline:", "expected a [pipeline] table"]),
    ("stages = 5\n", ["stages:", "expected [stages.NAME] tables"]),
    ("[stages]\na = 5\n", ["[stages.a]:", "expected a table"]),
    ('[stages."a b"]\nkind = "kinds.counter"\n', ["[stages.a b]:", "stage names are"]),
    ("[stages.a]\nvalue = 1\n", ["stages.toml:1: [stages.a]:", "missing key 'kind'"]),
    ("[stages.a]\nkind = 5\n", ["stages.toml:2: [stages.a] kind:", "expected a kind name"]),
    ('[stages.a]\nkind = "nosuch"\n', ["[stages.a] kind:", "unknown kind 'nosuch'"]),
    ('[stages.a]\nkind = "kinds.nosuch"\n', ["[stages.a] kind:", "unknown kind 'kinds.nosuch'"]),
    ('[stages.a]\nkind = "kinds.noparams"\n', ["[stages.a] kind:", "is not a stage kind", "has no `Params` class"]),
    ('[stages.a]\nkind = "kinds.explodes"\n', ["[stages.a] kind:", "failed to import: RuntimeError: boom"]),
    ('[stages.a]\nkind = "kinds..x"\n', ["[stages.a] kind:", "expected a kind name"]),
    (OK_A + 'inputs = "b"\n', ["stages.toml:3: [stages.a] inputs:", "expected an array of stage names"]),
    (OK_A + "inputs = [1]\n", ["[stages.a] inputs:", "expected an array of stage names"]),
    (OK_A + 'inputs = ["z"]\n', ["[stages.a] inputs:", "unknown stage 'z'"]),
    (OK_A + 'inputs = ["a"]\n', ["[stages.a] inputs:", "cannot take itself"]),
    (OK_A + 'inputs = ["b"]\n[stages.b]\nkind = "kinds.counter"\ninputs = ["a"]\n',
     ["inputs:", "dependency cycle: a -> b -> a"]),
    (OK_A + 'inputs = ["c"]\n[stages.b]\nkind = "kinds.counter"\ninputs = ["a"]\n'
     '[stages.c]\nkind = "kinds.counter"\ninputs = ["b"]\n', ["dependency cycle:", "a -> c -> b -> a"]),
    (OK_A + '[stages.b]\nkind = "kinds.counter"\ninputs = ["a", "a"]\n', ["[stages.b] inputs:", "lists a stage twice"]),
    (OK_A + "valeu = 3\n", ["stages.toml:3: [stages.a] valeu:", "unknown parameter (did you mean 'value'?)"]),
    (OK_A + 'value = "ten"\n', ["stages.toml:3: [stages.a] value:", "expected integer, got string 'ten'"]),
    (OK_A + "value = 1.5\n", ["[stages.a] value:", "expected integer, got number 1.5"]),
    (OK_A + "value = true\n", ["[stages.a] value:", "expected integer, got boolean True"]),
    (OK_A + "matrix = 5\n", ["[stages.a] matrix:", "expected a table of arrays"]),
    (OK_A + "matrix = { valeu = [1] }\n", ["[stages.a] matrix.valeu:", "not a parameter of kind"]),
    (OK_A + "matrix = { value = [] }\n", ["[stages.a] matrix.value:", "expected a non-empty array"]),
    (OK_A + "matrix = { value = [[1]] }\n", ["[stages.a] matrix.value:", "values must be strings, numbers or booleans"]),
    (OK_A + "value = 1\nmatrix = { value = [2] }\n", ["[stages.a] matrix.value:", "also set as a plain parameter"]),
    (OK_A + "matrix = { value = [2, 2] }\n", ["[stages.a] matrix.value:", "lists a value twice"]),
    (OK_A + 'matrix = { value = [1, "x"] }\n', ["[stages.a] matrix.value:", "expected integer", "in instance a@value=x"]),
    (OK_A + '[stages.b]\nkind = "kinds.counter"\nforeach = "a"\n', ["[stages.b] foreach:", "must also be listed in inputs"]),
    (OK_A + '[stages.b]\nkind = "kinds.counter"\ninputs = ["a"]\nforeach = 3\n', ["[stages.b] foreach:", "expected a stage name"]),
    (OK_A + 'matrix = { value = [1] }\n[stages.b]\nkind = "kinds.counter"\ninputs = ["a@value=9"]\n',
     ["[stages.b] inputs:", "matches no instance of 'a'", "a@value=1"]),
    (OK_A + '[stages.b]\nkind = "kinds.counter"\ninputs = ["a@value"]\n', ["[stages.b] inputs:", "expected NAME@key=value"]),
    (OK_A + 'matrix = { value = [1] }\n[stages.b]\nkind = "kinds.counter"\ninputs = ["a"]\nforeach = "a"\n'
     'matrix = { value = [2] }\n', ["[stages.b] matrix.value:", "also a matrix key of 'a'"]),
    ('[stages.r]\nkind = "kinds.needs"\ndata = "missing.txt"\n', ["stages.toml:3: [stages.r] data:", "no such file or folder"]),
    ('[stages.r]\nkind = "kinds.needs"\n', ["[stages.r] data:", "required parameter is missing"]),
    ('[stages.r]\nkind = "kinds.needs"\ndata = 3\n', ["[stages.r] data:", "expected path to an existing file or folder"]),
]

KINDS = {
    "kinds/noparams.py": "def run(ctx, p):\n    pass\n",
    "kinds/explodes.py": "class Params:\n    pass\n\ndef run(ctx, p):\n    pass\n\nraise RuntimeError('boom')\n",
    "kinds/needs.py": (
        "from dataclasses import dataclass\n"
        "from pipeline.engine.params import InputPath\n\n"
        "@dataclass\nclass Params:\n    data: InputPath\n    \"\"\"A file.\"\"\"\n\n"
        "def run(ctx, p):\n    pass\n"
    ),
}


def _one_line_error(code: int, out: str, err: str) -> str:
    assert code == 2, (code, out, err)
    assert "Traceback" not in err + out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ")
    return lines[0]


@pytest.mark.parametrize("text, expected", CASES, ids=[f"case{i:02d}" for i in range(len(CASES))])
def test_malformed_stages_file(project, text, expected):
    for rel, src in KINDS.items():
        project.write(rel, src)
    project.stages(text)
    for command in ("run", "status"):
        line = _one_line_error(*project.cli(command))
        assert "stages.toml" in line
        for piece in expected:
            assert piece in line, (piece, line)
    assert not (project.root / "outputs").exists()


def test_there_are_at_least_30_cases():
    assert len(CASES) >= 30


@pytest.mark.parametrize("args, expected", [
    (["run", "nosuch.toml"], "nosuch.toml: no such stages file"),
    (["run", "--only", "zz"], "unknown stage in --only 'zz'"),
    (["run", "--from", "a@value=3"], "matches no instance"),
    (["run", "--rerun", "bogus"], "--rerun 'bogus': expected save"),
    (["show", "nosuch"], "unknown stage 'nosuch'"),
    (["kinds", "nosuch"], "unknown kind 'nosuch'"),
])
def test_bad_command_line(project, args, expected):
    project.stages(OK_A)
    line = _one_line_error(*project.cli(*args))
    assert expected in line


def test_not_utf8(project):
    (project.root / "stages.toml").write_bytes(b"\xff\xfe[pipeline]\n")
    line = _one_line_error(*project.cli("run"))
    assert "stages.toml: cannot read" in line


def test_console_script_reports_one_line_and_status_2(project):
    project.stages(OK_A + "value = 'x'\n")
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": f"{project.root}:{REPO}", "COUNT_LOG": str(project.log)}
    proc = subprocess.run([sys.executable, "-m", "pipeline", "run"], cwd=project.root, env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "error: stages.toml:3: [stages.a] value: expected integer, got string 'x'"
