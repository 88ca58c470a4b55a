#!/usr/bin/env bash
# Runs the test suite on the CPU (no GPU needed), with the thread count training uses (README, "CPU threads":
# ATLASGS_CPU_THREADS, else OMP_NUM_THREADS, else half the cores), exported as OMP_NUM_THREADS so that
# torch, open3d and the BLAS all use it.
set -euo pipefail
cd "$(dirname "$0")/.."
OMP_NUM_THREADS=$(.venv/bin/python -m atlasgs_ns.cpu_threads)
export OMP_NUM_THREADS
exec .venv/bin/python -m pytest -q -p no:cacheprovider "$@"
