"""An ndarray collected after a new ti.init leaves the new runtime's ndarrays alone."""

import subprocess
import sys

SCRIPT = """
import gc, sys
import taichi as ti
if sys.argv[1] == "patched":
    import kernels.launch  # installs the ndarray lifetime patch
ti.init(arch=ti.cpu, log_level=ti.ERROR)
old = ti.ndarray(ti.f32, 16)
ti.init(arch=ti.cpu, log_level=ti.ERROR)
new = ti.ndarray(ti.f32, 16)
old.arr = new.arr  # where the allocator reuses the old ndarray's address, as it now and then does
del old
gc.collect()
new.from_numpy(__import__("numpy").full(16, 7.0, dtype="float32"))
print("value", float(new.to_numpy()[3]))
"""


def run(mode):
    return subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, timeout=120)


def test_an_old_ndarray_does_not_free_the_new_runtimes():
    patched = run("patched")
    assert patched.returncode == 0, patched.stderr[-2000:]
    assert "value 7.0" in patched.stdout


def test_taichi_alone_frees_the_new_runtimes_ndarray():
    """The failure the patch is for, so that the test above cannot pass with nothing to fix."""
    plain = run("plain")
    assert plain.returncode != 0 or "value 7.0" not in plain.stdout
