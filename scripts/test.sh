#!/usr/bin/env bash
# Runs the test suite on the CPU (no GPU needed), with the thread count training uses (docs/training.md, "CPU threads":
# ATLASGS_CPU_THREADS, else OMP_NUM_THREADS, else half the cores), exported as OMP_NUM_THREADS so that
# torch, open3d and the BLAS all use it. `--fast`: only the tests not marked slow (no training, export or
# scene generation; a few minutes); without it, the full suite (what .ci/run runs). Other arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
OMP_NUM_THREADS=$(.venv/bin/python -m atlasgs_ns.engine.cpu_threads)
export OMP_NUM_THREADS
args=()
for arg in "$@"; do
  if [ "$arg" = "--fast" ]; then args+=(-m "not slow"); else args+=("$arg"); fi
done
exec .venv/bin/python -m pytest -q -p no:cacheprovider "${args[@]}"
