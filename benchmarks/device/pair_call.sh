#!/usr/bin/env bash
# Benchmark methods trained one after the other, each alone on the GPU, for the same STEPS (atlasgs methods with the
# paper's schedule scaled to STEPS) in one call: s / 1k steps, anchors / Gaussians, peak memory, test PSNR. No export.
# METHODS: compare_methods.py names in training order (default "splatfacto atlasgs"); each gets the time left, so
# the last one is the one a slow call cuts off (its log still has the trainer's step-rate lines).
# Usage: [METHODS="..."] bash benchmarks/device/pair_call.sh STEPS [TIMEOUT_S]
set -o pipefail
steps=${1:?steps}; limit=${2:-580}
t0=$(date +%s); stamp() { echo "[+$(( $(date +%s) - t0 )) s] $*"; }
left() { echo $(( limit - ($(date +%s) - t0) )); }
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -1 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
source benchmarks/device/train_alone.sh
for method in ${METHODS:-splatfacto atlasgs}; do
  stamp "$method"; train_alone $method $method $steps $(( $(left) - 5 )) 8 || stamp "$method: exit status $?"
done
for log in $OUT/*.log; do  # the trainer's last step-rate line of each run (a cut-off run has no JSON)
  echo "$(basename $log): $(grep -aE "^ *[0-9]+ +\(.*ms" $log | tail -1 | tr -s ' ')"
done
stamp done
