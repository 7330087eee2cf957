"""Selective reruns, code and parameter invalidation, early cutoff, selections and matrices,
with test-only kinds that count their invocations."""

import json
import os

CHAIN = """
[pipeline]
name = "t"

[stages.a]
kind = "kinds.counter"
value = 1

[stages.b]
kind = "kinds.counter"
inputs = ["a"]
value = 10

[stages.c]
kind = "kinds.counter"
inputs = ["b"]
value = 100

[stages.side]
kind = "kinds.counter"
value = 5
"""


def test_first_run_runs_everything_in_order_and_second_run_nothing(project):
    project.stages(CHAIN)
    assert project.run() == ["a", "b", "c", "side"]
    assert project.value("c") == 2 * 100 + 2 * 10 + 2 * 1
    assert project.run() == []


def test_parameter_edit_reruns_only_that_stage_and_what_follows(project):
    project.stages(CHAIN)
    project.run()
    project.edit("stages.toml", "value = 10", "value = 20")
    code, out, _ = project.cli("status")
    assert "parameter value: 10 -> 20" in out
    assert project.run() == ["b", "c"]
    assert project.value("c") == 200 + 40 + 2


def test_code_edit_in_kind_reruns_and_comment_or_docstring_edit_does_not(project):
    project.stages(CHAIN)
    project.run()
    project.edit("kinds/counter.py", "def run(ctx, p):", "def run(ctx, p):\n    # a new comment")
    project.edit("kinds/counter.py", '"""A number."""', '"""A number, reworded."""')
    project.edit("kinds/counter.py", "total = scale(p.value)", "total  =  scale( p.value )")
    assert project.run() == []
    project.edit("kinds/counter.py", "total  =  scale( p.value )", "total = scale(p.value) + 1")
    code, out, _ = project.cli("status")
    assert "code changed: kinds/counter.py" in out
    assert project.run() == ["a", "b", "c", "side"]


def test_code_edit_in_imported_helper_reruns(project):
    project.stages(CHAIN)
    project.run()
    project.edit("kinds/helper.py", "return x * 2", "# a comment\n    return x * 2")
    assert project.run() == []
    project.edit("kinds/helper.py", "return x * 2", "return x * 3")
    code, out, _ = project.cli("status")
    assert "code changed: kinds/helper.py" in out
    assert project.run() == ["a", "b", "c", "side"]
    assert project.value("side") == 15


def test_early_cutoff_keeps_downstream_fresh_when_output_bytes_are_unchanged(project):
    project.stages(CHAIN)
    project.run()
    project.edit("stages.toml", "value = 1\n", "value = 1\nsalt = 7\n")  # a's key changes, not its output
    assert project.run() == ["a"]
    code, out, _ = project.cli("status")
    assert out.count("fresh") >= 4


def test_upstream_change_is_named_in_status(project):
    project.stages(CHAIN)
    project.run()
    project.edit("stages.toml", "value = 1\n", "value = 2\n")
    project.run("--only", "a")
    code, out, _ = project.cli("status")
    line = next(l for l in out.splitlines() if " b " in l)
    assert "stale" in line and "upstream a produced new output" in line


def test_only_from_until_force_select_exactly(project):
    project.stages(CHAIN)
    project.run()
    assert project.run("--force", "b") == ["b", "c"]
    assert project.run("--force", "a", "--only", "a") == ["a"]
    assert project.run("--force", "a", "--from", "b") == ["b", "c"]
    assert project.run("--force", "a", "--until", "b") == ["a", "b"]
    assert project.run("--force", "a", "--from", "b", "--until", "b") == ["b"]
    project.edit("stages.toml", "value = 1\n", "value = 3\n")
    assert project.run("--until", "a") == ["a"]
    assert project.run("--only", "c") == []  # c's input b is stale but not selected: c is judged on b's artifact
    assert project.run() == ["b", "c"]


