#!/bin/bash
# benchmarks/pose_refinement.py over many settings in one device call (run from the repository
# root there; $OUT is what comes back). Carry .whl/ and .gpudata/ as benchmarks/robustness_call.sh
# says. Each line of the file RUNS is one run's arguments (a name first, then pose_refinement.py's
# arguments); JOBS runs share the GPU at a time (a CPU-sized step is bound by kernel launches), each
# writing $OUT/NAME.log, whose last line is the run's JSON.
# Usage: [JOBS=N] bash benchmarks/pose_refinement_call.sh SECONDS RUNS
set -u
OUT=${OUT:-/tmp/pose_out}
JOBS=${JOBS:-6}
mkdir -p "$OUT"
# shellcheck source=benchmarks/device_site.sh
. benchmarks/device_site.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee -a "$OUT/log.txt"
limit=$1
runs=$2
run_one() {
  name=$1; shift
  TI_OFFLINE_CACHE_FILE_PATH=/tmp/ticache_$((RANDOM % 4)) timeout "$limit" \
    python3 benchmarks/pose_refinement.py "$@" --arch cuda > "$OUT/$name.log" 2>&1
  echo "$name: $(tail -n 1 "$OUT/$name.log" | cut -c 1-300)" >> "$OUT/log.txt"
}
export -f run_one
export OUT limit
# shellcheck disable=SC2016  # expanded by the inner shell
grep -v '^\s*\(#\|$\)' "$runs" | xargs -P "$JOBS" -L 1 bash -c 'run_one "$@"' _
tail -n 60 "$OUT/log.txt"
