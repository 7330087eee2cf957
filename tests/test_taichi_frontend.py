"""Taichi's frontend with its source lookups and position messages made once each
(kernels/taichi_frontend.py): the same messages, in the same order, as Taichi's own, for a kernel
with ti.static unrolling and a ti.func called twice, fewer of them built; each function's source
read once for all its instances, the kernels computing what they should; compile errors that
read as before."""

import pytest

ti = pytest.importorskip("taichi")
from taichi.lang import kernel_impl  # noqa: E402
from taichi.lang.ast import ast_transformer_utils as utils  # noqa: E402

from kernels import taichi_frontend  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu():
    ti.init(arch=ti.cpu, offline_cache=False, log_level=ti.WARN)
    yield
    taichi_frontend.install()  # as the kernels import it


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
    taichi_frontend.uninstall()
    own = utils.ASTTransformerContext.get_pos_info
    built, returned = [0], []

    def counting(self, node):
        built[0] += 1
        return own(self, node)
    utils.ASTTransformerContext.get_pos_info = counting
    try:
        if memoized:
            assert taichi_frontend.install()
        inner = utils.ASTTransformerContext.get_pos_info

        def recording(self, node):
            message = inner(self, node)
            returned.append(message)
            return message
        utils.ASTTransformerContext.get_pos_info = recording
        a = ti.ndarray(ti.f32, shape=(4,))
        make_kernel()(a)
    finally:
        taichi_frontend.uninstall()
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

    taichi_frontend.uninstall()
    plain = error_text()
    assert taichi_frontend.install()
    memo = error_text()
    assert "a[i, i]" in plain and "^" in plain
    assert memo == plain


def test_each_functions_source_is_read_once_for_all_its_instances():
    @ti.kernel
    def scale(a: ti.types.ndarray(), k: ti.template()):
        for i in range(a.shape[0]):
            a[i] = a[i] * k

    def reads(memoized):
        taichi_frontend.uninstall()
        own, count = kernel_impl.getsourcelines, [0]

        def counting(obj):
            count[0] += 1
            return own(obj)
        kernel_impl.getsourcelines = counting
        try:
            if memoized:
                assert taichi_frontend.install()
            a = ti.ndarray(ti.f32, shape=(3,))
            a.fill(1.0)
            for k in (2, 3, 5):  # three instances of one kernel
                scale(a, k)
            assert a.to_numpy().tolist() == [30.0] * 3
        finally:
            taichi_frontend.uninstall()
            kernel_impl.getsourcelines = own
        return count[0]

    assert reads(memoized=False) >= 3  # Taichi's own: once an instance
    assert reads(memoized=True) <= 1  # none where an earlier test already read it


def test_switched_off_by_the_environment(monkeypatch):
    taichi_frontend.uninstall()
    monkeypatch.setenv("DEXNERF_FAST_COMPILE", "0")
    assert not taichi_frontend.install()
    assert not getattr(utils.ASTTransformerContext.get_pos_info, "_memoized", False)
