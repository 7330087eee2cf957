"""Hostile stages files: each is refused with exit 2 and a short message, no traceback, and
nothing outside the outputs folder is created, changed or deleted (the whole folder around the
project is snapshot before and after). No module is imported but the project's own and the
stage kinds."""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

import pytest

from conftest import Project

COUNTER_A = '[stages.a]\nkind = "kinds.counter"\n'

TEXT_KIND = '''
"""Test kind: writes its text parameter into a file; reads a file of its input by name."""
from dataclasses import dataclass


@dataclass
class Params:
    text: str = ""
    """Written into text.txt."""
    read: str = ""
    """A file of the input stage to copy into read.txt (unset: none)."""


def run(ctx, p):
    (ctx.out / "text.txt").write_text(p.text)
    if p.read:
        (ctx.out / "read.txt").write_bytes((ctx.input(ctx.input_names[0]) / p.read).read_bytes())
    for name in ("sensor/gt_depth.npy", "sensor/depth.npy"):
        (ctx.out / name).parent.mkdir(exist_ok=True)
        (ctx.out / name).write_text(name + p.text)
'''

# A module on the path that is not a stage kind: importing it would leave a trace.
EVIL = "import os\nopen(os.environ['EVIL_TRACE'], 'w').write('imported')\n"
EVIL_KIND_IN_EVIL_PACKAGE = "from dataclasses import dataclass\n@dataclass\nclass Params:\n    pass\ndef run(ctx, p):\n    pass\n"


def _deep(n: int) -> str:
    return COUNTER_A + "salt = 1\n[stages.b]\nkind = \"kinds.counter\"\nmatrix = { value = " + "[" * n + "1" + "]" * n + " }\n"


