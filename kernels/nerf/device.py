"""Which kind of device the kernels run on, for the choices that differ between a CPU (few
threads, large caches) and a GPU (thousands of threads, coalesced loads): hash-table scatter,
layer layout and tiling, slices of the weight gradients, sample packing."""

import taichi as ti


def on_cpu() -> bool:
    """Whether Taichi runs on a CPU backend (x64 or arm64)."""
    return ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)