def test_only_with_never_built_input_is_skipped_with_reason(project):
    project.stages(CHAIN)
    project.log.write_text("")
    code, out, err = project.cli("run", "--rerun", "off", "--only", "b")
    assert code == 1 and "skip b" in err and "never been built" in err
    assert project.log.read_text() == ""


def test_dry_run_runs_nothing_and_gives_reasons(project):
    project.stages(CHAIN)
    project.log.write_text("")
    code, out, _ = project.cli("run", "--dry-run")
    assert code == 0 and project.log.read_text() == ""
    assert "4 of 4 stage(s) would run" in out and "never run" in out


MATRIX = """
[pipeline]
name = "t"

[stages.a]
kind = "kinds.counter"

[stages.sweep]
kind = "kinds.counter"
inputs = ["a"]
matrix = { value = [1, 5, 15] }

[stages.per]
kind = "kinds.counter"
inputs = ["sweep"]
foreach = "sweep"
value = 0

[stages.grid]
kind = "kinds.counter"
matrix = { value = [2, 3], salt = [0, 1] }

[stages.all]
kind = "kinds.counter"
inputs = ["sweep", "grid@salt=1"]
value = 0
"""


def test_matrix_expands_and_each_instance_is_cached_on_its_own(project):
    project.stages(MATRIX)
    ran = project.run()
    assert ran == ["a", "sweep@value=1", "sweep@value=5", "sweep@value=15",
                   "per@value=1", "per@value=5", "per@value=15",
                   "grid@value=2,salt=0", "grid@value=2,salt=1", "grid@value=3,salt=0", "grid@value=3,salt=1",
                   "all"]
    assert project.value("per@value=5") == 10 + 2
    assert project.value("all") == (2 + 2) + (10 + 2) + (30 + 2) + 4 + 6
    project.edit("stages.toml", "[1, 5, 15]", "[1, 5, 150]")
    assert project.run() == ["sweep@value=150", "per@value=150", "all"]
    project.edit("stages.toml", "[1, 5, 150]", "[1, 5, 15]")
    assert project.run() == []  # restored from the cache, nothing recomputed
    assert project.run("--force", "sweep@value=5") == ["sweep@value=5", "per@value=5", "all"]
    assert project.run("--force", "grid@value=3") == ["grid@value=3,salt=0", "grid@value=3,salt=1", "all"]
    assert project.run("--force", "sweep", "--only", "sweep") == ["sweep@value=1", "sweep@value=5", "sweep@value=15"]


def test_inputs_of_an_instance_agree_with_its_matrix_values(project):
    """A sweep over objects: each object's trials get that object's grasps only, whichever of
    their inputs carries the sweep (foreach on one, the base name on another)."""
    project.stages("""
[pipeline]
name = "t"

[stages.scene]
kind = "kinds.counter"
matrix = { value = [1, 2] }

[stages.grasp]
kind = "kinds.counter"
inputs = ["scene"]
foreach = "scene"
value = 0

[stages.trials]
kind = "kinds.counter"
inputs = ["scene", "grasp"]
foreach = "scene"
value = 0

[stages.report]
kind = "kinds.counter"
inputs = ["trials"]
value = 0
""")
    project.run()
    assert project.value("trials@value=2") == 4 + 4  # scene@value=2 and grasp@value=2, not grasp@value=1
    assert project.value("report") == (2 + 2) + (4 + 4)  # no labels of its own: every instance
    code, out, _ = project.cli("dag")
    assert "<- scene@value=1, grasp@value=1\n" in out and "grasp@value=2, grasp@value=1" not in out


