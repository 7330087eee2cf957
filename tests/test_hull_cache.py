"""Convex decompositions kept by the mesh's content (pipeline/sim/hulls.py): a mesh decomposed
once is read back, byte for byte, the next time; other settings or another mesh decompose
afresh; DEXNERF_CACHE_DIR=off keeps nothing."""

import pytest
import trimesh

pytest.importorskip("coacd")

from pipeline.sim import hulls  # noqa: E402


@pytest.fixture
def counted(monkeypatch, tmp_path):
    monkeypatch.setenv("DEXNERF_CACHE_DIR", str(tmp_path / "cache"))
    calls = []
    real = hulls.convex_hulls

    def counting(mesh, threshold=hulls.THRESHOLD, seed=0):
        calls.append(threshold)
        return real(mesh, threshold, seed)
    monkeypatch.setattr(hulls, "convex_hulls", counting)
    return calls


def test_a_mesh_decomposed_once_is_read_back(counted, tmp_path):
    mesh = trimesh.creation.box((0.06, 0.04, 0.08))
    first = hulls.write_convex_hulls(tmp_path / "a" / "cup.obj", mesh)
    second = hulls.write_convex_hulls(tmp_path / "b" / "cup.obj", mesh)
    assert len(counted) == 1
    assert first.read_bytes() == second.read_bytes() and b"o hull0" in second.read_bytes()
    hulls.write_convex_hulls(tmp_path / "c.obj", mesh, threshold=0.1)  # other settings
    moved = mesh.copy()
    moved.apply_translation((0.01, 0, 0))
    hulls.write_convex_hulls(tmp_path / "d.obj", moved)  # another mesh
    assert len(counted) == 3
    assert not list((tmp_path / "cache" / "hulls").glob("*.part"))


def test_off_keeps_nothing(counted, tmp_path, monkeypatch):
    monkeypatch.setenv("DEXNERF_CACHE_DIR", "off")
    mesh = trimesh.creation.box((0.05, 0.05, 0.05))
    for k in range(2):
        hulls.write_convex_hulls(tmp_path / f"{k}.obj", mesh)
    assert len(counted) == 2 and not (tmp_path / "cache").exists()


def test_a_cache_that_cannot_be_written_is_passed_over_without_leftovers(counted, tmp_path, monkeypatch):
    def refuse(*_):
        raise OSError("read-only cache")
    monkeypatch.setattr(hulls.os, "replace", refuse)
    out = hulls.write_convex_hulls(tmp_path / "box.obj", trimesh.creation.box((0.05, 0.05, 0.05)))
    assert b"o hull0" in out.read_bytes()
    assert not list((tmp_path / "cache" / "hulls").iterdir())  # no half-written entry left behind
