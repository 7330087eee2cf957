"""Taichi's ndarrays, made to free their memory only in the runtime that made them.

In Taichi 1.7 a scalar ndarray's `__del__` asks the *current* runtime to delete it. An ndarray
made before a `ti.init` and collected after it hands the new program a pointer to a C++ ndarray
the old program already freed; where the allocator has put one of the new program's ndarrays at
that address, the new program frees its own live ndarray. Its next launch then fails ("argument
not found", "invalid DeviceAllocation") or reads freed memory. A process that starts Taichi
more than once (the test suite, a pipeline whose stages ask for different settings) meets it
now and then: on the dev VM 2 of 20 rounds of fifty ndarrays made on each side of a `ti.init`.

`install()` records, for each ndarray, the runtime current when it was made, and lets
`__del__` delete it only while that runtime is still the current one (the old program's
`finalize` has freed the ndarrays of an old one already). It patches internals checked against
Taichi 1.7.4 only; with another Taichi, or one that lacks them, nothing is patched.
"""

from __future__ import annotations

import taichi as ti

CHECKED_VERSIONS = {(1, 7, 4)}


def install() -> bool:
    """Patch Taichi's ndarrays where allowed; whether they are patched now."""
    try:
        from taichi.lang import _ndarray, impl
    except ImportError:
        return False
    base, scalar = getattr(_ndarray, "Ndarray", None), getattr(_ndarray, "ScalarNdarray", None)
    if base is None or scalar is None or "__del__" not in vars(scalar):
        return False
    if getattr(scalar.__del__, "_runtime_checked", False):
        return True
    if tuple(ti.__version__) not in CHECKED_VERSIONS:
        return False
    make, free = base.__init__, scalar.__del__

    def __init__(self, *args, **kwargs):
        make(self, *args, **kwargs)
        self._made_in = impl.get_runtime()

    def __del__(self):
        made_in = getattr(self, "_made_in", None)
        if made_in is None or made_in is impl.get_runtime():
            free(self)

    __del__._runtime_checked = True
    base.__init__ = __init__
    scalar.__del__ = __del__
    return True