def test_foreach_over_the_instances_the_inputs_name(project):
    """foreach over some instances of a sweep: one instance per instance named in inputs, each
    with its own and with the agreeing instance of another input given whole."""
    project.stages("""
[pipeline]
name = "t"

[stages.scene]
kind = "kinds.counter"
matrix = { value = [1, 2, 3] }

[stages.nerf]
kind = "kinds.counter"
inputs = ["scene"]
foreach = "scene"
value = 0

[stages.some]
kind = "kinds.counter"
inputs = ["scene", "nerf@value=1", "nerf@value=3"]
foreach = "nerf"
value = 0
""")
    project.run()
    code, out, _ = project.cli("dag")
    assert "some@value=1 " in out and "some@value=3 " in out and "some@value=2" not in out
    assert "<- scene@value=3, nerf@value=3\n" in out
    assert project.value("some@value=3") == 6 + 6
    project.edit("stages.toml", '"nerf@value=3"]', '"nerf@value=4"]')
    code, _, err = project.cli("status")
    assert code == 2 and "'nerf@value=4' matches no instance of 'nerf'" in err and len(err.strip().splitlines()) == 1


def test_matrix_in_dag_and_show(project):
    project.stages(MATRIX)
    project.run()
    code, out, _ = project.cli("dag")
    assert code == 0 and "per@value=15" in out and "<- sweep@value=1, sweep@value=5, sweep@value=15, grid@value=2,salt=1" in out
    code, out, _ = project.cli("dag", "--mermaid")
    assert out.startswith("flowchart TD") and "sweep_value_5 --> per_value_5" in out
    code, out, _ = project.cli("show", "sweep")
    assert code == 0 and out.count("artifact:") == 3 and '"total": 12' in out


def test_failed_stage_is_marked_and_other_branches_stay_cached(project):
    project.stages(CHAIN + """
[stages.bad]
kind = "kinds.broken"
inputs = ["a"]

[stages.after_bad]
kind = "kinds.counter"
inputs = ["bad"]
""")
    project.write("kinds/broken.py", '''
        from dataclasses import dataclass

        @dataclass
        class Params:
            pass

        def run(ctx, p):
            (ctx.out / "partial.txt").write_text("half")
            raise ValueError("the glass is too clear")
    ''')
    project.log.write_text("")
    code, out, err = project.cli("run", "--rerun", "off")
    assert code == 1
    assert "ValueError: the glass is too clear" in err
    assert project.log.read_text().split() == ["a", "b", "c", "side"]
    code, out, _ = project.cli("status")
    bad = next(l for l in out.splitlines() if " bad " in l)
    assert "FAILED" in bad and "the glass is too clear" in bad
    assert "after_bad" in out
    assert not (project.root / "outputs" / "t" / "bad").exists()
    assert not any((project.root / "outputs" / "tmp").iterdir())
    project.write("kinds/broken.py", '''
        from dataclasses import dataclass

        @dataclass
        class Params:
            pass

        def run(ctx, p):
            (ctx.out / "value.txt").write_text("0")
    ''')
    assert project.run() == ["after_bad"]
    assert project.value("bad") == 0


def test_modified_artifact_makes_stage_stale(project):
    project.stages(CHAIN)
    project.run()
    target = project.root / "outputs" / "t" / "a" / "value.txt"
    os.utime(target, ns=(1, 1))  # touched (e.g. copied without -p): same bytes, still fresh
    assert project.run() == []
    target.write_text("999")
    code, out, _ = project.cli("status")
    assert "artifact file value.txt was modified" in out
    assert project.run() == ["a"]
    assert project.value("a") == 2


def test_clean_drops_unreferenced_entries_only(project):
    project.stages(CHAIN)
    project.run()
    project.edit("stages.toml", "value = 5", "value = 6")
    project.run()
    objects = project.root / "outputs" / "objects"
    assert len(list(objects.iterdir())) == 5
    code, out, _ = project.cli("clean", "--dry-run")
    assert "would remove 1 cache entry" in out and len(list(objects.iterdir())) == 5
    code, out, _ = project.cli("clean")
    assert code == 0 and "removed 1 cache entry" in out
    assert len(list(objects.iterdir())) == 4
    assert project.run() == []
    project.edit("stages.toml", "value = 6", "value = 5")
    assert project.run() == ["side"]  # its old entry was cleaned


