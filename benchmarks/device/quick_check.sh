#!/usr/bin/env bash
# Short GPU check for a small device budget: rasterizer parity (quick) and a few hundred atlasgs steps
# on SCENE through the gsplat backend, with time per 1k steps and peak memory.
# Usage (GPU machine, repo root): bash benchmarks/device/quick_check.sh SCENE STEPS
set -o pipefail
scene=${1:?scene}; steps=${2:-300}
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -1 /tmp/setup_env.log
timeout 70 python3 benchmarks/rasterizer_parity.py --quick 2>&1 | tee $OUT/parity.txt | tail -25
timeout 150 python3 -m atlasgs_ns.bench.train_and_measure --out $OUT/atlasgs_quick.json -- atlasgs --data $scene \
  --max-num-iterations $steps --output-dir /tmp/runs --vis tensorboard --steps-per-eval-image 1000000 \
  --steps-per-eval-all-images 1000000 --steps-per-eval-batch 0 --steps-per-save 1000000 \
  --pipeline.model.growth.start-step 100 --pipeline.model.growth.interval 100 2>&1 | tee $OUT/atlasgs_quick.log | grep -E "Traceback|Error|seconds|anchors|psnr|peak" | head -20
