# Sourced by the device-call scripts (robustness_call.sh, pose_refinement_call.sh) from the
# repository root on the GPU machine: the carried wheels in .whl/ installed into /tmp/site once a
# machine, under a lock (a warm machine's later calls, and several call scripts started side by
# side, share it), then PYTHONPATH set to it and the tree.
(
  flock 9
  PYTHONPATH=/tmp/site python3 -c "import taichi" 2>/dev/null ||
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl 2>&1 | tail -1
) 9>/tmp/site.lock
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