def test_input_file_dependency_is_hashed(project):
    project.write("kinds/reader.py", '''
        import os
        from dataclasses import dataclass
        from pipeline.engine.params import InputPath

        @dataclass
        class Params:
            data: InputPath
            """A file to read."""

        def run(ctx, p):
            with open(os.environ["COUNT_LOG"], "a") as f:
                f.write(ctx.name + "\\n")
            (ctx.out / "value.txt").write_text(p.data.read_text())
    ''')
    project.write("data/n.txt", "41")
    project.stages('[pipeline]\nname = "t"\n[stages.r]\nkind = "kinds.reader"\ndata = "data/n.txt"\n')
    assert project.run() == ["r"] and project.value("r") == 41
    assert project.run() == []
    os.utime(project.root / "data" / "n.txt")  # touched, same bytes: rehashed, same digest
    assert project.run() == []
    (project.root / "data" / "n.txt").write_text("42")
    code, out, _ = project.cli("status")
    assert "input file of parameter data changed" in out
    assert project.run() == ["r"] and project.value("r") == 42


def test_manifest_records_the_key_components(project):
    project.stages(CHAIN)
    project.run()
    man = json.loads((project.root / "outputs" / "t" / "b" / ".pipeline.json").read_text())
    comps = man["components"]
    assert comps["params"] == {"value": 10, "salt": 0}
    assert set(comps["code"]) == {"kinds/counter.py", "kinds/helper.py", "kinds/__init__.py"}
    assert set(comps["versions"]) == {"numpy", "taichi", "warp-lang", "pybullet", "rerun-sdk"}
    assert list(comps["inputs"]) == ["a"] and man["files"]["value.txt"][0] == 2


def test_matrix_sweeps_a_nested_parameter(project):
    """TOML's dotted keys nest: `matrix = { cameras.grid_n = [2, 3] }` sweeps the scene's
    [cameras] grid_n, keeping the table's other camera settings."""
    from pipeline.engine import graph

    project.stages("""
[pipeline]
name = "t"

[stages.scene]
kind = "scene"
matrix = { cameras.grid_n = [2, 3] }
[stages.scene.cameras]
rig = "grid"
width = 64
""")
    g = graph.load(project.root / "stages.toml")
    instances = g.stages
    assert set(instances) == {"scene@cameras.grid_n=2", "scene@cameras.grid_n=3"}
    cams = instances["scene@cameras.grid_n=3"].params.cameras
    assert (cams.grid_n, cams.rig, cams.width) == (3, "grid", 64)
    project.stages(project.root.joinpath("stages.toml").read_text().replace("width = 64", "width = 64\ngrid_n = 4"))
    code, _, err = project.cli("dag")
    assert code == 2 and "matrix.cameras.grid_n" in err and "set it in one place" in err
    project.stages(project.root.joinpath("stages.toml").read_text().replace("grid_n = 4\n", "")
                   .replace("cameras.grid_n = [2, 3]", "cameras.grid_m = [2, 3]"))
    code, _, err = project.cli("dag")
    assert code == 2 and "grid_m" in err


