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
    from pipeline.errors import UserError
    from pipeline.nerf.taichi_device import init_taichi

    with pytest.raises(UserError, match="expected auto, cpu or cuda"):
        init_taichi("tpu", 0, "train")
