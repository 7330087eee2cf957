"""Merge the folders of several train_robustness.py processes (or of several robustness_call.sh
groups) into OUT, and remove them: their runs.jsonl lines appended to OUT/runs.jsonl, their
log.txt to OUT/log.txt, and their depth maps (density grids left out) in OUT/depths_K.npz files
of at most about 14 MiB each, since a device call returns at most 8 files of 16 MiB. Needs only
numpy.

    python3 benchmarks/merge_runs.py OUT OUT/part0 OUT/part1 ...
"""

import io
import sys
from pathlib import Path

import numpy as np

CHUNK = 14 << 20


def merge(out: Path, parts: list[Path]) -> int:
    maps = {}
    for name in ("runs.jsonl", "log.txt"):
        texts = [(p / name).read_text() for p in parts if (p / name).exists()]
        if texts:
            with open(out / name, "a") as f:
                f.write("".join(texts))
    for p in parts:
        for f in sorted(p.glob("depths*.npz")):
            with np.load(f) as z:
                maps.update({k: z[k] for k in z.files if not k.endswith("density_grid")})
    k, chunk, size = len(list(out.glob("depths_*.npz"))), {}, 0
    for key, a in maps.items():
        buf = io.BytesIO()
        np.savez_compressed(buf, a=a)
        n = buf.tell()
        if chunk and size + n > CHUNK:
            np.savez_compressed(out / f"depths_{k}.npz", **chunk)
            k, chunk, size = k + 1, {}, 0
        chunk[key], size = a, size + n
    if chunk:
        np.savez_compressed(out / f"depths_{k}.npz", **chunk)
    for p in parts:
        for f in p.iterdir():
            f.unlink()
        p.rmdir()
    return len(maps)


if __name__ == "__main__":
    out = Path(sys.argv[1])
    parts = [Path(p) for p in sys.argv[2:] if Path(p).is_dir()]
    print(f"{merge(out, parts)} depth maps from {len(parts)} folders", flush=True)
