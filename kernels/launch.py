"""`kernel`: ti.kernel with a short launch path for the arguments a training step passes.

A training step launches about forty small kernels, and Taichi 1.7's Python launch path costs
more than most of them run: each call re-derives the kernel's instance from every argument
(type checks, a key tuple, a dictionary lookup), asks the compilation manager for the compiled
kernel, and sets the arguments through nested closures. On the dev VM that is 45 of the 60 us
of a one-scalar kernel and 120 of the 180 us of a six-ndarray one (benchmarks/history/
gpu_speed.md, "Fewer and cheaper launches"). A step of 2^18 samples on an H200 waited on those
launches, not on the card (the same file, "What bounds the step: the host's kernel launches").

The short path keeps, per kernel, the compiled kernel of each instance it has launched, keyed
by what decides the instance here: the template arguments' values and each ndarray's type,
dtype and rank. It then builds the launch context directly (one pybind call per argument) and
launches. Anything else (keyword arguments, defaults left out, numpy or torch arrays, ndarrays
with gradients, template arguments that are not plain values, a float for an integer, another
Taichi runtime) takes Taichi's own path, which also compiles, checks and reports errors the
first time an instance is seen. The path uses Taichi internals checked against 1.7.4
(`Kernel.ensure_compiled`, `compiled_kernels`, `make_launch_context`,
`Program.compile_kernel`/`launch_kernel`); with another Taichi (unless DEXNERF_FAST_LAUNCH=1),
one that lacks them, or DEXNERF_FAST_LAUNCH=0 in the environment, every call takes Taichi's
path. The kernels launched through it must read no Taichi fields (ours take ndarrays only): the
short path does not materialize fields created since the last ordinary launch.

`in_fives` batches several arrays into kernels with five slots each (Taichi kernels take no
lists of ndarrays), so that one launch serves five layers.
"""

from __future__ import annotations

import os

import taichi as ti

from kernels import taichi_frontend, taichi_ndarray_lifetime

taichi_frontend.install()  # every Taichi kernel of ours comes through this module
taichi_ndarray_lifetime.install()  # and every ndarray we launch them on

try:
    from taichi.lang import impl as _impl
    from taichi.lang._ndarray import Ndarray as _Ndarray
    from taichi.lang.matrix import MatrixType as _MatrixType
    from taichi.types import ndarray_type as _ndarray_type
    from taichi.types import primitive_types as _primitive
    from taichi.types.utils import is_signed as _is_signed
    from taichi.types.annotations import template as _template

    _AVAILABLE = True
except ImportError:  # another Taichi: its own launch path only
    _AVAILABLE = False

CHECKED_VERSIONS = {(1, 7, 4)}
"""Taichi versions whose internals the short path was checked against."""

_SETTING = os.environ.get("DEXNERF_FAST_LAUNCH", "")
ENABLED = _AVAILABLE and (_SETTING == "1" or (_SETTING != "0" and tuple(ti.__version__) in CHECKED_VERSIONS))
"""Whether kernels take the short path where they can: by default with a checked Taichi;
DEXNERF_FAST_LAUNCH=0 never, =1 with any Taichi that has the internals."""

_NDARRAY, _TEMPLATE, _INT, _UINT, _FLOAT, _MATRIX = range(6)
_PLAIN = (int, float, bool, str)
_ORDINARY = object()
"""An instance that always takes Taichi's path."""


def in_fives(*lists):
    """(count, arguments) per group of up to five entries of the equally long `lists`: each
    list's group padded to five with its first entry (slots past `count`, which the kernel
    leaves alone), the lists' groups one after another."""
    for first in range(0, len(lists[0]), 5):
        groups = [list(a[first:first + 5]) for a in lists]
        count = len(groups[0])
        padded = []
        for g in groups:
            padded += g + [g[0]] * (5 - count)
        yield count, padded


def kernel(fn):
    """ti.kernel(fn), launched through the short path where the call allows it."""
    return FastKernel(ti.kernel(fn))


