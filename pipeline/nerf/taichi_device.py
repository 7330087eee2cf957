"""Starting Taichi on the device a pipeline asks for: `cpu`, `cuda`, or `auto` (CUDA when there
is one, else the CPU).

`auto` probes CUDA alone rather than handing Taichi `ti.gpu`: that probes every GPU backend in
turn, and on a machine without a GPU its OpenGL probe can crash the process (a segmentation
fault on the dev VM, Taichi 1.7.4). Our kernels are written for CUDA and the CPU only.
"""

from __future__ import annotations

from pipeline.engine.errors import UserError

_program = None
"""Taichi's program as the last start here left it (None: not started here)."""


def init_taichi(device: str, seed: int, stage: str) -> str:
    """ti.init for `device`, once per process and arch; returns the arch Taichi runs on ('x64',
    'arm64' or 'cuda').

    A stage that finds Taichi already started here for the same arch (and nobody else's ti.init
    since) keeps that runtime, with its compiled kernels (a new start compiles them again, and
    in Taichi 1.7.4 an old runtime's ndarray collected after it can free a new one:
    kernels/taichi_ndarray_lifetime.py patches that). Our kernels draw no Taichi random
    numbers, so `seed` only seeds a fresh start."""
    global _program
    import taichi as ti

    if device not in ("auto", "cpu", "cuda"):
        raise UserError(f"{stage}: device = {device!r}; expected auto, cpu or cuda")
    arch = ti.cpu
    if device == "cuda" or (device == "auto" and cuda_available()):
        arch = ti.cuda
    if _program is not None and ti.lang.impl.get_runtime().prog is _program and ti.lang.impl.current_cfg().arch == arch:
        return _arch_name()
    ti.init(arch=arch, offline_cache=True, random_seed=seed, log_level=ti.ERROR,
            device_memory_fraction=0.7 if arch == ti.cuda else 0.0)
    if device == "cuda" and ti.lang.impl.current_cfg().arch != ti.cuda:
        raise UserError(f"{stage}: device = 'cuda' was asked for, but Taichi found no CUDA device")
    _program = ti.lang.impl.get_runtime().prog
    return _arch_name()


def _arch_name() -> str:
    import taichi as ti

    return str(ti.lang.impl.current_cfg().arch).split(".")[-1]


def cuda_available() -> bool:
    import taichi as ti

    ti.set_logging_level(ti.ERROR)  # no "libcuda.so not found" warning on a CPU machine
    try:
        return bool(ti.lang.misc.is_arch_supported(ti.cuda))
    except Exception:  # a broken driver is no CUDA
        return False
