"""Parameter checking against a kind's Params dataclass."""

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from pipeline.engine import params as P


@dataclass
class Inner:
    fx: float = 552.5
    """Focal length."""


@dataclass
class Params:
    n: int = 3
    """Steps."""
    rate: float = 0.01
    """Learning rate."""
    method: Literal["vanilla", "threshold"] = "threshold"
    """Depth method."""
    sizes: list[int] = field(default_factory=lambda: [64, 48])
    """Sizes."""
    pair: tuple[int, str] = (1, "a")
    """A pair."""
    camera: Inner = field(default_factory=Inner)
    """A nested table."""
    data: P.InputPath | None = None
    """A file."""
    out: Path = Path("x")
    """A plain path."""


def test_defaults_and_coercion(tmp_path):
    p = P.build(Params, {"rate": 1, "camera": {"fx": 600}, "data": "d.txt", "pair": [2, "b"]}, tmp_path)
    assert p.rate == 1.0 and isinstance(p.rate, float)
    assert p.camera.fx == 600.0 and p.pair == (2, "b")
    assert p.data == tmp_path / "d.txt" and P.input_paths(p) == {"data": tmp_path / "d.txt"}
    assert P.to_json(p, tmp_path)["data"] == "d.txt"


@pytest.mark.parametrize("table, key, message", [
    ({"n": "3"}, "n", "expected integer, got string '3'"),
    ({"n": 2.0}, "n", "expected integer, got number 2.0"),
    ({"rate": True}, "rate", "expected number, got boolean True"),
    ({"method": "median"}, "method", "expected one of 'vanilla', 'threshold'"),
    ({"sizes": [1, "2"]}, "sizes[1]", "expected integer"),
    ({"sizes": 5}, "sizes", "expected array"),
    ({"pair": [1]}, "pair", "expected an array of 2 values, got 1"),
    ({"camera": {"fy": 1}}, "camera.fy", "unknown parameter"),
    ({"camera": 5}, "camera", "expected table"),
    ({"data": 5}, "data", "expected path to an existing file or folder"),
    ({"mehtod": "x"}, "mehtod", "did you mean 'method'?"),
])
def test_type_errors_name_the_key(tmp_path, table, key, message):
    with pytest.raises(P.ParamError) as e:
        P.build(Params, table, tmp_path)
    assert e.value.key == key and message in e.value.message


def test_field_docs_are_read_from_the_source():
    docs = P.field_docs(Params)
    assert docs["n"] == "Steps." and docs["camera"] == "A nested table." and len(docs) == 8
