"""Starting Taichi for `device = "auto"` must not probe the GPU backends that can crash a
process on a machine without a GPU (Taichi's OpenGL probe segfaults on the dev VM)."""

import subprocess
import sys

import pytest

pytest.importorskip("taichi")


def test_auto_device_starts_without_crashing():
    code = "from pipeline.nerf.taichi_device import init_taichi; print(init_taichi('auto', 0, 'train'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] in ("x64", "arm64", "cuda")


def test_unknown_device_is_a_clear_error():
    from pipeline.engine.errors import UserError
    from pipeline.nerf.taichi_device import init_taichi

    with pytest.raises(UserError, match="expected auto, cpu or cuda"):
        init_taichi("tpu", 0, "train")


RESTARTS = '''
import gc
import taichi as ti
from pipeline.nerf.taichi_device import init_taichi

@ti.kernel
def fill(a: ti.types.ndarray()):
    for i in range(a.shape[0]):
        a[i] = i

programs, failures = set(), 0
for stage in range(40):  # as a run of many stages in one process: start, allocate, use, free
    init_taichi("cpu", stage, "depth")
    programs.add(id(ti.lang.impl.get_runtime().prog))
    arrays = [ti.ndarray(ti.f32, shape=(1000,)) for _ in range(5)]
    try:
        for a in arrays:
            fill(a)
        ti.sync()
    except RuntimeError:
        failures += 1
    del arrays
    gc.collect()
print(len(programs), failures)
'''


def test_stages_in_one_process_share_one_taichi_start(tmp_path):
    # Starting Taichi 1.7.4 again after ndarrays were freed breaks about 1 new runtime in 25
    # ("invalid DeviceAllocation"); a process now starts it once per arch.
    script = tmp_path / "restarts.py"
    script.write_text(RESTARTS)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-2:] == ["1", "0"]


def test_someone_elses_start_is_not_reused():
    import taichi as ti

    from pipeline.nerf.taichi_device import init_taichi

    init_taichi("cpu", 0, "train")
    ti.init(arch=ti.cpu, default_fp=ti.f64, offline_cache=True, log_level=ti.WARN)  # as the backward tests do
    init_taichi("cpu", 0, "train")
    assert ti.lang.impl.current_cfg().default_fp == ti.f32
