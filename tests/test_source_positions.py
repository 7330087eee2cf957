"""Taichi's source-position messages, built once each (kernels/source_positions.py): the same
messages, in the same order, as Taichi's own, for a kernel with ti.static unrolling and a ti.func
called twice; fewer of them built; and compile errors that read as before."""

import pytest

ti = pytest.importorskip("taichi")
from taichi.lang.ast import ast_transformer_utils as utils  # noqa: E402

from kernels import source_positions  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu():
    ti.init(arch=ti.cpu, offline_cache=False, log_level=ti.WARN)
    yield
    source_positions.install()  # as the kernels import it


def make_kernel(bad: bool = False):
    @ti.func
    def twice(x):
        return 2.0 * x

    @ti.kernel
    def work(a: ti.types.ndarray()):
        for i in range(a.shape[0]):
            s = 0.0
            for k in ti.static(range(6)):
                s += twice(a[i]) * k
            if ti.static(bad):
                s += a[i, i]  # two indices into a 1-D array
            a[i] = twice(s)
    return work


def compile_recording(memoized: bool):
    """The messages get_pos_info returned while compiling make_kernel(), and how many Taichi's
    own function built."""
    source_positions.uninstall()
    own = utils.ASTTransformerContext.get_pos_info
    built, returned = [0], []

    def counting(self, node):
        built[0] += 1
        return own(self, node)
    utils.ASTTransformerContext.get_pos_info = counting
    try:
        if memoized:
            assert source_positions.install()
        inner = utils.ASTTransformerContext.get_pos_info

        def recording(self, node):
            message = inner(self, node)
            returned.append(message)
            return message
        utils.ASTTransformerContext.get_pos_info = recording
        a = ti.ndarray(ti.f32, shape=(4,))
        make_kernel()(a)
    finally:
        source_positions.uninstall()
        utils.ASTTransformerContext.get_pos_info = own
    return returned, built[0]


def test_the_same_messages_fewer_built():
    plain, built_plain = compile_recording(memoized=False)
    memo, built_memo = compile_recording(memoized=True)
    assert len(plain) > 50 and plain == memo
    assert built_plain == len(plain) and built_memo < len(plain) / 2
    assert any("^" in m and "twice(a[i])" in m for m in memo)


def test_a_compile_error_reads_as_before():
    def error_text():
        with pytest.raises(Exception) as info:
            make_kernel(bad=True)(ti.ndarray(ti.f32, shape=(4,)))
        return str(info.value)

    source_positions.uninstall()
    plain = error_text()
    assert source_positions.install()
    memo = error_text()
    assert "a[i, i]" in plain and "^" in plain
    assert memo == plain


def test_switched_off_by_the_environment(monkeypatch):
    source_positions.uninstall()
    monkeypatch.setenv("DEXNERF_FAST_COMPILE", "0")
    assert not source_positions.install()
    assert not getattr(utils.ASTTransformerContext.get_pos_info, "_memoized", False)