# (stages.toml text, substrings of the message); "{user}" is a folder of the user's beside the project
CASES = [
    # the outputs folder
    ('[pipeline]\noutputs = "../user"\n' + COUNTER_A, ["[pipeline] outputs:", "was not made by the pipeline"]),
    ('[pipeline]\noutputs = "/"\n' + COUNTER_A, ["[pipeline] outputs:", "was not made by the pipeline"]),
    ('[pipeline]\noutputs = "."\n' + COUNTER_A, ["[pipeline] outputs:", "was not made by the pipeline"]),
    ('[pipeline]\noutputs = ".."\n' + COUNTER_A, ["[pipeline] outputs:", "was not made by the pipeline"]),
    ('[pipeline]\noutputs = "kinds"\n' + COUNTER_A, ["[pipeline] outputs:", "was not made by the pipeline"]),
    ('[pipeline]\noutputs = "../user/notes.txt"\n' + COUNTER_A, ["[pipeline] outputs:", "is a file, not a folder"]),
    ('[pipeline]\noutputs = "stages.toml"\n' + COUNTER_A, ["[pipeline] outputs:", "is a file"]),
    ('[pipeline]\noutputs = "dangling"\n' + COUNTER_A, ["[pipeline] outputs:", "broken symbolic link"]),
    ('[pipeline]\noutputs = "out\\u001b[2J"\n' + COUNTER_A, ["[pipeline] outputs:", "unprintable characters"]),
    # names
    ('[pipeline]\nname = "x\\n"\n' + COUNTER_A, ["[pipeline] name:", "unprintable characters"]),
    ('[pipeline]\nname = "x/../../y"\n' + COUNTER_A, ["[pipeline] name:", "not a usable pipeline name"]),
    ('[pipeline]\nname = "' + "n" * 101 + '"\n' + COUNTER_A, ["[pipeline] name:", "not a usable pipeline name"]),
    ('[pipeline]\nname = "tmp"\n' + COUNTER_A, ["[pipeline] name:", "not a usable pipeline name"]),
    ('[stages."a\\n"]\nkind = "kinds.counter"\n', ["stage names are"]),
    ('[stages."../a"]\nkind = "kinds.counter"\n', ["stage names are"]),
    ('[stages.a]\nkind = "kinds.counter\\n"\n', ["[stages.a] kind:", "expected a kind name"]),
    # kinds that are not stage kinds are never imported
    ('[stages.a]\nkind = "evil.payload"\n', ["[stages.a] kind:", "is not a stage kind", "has no `Params` class"]),
    ('[stages.a]\nkind = "evilpkg.plain"\n', ["[stages.a] kind:", "is not a stage kind"]),
    ('[stages.a]\nkind = "json.decoder"\n', ["[stages.a] kind:", "is not a stage kind"]),
    ('[stages.a]\nkind = "os.path"\n', ["[stages.a] kind:", "unknown kind 'os.path'"]),
    ('[stages.a]\nkind = "kinds.counter.x"\n', ["[stages.a] kind:", "unknown kind"]),
    # values
    ('[pipeline]\nseed = -1\n' + COUNTER_A, ["[pipeline] seed:", "from 0 to 2^63 - 1"]),
    (COUNTER_A + "[stages.b]\nkind = \"kinds.real\"\nscale = nan\n", ["[stages.b] scale:", "finite number, got nan"]),
    (COUNTER_A + "[stages.b]\nkind = \"kinds.real\"\nscale = inf\n", ["[stages.b] scale:", "finite number, got inf"]),
    (COUNTER_A + "[stages.b]\nkind = \"kinds.real\"\nscale = -inf\n", ["[stages.b] scale:", "finite number"]),
    (COUNTER_A + "[stages.b]\nkind = \"kinds.real\"\nmatrix = { scale = [1.0, nan] }\n",
     ["[stages.b] matrix.scale:", "finite number"]),
    (COUNTER_A + "[stages.b]\nkind = \"kinds.real\"\ninner = { factors = [1.0, inf] }\n",
     ["[stages.b] inner.factors[1]:", "finite number"]),
    (COUNTER_A + "[stages.b]\nkind = \"kinds.real\"\ncount = 0\n", ["[stages.b] count:", "integer >= 1, got integer 0"]),
    (COUNTER_A + "[stages.b]\nkind = \"kinds.real\"\nstep = 0.01\n", ["[stages.b] step:", "in (0, 0.002]"]),
    (COUNTER_A + "[stages.b]\nkind = \"kinds.real\"\nstep = -1\n", ["[stages.b] step:", "in (0, 0.002]"]),
    ('[stages.train]\nkind = "train"\niterations = 0\n', ["[stages.train] iterations:", "expected integer", "got integer"]),
    ('[stages.train]\nkind = "train"\niterations = -5\n', ["[stages.train] iterations:", "expected integer", "got integer"]),
    ('[stages.train]\nkind = "train"\noccupancy_threshold = nan\n', ["[stages.train] occupancy_threshold:", "finite"]),
    ('[stages.depth]\nkind = "depth"\nstep = 0.01\n', ["[stages.depth] step:", "expected"]),
    ('[stages.depth]\nkind = "depth"\nthreshold = -1\n', ["[stages.depth] threshold:", "expected"]),
    ('[stages.scene]\nkind = "scene"\n[stages.scene.cameras]\nwidth = 0\n', ["[stages.scene.cameras] width:", "expected"]),
    # sizes
    (COUNTER_A + "[stages.b]\nkind = \"kinds.counter\"\nmatrix = { value = [" + ", ".join(map(str, range(1000)))
     + "], salt = [" + ", ".join(map(str, range(1000))) + "] }\n", ["[stages.b] matrix:", "at most 1000"]),
    (COUNTER_A + "[stages.b]\nkind = \"kinds.counter\"\nmatrix = { value = [" + ", ".join(map(str, range(1001)))
     + "] }\n", ["[stages.b] matrix:", "1002 stage instances"]),
    (_deep(5000), ["invalid TOML", "nested too deeply"]),
    (_deep(40), ["nested more than 32 deep"]),
    # input paths
    ('[stages.r]\nkind = "kinds.needs"\ndata = "/dev/zero"\n', ["[stages.r] data:", "not a regular file or folder"]),
    ('[stages.r]\nkind = "kinds.needs"\ndata = "/"\n', ["[stages.r] data:", "holds the outputs folder"]),
    ('[stages.r]\nkind = "kinds.needs"\ndata = "."\n', ["[stages.r] data:", "holds the outputs folder"]),
    ('[stages.r]\nkind = "kinds.needs"\ndata = "pipe"\n', ["[stages.r] data:", "not a regular file or folder"]),
    ('[stages.r]\nkind = "kinds.needs"\ndata = "../user"\n', ["[stages.r] data:", "fifo", "is not a regular file"]),
    ('[stages.r]\nkind = "kinds.needs"\ndata = "nosuch.txt"\n', ["[stages.r] data:", "no such file or folder"]),
    ('[stages.r]\nkind = "kinds.needs"\nmatrix = { data = ["kinds", "/dev/null"] }\n',
     ["[stages.r] matrix.data:", "not a regular file or folder"]),
    # matrix values that would be unsafe to print
    (COUNTER_A + '[stages.b]\nkind = "kinds.text"\nmatrix = { text = ["ok", "\\u001b[31mred"] }\n',
     ["[stages.b] matrix.text:", "unprintable characters"]),
    (COUNTER_A + '[stages.b]\nkind = "kinds.text"\nmatrix = { text = ["line\\nbreak"] }\n',
     ["[stages.b] matrix.text:", "unprintable characters"]),
    (COUNTER_A + '[stages.b]\nkind = "kinds.text"\nmatrix = { text = ["nul\\u0000"] }\n',
     ["[stages.b] matrix.text:", "unprintable characters"]),
]

