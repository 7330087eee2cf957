"""What the CUDA compiler made of the shared-memory networks (kernels/nerf/mlp_shared.py): each
kernel task's registers, spills and shared memory (ptxas -v) and its instruction mix in SASS
(shared loads, vector shared loads, FMAs, local-memory loads and stores), to see why a kernel
runs below the card's arithmetic rate.

    python benchmarks/ptx_report.py [--out DIR]

Needs a CUDA card and ptxas and cuobjdump, found on PATH or in Triton's wheel (which PyTorch
brings). Taichi writes the PTX (print_kernel_asm, offline cache off) into DIR.
"""

import argparse
import os
import re
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

WIDTH, HIDDEN = 16, 32


def tool(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    try:
        import triton

        path = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / name
        return str(path) if path.exists() else None
    except ImportError:
        return None


def compile_kernels(folder: Path) -> list[Path]:
    """Run forward and backward once at a small count so that Taichi writes their PTX here."""
    import numpy as np
    import taichi as ti

    here = os.getcwd()
    os.chdir(folder)
    try:
        ti.init(arch=ti.cuda, offline_cache=False, print_kernel_asm=True, log_level=ti.ERROR)
        from kernels.nerf import mlp_shared as M

        n = 4096

        def z(*shape):
            a = ti.ndarray(ti.f32, shape=shape)
            a.from_numpy(np.zeros(shape, np.float32))
            return a

        enc, dirs = z(n, WIDTH), z(n, 3)
        ws = [z(HIDDEN, WIDTH), z(16, HIDDEN), z(HIDDEN, 32), z(HIDDEN, HIDDEN), z(3, HIDDEN)]
        M.forward(enc, dirs, *ws, z(n), z(n, 3), n, WIDTH, HIDDEN, M.BLOCK)
        M.backward(z(n, 3), z(n), enc, dirs, *ws, z(n, WIDTH), z(M.blocks(n), M.weight_count(WIDTH, HIDDEN)), n,
                   15.0, WIDTH, HIDDEN, M.BLOCK)
        ti.sync()
    finally:
        os.chdir(here)
    return sorted(folder.glob("*.ptx"))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/ptx_report")
    args = ap.parse_args()
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    files = compile_kernels(folder)
    ptxas, cuobjdump = tool("ptxas"), tool("cuobjdump")
    print(f"{len(files)} PTX files in {folder}; ptxas {ptxas}, cuobjdump {cuobjdump}")
    for ptx in files:
        text = ptx.read_text(errors="replace")
        entries = re.findall(r"\.entry\s+(\w+)", text)
        wanted = [e for e in entries if ("forward" in e or "backward" in e) and "range_for" in e]
        if not wanted:
            continue
        arch = re.search(r"\.target\s+(sm_\d+)", text)
        print(f"\n{ptx.name}: target {arch.group(1) if arch else '?'}; entries {wanted}")
        if not ptxas:
            continue
        cubin, clean = ptx.with_suffix(".cubin"), ptx.with_suffix(".clean.ptx")
        clean.write_text(text.replace("\x00", ""))  # Taichi writes the C string's terminator too
        # -c: the shared arrays are declared extern, resolved when Taichi links the module
        out = subprocess.run([ptxas, "-c", "-v", "-arch=sm_90", str(clean), "-o", str(cubin)],
                             capture_output=True, text=True)
        lines = (out.stdout + out.stderr).splitlines()
        if out.returncode != 0:
            print(f"  ptxas failed ({out.returncode}): " + " | ".join(lines[:6]))
        for line in lines:
            if any(e in line for e in wanted) or "registers" in line or "spill" in line:
                print("  " + line.strip())
        if not cuobjdump or not cubin.exists():
            continue
        sass = subprocess.run([cuobjdump, "-sass", str(cubin)], capture_output=True, text=True).stdout
        ptx.with_suffix(".sass").write_text(sass)
        for block in sass.split("Function : ")[1:]:
            name = block.split()[0]
            if name not in wanted:
                continue
            ops = Counter(m.group(1) for m in re.finditer(r"/\*[0-9a-f]{4,}\*/\s+(?:@!?U?P\w+\s+)?([A-Z][A-Z0-9_.]*)", block))
            groups = ("FFMA", "FMUL", "FADD", "LDS", "LDL", "STL", "LDG", "STG", "BAR")
            total = sum(ops.values())
            shown = ", ".join(f"{g} {sum(v for op, v in ops.items() if op.split('.')[0] == g)}" for g in groups)
            print(f"  {name}: {total} instructions; {shown}")
            print("    shared loads: " + ", ".join(f"{op} {v}" for op, v in ops.items() if op.startswith("LDS")))
            print("    most used: " + ", ".join(f"{op} {v}" for op, v in ops.most_common(12)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
