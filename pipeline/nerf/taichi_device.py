"""Starting Taichi on the device a pipeline asks for: `cpu`, `cuda`, or `auto` (CUDA when there
is one, else the CPU).

`auto` probes CUDA alone rather than handing Taichi `ti.gpu`: that probes every GPU backend in
turn, and on a machine without a GPU its OpenGL probe can crash the process (a segmentation
fault on the dev VM, Taichi 1.7.4). Our kernels are written for CUDA and the CPU only.
"""

from __future__ import annotations

from pipeline.errors import UserError

_started: tuple[object, object, object] | None = None
"""(arch asked for, Taichi's program, arch it runs on) of the last start here."""


def init_taichi(device: str, seed: int, stage: str) -> str:
    """ti.init for `device`, once per process and arch; returns the arch Taichi runs on ('x64',
    'arm64' or 'cuda').

    A stage that finds Taichi already started here for the same arch (and nobody else's ti.init
    since) keeps that runtime, with its compiled kernels: starting Taichi 1.7.4 again in a process
    whose earlier runtime freed ndarrays now and then breaks a new runtime's ndarrays ("invalid
    DeviceAllocation"; about 1 start in 25 on the dev VM, and one depth stage in 80 of a run of
    experiments/singulated.toml failed so). Our kernels draw no Taichi random numbers, so `seed`
    only seeds a fresh start."""
    global _started
    import taichi as ti

    if device not in ("auto", "cpu", "cuda"):
        raise UserError(f"{stage}: device = {device!r}; expected auto, cpu or cuda")
    arch = ti.cpu
    if device == "cuda" or (device == "auto" and cuda_available()):
        arch = ti.cuda
    runtime = ti.lang.impl.get_runtime()
    if _started is not None and _started[0] == arch and _started[1] is runtime.prog and runtime.prog is not None:
        return _started[2]
    ti.init(arch=arch, offline_cache=True, random_seed=seed, log_level=ti.ERROR,
            device_memory_fraction=0.7 if arch == ti.cuda else 0.0)
    actual = ti.lang.impl.current_cfg().arch
    if device == "cuda" and actual != ti.cuda:
        raise UserError(f"{stage}: device = 'cuda' was asked for, but Taichi found no CUDA device")
    name = str(actual).split(".")[-1]
    _started = (arch, ti.lang.impl.get_runtime().prog, name)
    return name


def cuda_available() -> bool:
    import taichi as ti

    ti.set_logging_level(ti.ERROR)  # no "libcuda.so not found" warning on a CPU machine
    try:
        return bool(ti.lang.misc.is_arch_supported(ti.cuda))
    except Exception:  # a broken driver is no CUDA
        return False
