#!/usr/bin/env bash
# GPU smoke experiment: rasterizer parity, then atlasgs and splatfacto for a short schedule on one scene.
# Usage (on the GPU machine, repo root): bash benchmarks/device/smoke.sh SCENE STEPS
set -o pipefail
scene=${1:?scene}; steps=${2:-2000}
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -2 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
python3 benchmarks/rasterizer_parity.py 2>&1 | tee $OUT/parity.txt | tail -40
common="--vis tensorboard --steps-per-eval-image 1000000 --steps-per-eval-all-images 1000000 --steps-per-eval-batch 0 --output-dir /tmp/runs --max-num-iterations $steps"
python3 -m atlasgs_ns.bench.train_and_measure --out $OUT/atlasgs.json -- atlasgs --data $scene $common 2>&1 | tee $OUT/atlasgs.log | grep -vE "^\s*$|Step \(|it/s" | tail -25
python3 -m atlasgs_ns.bench.train_and_measure --out $OUT/splatfacto.json -- splatfacto --data $scene $common atlasgs-data 2>&1 | tee $OUT/splatfacto.log | tail -25