def test_matrix_sweeps_arrays_and_tables_by_name(project, tmp_path):
    """A parameter that is an array of tables (the scene's objects) or a table is swept by named
    values: each name labels its instances, and a downstream stage selects by it."""
    from pipeline.engine import graph

    mesh = tmp_path / "part.obj"
    mesh.write_text("v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nv 0 0 0.05\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    stages = f"""
[pipeline]
name = "t"

[stages.scene]
kind = "scene"
[stages.scene.matrix.objects]
flask = [{{ shape = "flask" }}]
part = [{{ shape = "file", file = "{mesh}", scale = 2.0 }}]
pair = [{{ shape = "flask" }}, {{ shape = "bottle" }}]

[stages.train]
kind = "train"
inputs = ["scene@objects=pair"]
"""
    project.stages(stages)
    g = graph.load(project.root / "stages.toml")
    assert g.bases["scene"] == ["scene@objects=flask", "scene@objects=part", "scene@objects=pair"]
    part = g.stages["scene@objects=part"].params.objects
    assert [(o.shape, o.file, o.scale) for o in part] == [("file", mesh, 2.0)]
    assert [o.shape for o in g.stages["scene@objects=pair"].params.objects] == ["flask", "bottle"]
    assert g.stages["scene@objects=pair"].labels == {"objects": "pair"}
    assert g.stages["train"].upstream == ["scene@objects=pair"]

    # A named value's own mistake is named with its matrix key and instance.
    project.stages(stages.replace(f'file = "{mesh}", ', ""))
    code, _, err = project.cli("dag")
    assert code == 2 and "[stages.scene] matrix.objects[0].file:" in err and "(in instance scene@objects=part)" in err
    # An array of tables cannot name its instances: the message says how to name them.
    project.stages('[pipeline]\nname = "t"\n[stages.scene]\nkind = "scene"\n'
                   'matrix = { objects = [[{ shape = "flask" }], [{ shape = "bottle" }]] }\n')
    code, _, err = project.cli("dag")
    assert code == 2 and "give arrays and tables by name instead: matrix.objects = { NAME = VALUE, ... }" in err


def test_a_stages_file_includes_another_files_tables(project):
    """`include` takes stage tables from another stages file (all, or those named), with their
    relative paths taken from that file's folder and mistakes named in it; its [pipeline] is not
    taken, and a table defined twice is refused."""
    from pipeline.engine import graph

    project.write("base/stages.toml", '[pipeline]\nname = "base"\nseed = 7\n'
                  '[stages.a]\nkind = "kinds.counter"\nvalue = 3\n'
                  '[stages.b]\nkind = "kinds.counter"\ninputs = ["a"]\n'
                  '[stages.c]\nkind = "kinds.counter"\nvalue = 9\n')
    project.stages('include = [{ file = "base/stages.toml", stages = ["a", "b"] }]\n'
                   '[pipeline]\nname = "t"\n[stages.d]\nkind = "kinds.counter"\ninputs = ["b"]\n')
    g = graph.load(project.root / "stages.toml")
    assert list(g.stages) == ["a", "b", "d"] and g.name == "t" and g.seed == 0
    assert g.stages["a"].params.value == 3
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    assert (project.root / "outputs" / "t" / "d" / "value.txt").read_text() == str(3 * 2 + 1 * 2 + 1 * 2)

    project.stages('include = ["base/stages.toml"]\n[pipeline]\nname = "t"\n[stages.a]\nkind = "kinds.counter"\n')
    code, _, err = project.cli("status")
    assert code == 2 and "[stages.a]: is also defined in" in err and "base/stages.toml" in err, err
    project.stages('include = [{ file = "base/stages.toml", stages = ["z"] }]\n[pipeline]\nname = "t"\n')
    code, _, err = project.cli("status")
    assert code == 2 and "include: base/stages.toml has no stage 'z'" in err, err
    project.write("base/stages.toml", '[stages.a]\nkind = "kinds.counter"\nvalue = -x\n')
    project.stages('include = "base/stages.toml"\n[pipeline]\nname = "t"\n')
    code, _, err = project.cli("status")
    assert code == 2 and "base/stages.toml:3:" in err and "invalid TOML" in err, err
    project.write("base/stages.toml", '[stages.a]\nkind = "kinds.counter"\nvalu = 3\n')
    code, _, err = project.cli("status")
    assert code == 2 and "base/stages.toml:3: [stages.a] valu: unknown parameter" in err, err
    project.write("base/stages.toml", 'include = "../stages.toml"\n')
    code, _, err = project.cli("status")
    assert code == 2 and "includes this file again (a cycle)" in err, err
