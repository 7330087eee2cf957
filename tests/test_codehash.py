"""The code part of the cache key: normalized ASTs of a kind and its first-party imports."""

from pipeline.engine import codehash
from pipeline.engine.hashing import DigestCache


def _digest(tmp_path, src):
    f = tmp_path / "m.py"
    f.write_text(src)
    return codehash.normalized_digest(f)


def test_comments_docstrings_and_formatting_do_not_count(tmp_path):
    base = _digest(tmp_path, 'def f(x):\n    return x + 1\n')
    assert _digest(tmp_path, '"""Module."""\n# c\ndef f( x ):\n    """Doc."""\n    return (x + 1)  # why\n') == base
    assert _digest(tmp_path, 'def f(x):\n    return x + 2\n') != base
    assert _digest(tmp_path, 'def f(y):\n    return y + 1\n') != base


def test_closure_follows_first_party_imports_only(project):
    project.write("kinds/deep.py", "import numpy\nimport os\n\ndef g():\n    from kinds import deeper\n")
    project.write("kinds/deeper.py", "X = 1\n")
    project.write("kinds/top.py", "from . import deep\nfrom kinds.helper import scale\nimport kinds.missing_is_fine\n")
    project.cli("kinds")  # resets import caches the way the CLI helper does
    digests = codehash.code_digests("kinds.top", DigestCache(None))
    assert set(digests) == {"kinds/__init__.py", "kinds/top.py", "kinds/deep.py", "kinds/deeper.py", "kinds/helper.py"}


def test_engine_modules_are_not_part_of_stage_code():
    """Every module of the pipeline.engine package is engine code, whatever is added to it; a
    stage kind's own code and the libraries it imports are not."""
    engine = codehash.PROJECT_ROOT / "pipeline" / "engine"
    modules = {f"pipeline.engine.{f.stem}" for f in engine.glob("*.py") if f.stem != "__init__"}
    assert {"pipeline.engine.artifacts", "pipeline.engine.executors", "pipeline.engine.viz"} <= modules
    assert modules | {"pipeline.engine"} <= codehash.ENGINE_MODULES
    assert not {"pipeline.stages.train", "pipeline.nerf.trainer", "pipeline.cameras"} & codehash.ENGINE_MODULES
    digests = codehash.code_digests("pipeline.stages.depth", DigestCache(None))
    assert "pipeline/stages/depth.py" in digests and not any(d.startswith("pipeline/engine/") for d in digests)