KINDS = {
    "kinds/text.py": TEXT_KIND,
    "kinds/needs.py": (
        "from dataclasses import dataclass\n"
        "from pipeline.engine.params import InputPath\n\n"
        "@dataclass\nclass Params:\n    data: InputPath\n    \"\"\"A file.\"\"\"\n\n"
        "def run(ctx, p):\n    pass\n"
    ),
    "kinds/real.py": (
        "from dataclasses import dataclass, field\n"
        "from typing import Annotated\n"
        "from pipeline.engine.params import PositiveInt, Range\n\n"
        "@dataclass\nclass Inner:\n    factors: list[float] = field(default_factory=list)\n\n"
        "@dataclass\nclass Params:\n    scale: float = 1.0\n    count: PositiveInt = 1\n"
        "    step: Annotated[float, Range(0, 0.002, lo_open=True)] = 0.001\n"
        "    inner: Inner = field(default_factory=Inner)\n\n"
        "def run(ctx, p):\n    pass\n"
    ),
    "evil.py": EVIL,
    "evil/payload.py": EVIL,
    "evilpkg/__init__.py": EVIL,
    "evilpkg/plain.py": "x = 1\n",
}


def snapshot(root: Path, skip: Path) -> dict[str, str]:
    """Every entry below `root` but `skip` (and the test kinds' count.log): its kind, and a
    file's bytes' digest and a link's target, so that any creation, change or deletion shows."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        dirnames[:] = [d for d in dirnames if here / d != skip and d != "__pycache__"]
        for name in dirnames + [f for f in filenames if f != "count.log"]:
            p = here / name
            rel = p.relative_to(root).as_posix()
            if p.is_symlink():
                out[rel] = "link:" + os.readlink(p)
            elif p.is_file():
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            elif p.is_dir():
                out[rel] = "dir"
            else:
                out[rel] = "special"
    return out


@pytest.fixture
def hostile(tmp_path, monkeypatch) -> Project:
    """A project folder `proj/` (its kinds importable), beside a folder of the user's, `user/`,
    holding files and a fifo; and a trace file that an imported non-kind module would write."""
    root = tmp_path / "proj"
    root.mkdir()
    monkeypatch.syspath_prepend(str(root))
    monkeypatch.setenv("COUNT_LOG", str(tmp_path / "count.log"))
    monkeypatch.setenv("EVIL_TRACE", str(tmp_path / "evil_was_imported"))
    project = Project(root)
    for rel, src in KINDS.items():
        project.write(rel, src)
    (root / "dangling").symlink_to(tmp_path / "nowhere")
    os.mkfifo(root / "pipe")
    user = tmp_path / "user"
    (user / "objects" / "keep").mkdir(parents=True)
    (user / "cache").mkdir()
    (user / "tmp").mkdir()
    (user / "tmp" / "draft.txt").write_text("the user's draft")
    (user / "notes.txt").write_text("the user's notes")
    os.mkfifo(user / "fifo")
    return project


def _short_error(code: int, out: str, err: str) -> str:
    assert code == 2, (code, out, err)
    assert "Traceback" not in out + err
    lines = err.strip().splitlines()
    assert 1 <= len(lines) <= 3, err
    assert lines[0].startswith("error: ")
    return err


@pytest.mark.parametrize("text, expected", CASES, ids=[f"hostile{i:02d}" for i in range(len(CASES))])
def test_hostile_stages_file_is_refused_and_touches_nothing(hostile, text, expected):
    hostile.stages(text)
    top = hostile.root.parent
    before = snapshot(top, skip=hostile.root / "outputs")
    modules = set(sys.modules)
    for command in ("status", "run", "dag", "clean"):
        message = _short_error(*hostile.cli(command))
        for piece in expected:
            assert piece in message, (command, piece, message)
    assert snapshot(top, skip=hostile.root / "outputs") == before
    assert not (hostile.root / "outputs").exists()
    assert not (top / "evil_was_imported").exists()
    foreign = [m for m in set(sys.modules) - modules
               if str(getattr(sys.modules[m], "__file__", "") or "").startswith(str(top))
               and not m.startswith("kinds")]
    assert not foreign, foreign


def test_there_are_at_least_40_hostile_cases():
    assert len(CASES) >= 40


def test_a_lock_that_is_a_folder_is_refused_in_one_line(hostile):
    hostile.stages(COUNTER_A)
    assert hostile.cli("run", "--rerun", "off")[0] == 0
    (hostile.root / "outputs" / ".lock").unlink()
    (hostile.root / "outputs" / ".lock").mkdir()
    code, out, err = hostile.cli("run", "--rerun", "off", "--force", "a")
    message = _short_error(code, out, err)
    assert "cannot take the lock" in message and ".lock" in message


def test_a_folder_of_the_users_named_as_outputs_is_left_whole(hostile):
    """`run` would empty its tmp/ and `clean` its objects/ and cache/: both are refused."""
    user = hostile.root.parent / "user"
    hostile.stages('[pipeline]\noutputs = "../user"\n' + COUNTER_A)
    before = snapshot(user, skip=user / "none")
    for command in ("run", "clean"):
        _short_error(*hostile.cli(command))
    assert snapshot(user, skip=user / "none") == before


def test_an_empty_folder_becomes_an_outputs_folder_with_the_marker(hostile):
    (hostile.root / "fresh").mkdir()
    hostile.stages('[pipeline]\noutputs = "fresh"\n' + COUNTER_A)
    assert hostile.cli("run", "--rerun", "off")[0] == 0
    assert (hostile.root / "fresh" / ".pipeline-outputs").is_file()
    assert hostile.cli("run", "--rerun", "off")[0] == 0  # its own folder, now holding files


def test_clean_removes_only_entries_with_the_engines_names(hostile):
    hostile.stages(COUNTER_A)
    assert hostile.cli("run", "--rerun", "off")[0] == 0
    outputs = hostile.root / "outputs"
    strays = [outputs / "objects" / "my_notes", outputs / "cache" / "readme.txt", outputs / "tmp" / "keep.me",
              outputs / "stages" / "notes.txt"]
    for p in strays:
        p.parent.mkdir(exist_ok=True)
        p.write_text("mine")
    (outputs / "tmp" / "mine").mkdir()
    halves = [outputs / "stages" / ".state" / ".a.json.0123abcd.tmp", outputs / "stages" / ".a.89abcdef.lnk"]
    halves[0].write_text("{")  # what a write killed halfway leaves
    halves[1].symlink_to("../cache/" + "0" * 32)
    hostile.stages(COUNTER_A.replace("[stages.a]", "[stages.b]"))  # a is gone: its entry may go
    assert hostile.cli("clean")[0] == 0
    assert not any(p.exists() or p.is_symlink() for p in halves)
    assert all(p.read_text() == "mine" for p in strays)
    assert (outputs / "tmp" / "mine").is_dir()
    assert not list((outputs / "cache").glob("[0-9a-f]" * 32))
    assert hostile.cli("run", "--rerun", "off")[0] == 0
    assert (outputs / "tmp" / "keep.me").exists()  # clearing tmp/ at start spares it too


def _toml_string(text: str) -> str:
    """`text` as a TOML basic string, every character outside printable ASCII escaped."""
    out = []
    for c in text:
        if c in '"\\':
            out.append("\\" + c)
        elif " " <= c <= "~":
            out.append(c)
        else:
            out.append(f"\\U{ord(c):08X}")
    return '"' + "".join(out) + '"'


def _random_labels(rng, n: int) -> list[str]:
    """Labels from every corner of unicode: path pieces, dots, slashes, escapes, long ones."""
    import random

    pieces = ["/", "..", ".", "\\", "%", "%2F", "~", "@", "=", ",", " ", "*", "?", "'", '"', "$HOME", "é", "ß",
              "\u00a0", "\u202e", "\u200b", "\U0001F600", "\u4e2d", "NUL", "con", ".git", "-", "_"]
    labels = ["/", "..", ".", "../..", "../../x", "a/../../b", "/etc/passwd", "~", "x" * 300, "é" * 120, ".hidden"]
    r = random.Random(rng)
    while len(labels) < n:
        size = r.randint(1, 12)
        parts = [r.choice(pieces) if r.random() < 0.6 else chr(r.randint(0x20, 0x2FFFF)) for _ in range(size)]
        labels.append("".join(parts))
    return list(dict.fromkeys(labels))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_any_matrix_label_runs_inside_outputs_or_is_refused_at_load(hostile, seed):
    """Random labels (any unicode, slashes, dots, control characters): the file either runs
    with every artifact, pointer and state inside outputs/, or is refused at load."""
    from pipeline.engine.graph import unprintable

    labels = _random_labels(seed, 60)
    runnable = [t for t in labels if not unprintable(t)]
    refused = [t for t in labels if unprintable(t)]
    top = hostile.root.parent
    for label in refused[:5]:
        hostile.stages(COUNTER_A + f'[stages.b]\nkind = "kinds.text"\nmatrix = {{ text = [{_toml_string(label)}] }}\n')
        before = snapshot(top, skip=hostile.root / "outputs")
        assert "unprintable characters" in _short_error(*hostile.cli("run", "--rerun", "off"))
        assert snapshot(top, skip=hostile.root / "outputs") == before
    hostile.stages(COUNTER_A + '[stages.b]\nkind = "kinds.text"\ninputs = ["a"]\nmatrix = { text = ['
                   + ", ".join(_toml_string(t) for t in runnable) + "] }\n")
    before = snapshot(top, skip=hostile.root / "outputs")
    code, out, err = hostile.cli("run", "--rerun", "save")
    assert code == 0, err
    assert snapshot(top, skip=hostile.root / "outputs") == before

    outputs = hostile.root / "outputs"
    from pipeline.engine import graph as G
    from pipeline.engine.cache import Store

    graph = G.load(hostile.root / "stages.toml")
    store = Store(graph.outputs)
    folder = outputs / "stages"
    pointers = [p for p in folder.iterdir() if p.is_symlink()]
    assert len(pointers) == len(runnable) + 1  # every instance its own pointer, all in one folder
    for name in graph.bases["b"]:
        link = store.pointer_path("stages", name)
        assert link.parent == folder and link.is_symlink()
        assert (link.resolve() / "text.txt").read_text() == graph.stages[name].params.text
        assert store.state("stages", name)["status"] == "ok"
    for p in outputs.rglob("*"):  # nothing outside, and every link points inside
        if p.is_symlink():
            assert outputs.resolve() in p.resolve().parents, p
    assert hostile.cli("clean")[0] == 0
    code, out, err = hostile.cli("status")
    assert code == 0 and f"{len(runnable) + 1} fresh" in out, out
    assert snapshot(top, skip=hostile.root / "outputs") == before


def test_clean_keeps_what_another_stages_files_pointers_name(hostile):
    """Two unnamed stages files in one outputs folder: the second is refused the first's
    pipeline folder (one line) and runs once named; neither file's `clean` deletes the other's
    artifacts, and a renamed or removed stages file hands its folder on."""
    top = hostile.root
    (top / "one").mkdir()
    (top / "two").mkdir()
    one = top / "one" / "stages.toml"
    two = top / "two" / "stages.toml"
    one.write_text('[pipeline]\noutputs = "../outputs"\n' + COUNTER_A + "value = 3\n")
    two.write_text('[pipeline]\noutputs = "../outputs"\n' + COUNTER_A + "value = 5\n"
                   '[stages.extra]\nkind = "kinds.counter"\n')
    assert hostile.cli("run", "--rerun", "off", "one/stages.toml")[0] == 0
    message = _short_error(*hostile.cli("run", "--rerun", "off", "two/stages.toml"))
    assert "holds the results of another stages file" in message and "[pipeline] name" in message
    _short_error(*hostile.cli("clean", "two/stages.toml"))
    _short_error(*hostile.cli("status", "two/stages.toml"))

    two.write_text(two.read_text().replace("[pipeline]\n", '[pipeline]\nname = "two"\n'))
    assert hostile.cli("run", "--rerun", "off", "two/stages.toml")[0] == 0
    for file in (one, two, one, two):
        assert hostile.cli("clean", str(file.relative_to(top)))[0] == 0
    assert hostile.value("a", "stages") == 6 and hostile.value("a", "two") == 10
    assert hostile.value("extra", "two") == 2
    for file in (one, two):
        code, out, _ = hostile.cli("status", str(file.relative_to(top)))
        assert code == 0 and "stale" not in out, out

    one.write_text(one.read_text().replace("value = 3", "value = 4"))  # a's old entry is no one's now
    assert hostile.cli("run", "--rerun", "off", "one/stages.toml")[0] == 0
    code, out, _ = hostile.cli("clean", "one/stages.toml")
    assert "removed 1 cache entry" in out, out
    assert hostile.value("a", "stages") == 8 and hostile.value("a", "two") == 10

    one.unlink()  # the owner is gone: its folder may be taken over
    three = top / "three" / "stages.toml"
    three.parent.mkdir()
    three.write_text('[pipeline]\noutputs = "../outputs"\n' + COUNTER_A)
    assert hostile.cli("run", "--rerun", "off", "three/stages.toml")[0] == 0


def test_clean_keeps_both_instances_of_a_swept_path_parameter(hostile):
    """`matrix = { read = ["sensor/gt_depth.npy", "sensor/depth.npy"] }`: values with '/' get
    pointers of their own in the pipeline folder, which `clean` sees and keeps."""
    hostile.stages('[stages.src]\nkind = "kinds.text"\ntext = "x"\n'
                   '[stages.grasp]\nkind = "kinds.text"\ninputs = ["src"]\n'
                   'matrix = { read = ["sensor/gt_depth.npy", "sensor/depth.npy"] }\n')
    assert hostile.cli("run", "--rerun", "off")[0] == 0
    assert hostile.cli("clean")[0] == 0
    outputs = hostile.root / "outputs"
    assert not (outputs / "stages" / "grasp@read=sensor").exists()
    for read in ("sensor/gt_depth.npy", "sensor/depth.npy"):
        code, out, _ = hostile.cli("show", f"grasp@read={read}")
        assert code == 0 and "never built" not in out, out
        from pipeline.engine.cache import Store

        link = Store(outputs).pointer_path("stages", f"grasp@read={read}")
        assert (link / "read.txt").read_text() == read + "x"
    code, out, _ = hostile.cli("status")
    assert "3 fresh" in out, out


def test_hashing_a_large_input_reports_its_progress(tmp_path, monkeypatch):
    """A digest that takes more than two seconds says how far it has got, every few seconds;
    a quick one says nothing."""
    from pipeline.engine import hashing

    clock = iter(range(0, 10_000, 1))  # each reading of the clock one second later
    monkeypatch.setattr(hashing.time, "monotonic", lambda: float(next(clock)))
    monkeypatch.setattr(hashing, "CHUNK", 1 << 10)
    said: list[str] = []
    big = tmp_path / "big.bin"
    big.write_bytes(b"x" * (16 << 10))
    progress = hashing.HashProgress(str(big), lambda: big.stat().st_size, say=said.append)
    hashing.file_digest(big, progress)
    assert said and all(f"hashing {big}" in line and "GiB" in line for line in said)
    assert len(said) <= 16 // 3 + 1

    monkeypatch.setattr(hashing.time, "monotonic", lambda: 0.0)
    quiet: list[str] = []
    hashing.file_digest(big, hashing.HashProgress(str(big), lambda: 1, say=quiet.append))
    assert not quiet


@pytest.mark.parametrize("case", ["nan_pose", "sheared_pose", "missing_image", "no_box", "negative_depth",
                                  "depth_of_another_size"])
def test_hostile_data_fails_its_stage_in_one_line_and_touches_nothing(hostile, case):
    """Data a stage is given (from a user's own kind, which checks nothing): the stage refuses
    it in one line naming the file, exit 2, nothing cached for it, nothing outside outputs."""
    import numpy as np
    from test_stage_inputs import DEPTHS_KIND, FILES_KIND, TINY_TRAIN, _dataset, _failure

    from pipeline.formats.transforms import read_transforms, write_transforms

    hostile.write("kinds/files.py", FILES_KIND)
    hostile.write("kinds/depths.py", DEPTHS_KIND)
    data = hostile.root.parent / "user" / "capture"
    _dataset(data, box=None if case == "no_box" else [[-0.2, -0.2, -0.01], [0.2, 0.2, 0.2]])
    if case in ("nan_pose", "sheared_pose"):
        cams, files, doc = read_transforms(data / "transforms_train.json")
        c2w = cams[1].c2w.copy()
        c2w[0, 0] = np.nan if case == "nan_pose" else c2w[0, 0] + 0.3
        cams[1] = cams[1].with_pose(c2w)
        write_transforms(data / "transforms_train.json", cams, [f"images/{k:04d}.png" for k in range(len(cams))],
                         {"aabb": doc["aabb"]})
    if case == "missing_image":
        (data / "images" / "0003.png").unlink()
    if case.endswith("depth"):
        stage, words = "grasp", "3072 of 3072 pixels are negative"
        depth = "negative.npy"
    elif case == "depth_of_another_size":
        stage, words, depth = "grasp", "its camera camera.json (from stage depths) is 64 x 48", "small.npy"
    else:
        stage = "train"
        words = {"nan_pose": "frame 1 (images/0001.png): transform_matrix holds NaN",
                 "sheared_pose": "frame 1 (images/0001.png): transform_matrix rotation is not orthonormal",
                 "missing_image": "frame 3 (images/0003.png): image not found",
                 "no_box": "no usable 'aabb'"}[case]
    if stage == "grasp":
        hostile.stages('[stages.depths]\nkind = "kinds.depths"\n[stages.grasp]\nkind = "grasp"\ninputs = ["depths"]\n'
                       f'depth = "{depth}"\ncamera = "camera.json"\npolicy = "rank"\ncandidates = 10\n')
    else:
        hostile.stages(f'[pipeline]\ndevice = "cpu"\n[stages.data]\nkind = "kinds.files"\nsource = "{data}"\n'
                       '[stages.train]\nkind = "train"\ninputs = ["data"]\n' + TINY_TRAIN)
    top = hostile.root.parent
    before = snapshot(top, skip=hostile.root / "outputs")
    code, out, err = hostile.cli("run", "--rerun", "off")
    assert code == 2, err
    line = _failure(err, stage)
    assert words in line, line
    assert "objects/" not in line
    assert snapshot(top, skip=hostile.root / "outputs") == before
    assert not (hostile.root / "outputs" / "stages" / stage).exists()