class FastKernel:
    def __init__(self, wrapped):
        self._wrapped = wrapped
        self._primal = getattr(wrapped, "_primal", None)
        self.__doc__ = getattr(wrapped, "__doc__", None)
        self.__name__ = getattr(wrapped, "__name__", "kernel")
        self.__wrapped__ = wrapped
        self._kinds = None
        self._annotations = None
        self._short = False
        """Whether every argument is of a kind the short path sets."""
        self._instances: dict = {}
        self._runtime = None
        self.short_launches = 0
        """Calls that took the short path (tests read it)."""

    def _argument_kinds(self):
        """Each argument's kind, None for those only Taichi's path passes (all, with a Taichi
        whose kernels lack the internals used here)."""
        if not all(hasattr(self._primal, a) for a in ("arguments", "ensure_compiled", "compiled_kernels",
                                                      "return_type", "construct_kernel_ret")):
            return [None]
        kinds = []
        for arg in self._primal.arguments:
            anno = arg.annotation
            if isinstance(anno, _template):
                kinds.append(_TEMPLATE)
            elif isinstance(anno, _ndarray_type.NdarrayType):
                kinds.append(_NDARRAY)
            elif id(anno) in _primitive.integer_type_ids:
                kinds.append(_INT if _is_signed(anno) else _UINT)
            elif id(anno) in _primitive.real_type_ids:
                kinds.append(_FLOAT)
            elif isinstance(anno, _MatrixType) and anno.ndim == 1 and anno.dtype in _primitive.real_types:
                kinds.append(_MATRIX)
            else:
                kinds.append(None)  # anything else: Taichi's path
        return kinds

    def __call__(self, *args, **kwargs):
        if not ENABLED or kwargs or self._primal is None:
            return self._wrapped(*args, **kwargs)
        if self._kinds is None:
            self._kinds = self._argument_kinds()
            self._annotations = [a.annotation for a in self._primal.arguments]
            self._short = None not in self._kinds
        kinds = self._kinds
        if not self._short or len(args) != len(kinds):
            return self._wrapped(*args)
        runtime = _impl.get_runtime()
        if runtime is not self._runtime:  # a new ti.init: the compiled kernels went with the old one
            self._instances.clear()
            self._runtime = runtime
        key = []
        for a, kind in zip(args, kinds):
            if kind == _NDARRAY:
                if not isinstance(a, _Ndarray) or a.grad is not None:
                    return self._wrapped(*args)
                key.append((type(a), a.dtype, len(a.shape)))
            elif kind == _TEMPLATE:
                if not isinstance(a, _PLAIN):
                    return self._wrapped(*args)
                key.append((type(a), a))
            elif kind in (_INT, _UINT) and isinstance(a, float):  # Taichi's type error, not a truncation
                return self._wrapped(*args)
        key = tuple(key)
        instance = self._instances.get(key)
        if instance is None:
            result = self._wrapped(*args)  # compiles, checks the arguments, launches
            self._instances[key] = self._compiled(args)
            return result
        if instance is _ORDINARY:
            return self._wrapped(*args)
        t_kernel, compiled, returns = instance
        ctx = t_kernel.make_launch_context()
        slot = 0
        for a, kind, anno in zip(args, kinds, self._annotations):
            if kind == _TEMPLATE:
                continue
            if kind == _NDARRAY:
                ctx.set_arg_ndarray((slot,), a.arr)
            elif kind == _INT:
                ctx.set_arg_int((slot,), int(a))
            elif kind == _UINT:
                ctx.set_arg_uint((slot,), int(a))
            elif kind == _FLOAT:
                ctx.set_arg_float((slot,), float(a))
            else:
                anno.set_kernel_struct_args(anno(*[float(a[i]) for i in range(anno.n)]), ctx, (slot,))
            slot += 1
        prog = runtime.prog
        prog.launch_kernel(compiled, ctx)
        self.short_launches += 1
        if not returns:
            return None
        ti.sync()
        values = [self._primal.construct_kernel_ret(ctx, t, (i,)) for i, t in enumerate(returns)]
        return values[0] if len(values) == 1 else values

    def _compiled(self, args):
        primal = self._primal
        key = primal.ensure_compiled(*args)
        t_kernel = primal.compiled_kernels[key]
        prog = _impl.get_runtime().prog
        if primal.has_print:  # Taichi's path syncs to show the output
            return _ORDINARY
        compiled = prog.compile_kernel(prog.config(), prog.get_device_caps(), t_kernel)
        return t_kernel, compiled, primal.return_type

    @property
    def grad(self):
        return self._wrapped.grad
