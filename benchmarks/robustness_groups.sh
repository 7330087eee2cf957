#!/bin/bash
# Several groups of benchmarks/robustness_call.sh side by side in one device call, each with its
# own datasets, settings and number of processes, merged into $OUT (carry .whl/ and .gpudata/ as
# robustness_call.sh says). A group is one argument, "JOBS ARGS..." (ARGS: train_robustness.py's,
# datasets first); SECONDS is each group's limit. For example:
#   bash benchmarks/robustness_groups.sh 550 \
#     "8 .gpudata/default.npz.xz .gpudata/layout1.npz.xz --seeds 0 1 2 3 4 --setting base --setting step:step_size=0.0005 --budget 430" \
#     "4 .gpudata/mount.npz.xz .gpudata/beaker.npz.xz --seeds 0 1 --setting base --budget 430"
set -u
OUT=${OUT:-/tmp/robust_out}
limit=$1; shift
mkdir -p "$OUT"
g=0
for group in "$@"; do
  read -r jobs args <<< "$group"
  # shellcheck disable=SC2086  # the group's arguments are split on purpose
  (OUT=$OUT/group$g JOBS=$jobs bash benchmarks/robustness_call.sh "$limit" $args --arch "${ARCH:-cuda}" > /dev/null 2>&1) &
  g=$((g + 1))
done
wait
python3 benchmarks/merge_runs.py "$OUT" "$OUT"/group*
grep -h "dB" "$OUT/log.txt" | tail -n 100
