#!/bin/bash
# benchmarks/pose_refinement.py over many settings in one device call (run from the repository
# root there; $OUT is what comes back). Carry .whl/ and .gpudata/ as benchmarks/robustness_call.sh
# says. Each line of the file RUNS is one run's arguments (a name first, then pose_refinement.py's
# arguments); JOBS runs share the GPU at a time (a CPU-sized step is bound by kernel launches), each
# writing NAME.log, whose last line is the run's JSON, and its poses to NAME.npz. A device call
# brings back only a few files, so they come back as $OUT/runs.tgz, with every run's JSON line in
# $OUT/summary.txt ("NAME JSON").
# Usage: [JOBS=N] bash benchmarks/pose_refinement_call.sh SECONDS RUNS
set -u
OUT=${OUT:-/tmp/pose_out}
JOBS=${JOBS:-6}
RUNS_DIR=$(mktemp -d)
mkdir -p "$OUT"
# shellcheck source=benchmarks/device_site.sh
. benchmarks/device_site.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee -a "$RUNS_DIR/log.txt"
limit=$1
runs=$2
run_one() {
  name=$1; shift
  TI_OFFLINE_CACHE_FILE_PATH=/tmp/ticache_$((RANDOM % 4)) timeout "$limit" \
    python3 benchmarks/pose_refinement.py "$@" --arch cuda --save "$RUNS_DIR/$name.npz" > "$RUNS_DIR/$name.log" 2>&1
  echo "$name $(tail -n 1 "$RUNS_DIR/$name.log")" >> "$OUT/summary.txt"
  echo "$name: $(tail -n 1 "$RUNS_DIR/$name.log" | cut -c 1-300)" >> "$RUNS_DIR/log.txt"
}
export -f run_one
export OUT RUNS_DIR limit
# shellcheck disable=SC2016  # expanded by the inner shell
grep -v '^\s*\(#\|$\)' "$runs" | xargs -P "$JOBS" -L 1 bash -c 'run_one "$@"' _
tar czf "$OUT/runs.tgz" -C "$RUNS_DIR" .
tail -n 60 "$RUNS_DIR/log.txt"
