#!/usr/bin/env bash
# splatfacto and atlasgs trained one after the other, each alone on the GPU, for the same STEPS (atlasgs with
# the paper's schedule scaled to STEPS) in one call: s / 1k steps, anchors / Gaussians, peak memory, test PSNR.
# If the atlasgs run fails (e.g. torch.compile on this machine), it is rerun once with compile_surfel_math off
# in the time left (if 200 s remain). No export. ORDER=atlasgs-first trains atlasgs first (default: splatfacto).
# Usage: bash benchmarks/device/pair_call.sh STEPS [TIMEOUT_S]
set -o pipefail
steps=${1:?steps}; limit=${2:-580}
t0=$(date +%s); stamp() { echo "[+$(( $(date +%s) - t0 )) s] $*"; }
left() { echo $(( limit - ($(date +%s) - t0) )); }
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -1 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
source benchmarks/device/train_alone.sh
train() { stamp "$2"; train_alone $1 $2 $steps $(( $(left) - 5 )) 8 "${@:3}"; }  # name tag [extra ns-train args]
if [ "${ORDER:-splatfacto-first}" = atlasgs-first ]; then train atlasgs atlasgs; rc=$?; train splatfacto splatfacto
else train splatfacto splatfacto; train atlasgs atlasgs; rc=$?; fi
if [ $rc -ne 0 ] && [ $(left) -gt 200 ]; then
  stamp "atlasgs failed: rerun without compile_surfel_math"; train atlasgs atlasgs_eager --pipeline.model.compile-surfel-math False
fi
stamp done
