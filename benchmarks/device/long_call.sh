#!/usr/bin/env bash
# One method trained alone for STEPS steps with the paper's schedule scaled to STEPS (atlasgs methods), as long
# as one 10-minute call allows; prints and returns the train_and_measure JSON (s / 1k steps, anchors, peak
# memory, test/train PSNR). No export: a checkpoint of a long run does not fit the returned files.
# Usage: bash benchmarks/device/long_call.sh METHOD STEPS [TIMEOUT_S]   (METHOD: a compare_methods.py name)
set -o pipefail
method=${1:?method}; steps=${2:?steps}; limit=${3:-560}
t0=$(date +%s); stamp() { echo "[+$(( $(date +%s) - t0 )) s] $*"; }
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -1 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
source benchmarks/device/train_alone.sh
stamp "$method alone"
train_alone $method $method.$steps $steps $(( limit - ($(date +%s) - t0) )) 8
cat $OUT/$method.$steps.json 2>/dev/null
stamp done
