#!/usr/bin/env bash
# Same-call A/B of one ns-train flag: benchmarks/profile_training.py of the atlasgs preset with FLAG_A then FLAG_B
# (ns-train arguments), each alone, after PROFILE_STEPS ordinary steps: steady ms/step, phases, FPS.
# Usage: FLAG_A="..." FLAG_B="..." bash benchmarks/device/ab_call.sh SCENE PROFILE_STEPS [TIMEOUT_A_S [TIMEOUT_B_S]]
set -o pipefail
scene=${1:?scene}; pstep=${2:-600}; limit_A=${3:-110}; limit_B=${4:-$limit_A}
t0=$(date +%s); stamp() { echo "[+$(( $(date +%s) - t0 )) s] $*"; }
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -1 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
for side in A B; do
  flags=FLAG_$side; limit=limit_$side; stamp "profile $side: ${!flags}"
  timeout ${!limit} python3 benchmarks/profile_training.py --steps $pstep --phase-steps 60 --count-steps 0 --profiler-steps 0 \
    --fps-frames 30 --out $OUT/profile_$side.json -- atlasgs --data $scene --output-dir /tmp/ab_runs --vis tensorboard \
    ${!flags} > $OUT/profile_$side.txt 2>&1
  grep -E "Traceback|Error" -A3 $OUT/profile_$side.txt | head -8; grep -A22 "ms/step steady" $OUT/profile_$side.txt | head -22
done
stamp done
