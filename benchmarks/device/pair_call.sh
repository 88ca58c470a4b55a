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
train() {  # name out_tag [extra ns-train args before the dataparser]
  local name=$1 tag=$2; shift 2
  local args
  args=$(python3 - "$name" "$steps" "$@" <<'PY'
import shlex, sys
sys.path.insert(0, "benchmarks")
from compare_methods import ns_train_args
print(shlex.join(ns_train_args(sys.argv[1], ".device/scenes/full", int(sys.argv[2]), "/tmp/pair", sys.argv[3:])))
PY
)
  stamp "$tag, $steps steps: $args"
  timeout $(( $(left) - 5 )) python3 -m atlasgs_ns.bench.train_and_measure --out $OUT/$tag.json --train-views 8 -- $args \
    > $OUT/$tag.log 2>&1
  local rc=$?
  grep -E "Traceback|Error" -A3 $OUT/$tag.log | head -8
  grep -E "seconds_per_1k|train_seconds|test_psnr|anchors|gaussians|peak" $OUT/$tag.json 2>/dev/null
  return $rc
}
if [ "${ORDER:-splatfacto-first}" = atlasgs-first ]; then train atlasgs atlasgs; rc=$?; train splatfacto splatfacto
else train splatfacto splatfacto; train atlasgs atlasgs; rc=$?; fi
if [ $rc -ne 0 ] && [ $(left) -gt 200 ]; then
  stamp "atlasgs failed: rerun without compile_surfel_math"; train atlasgs atlasgs_eager --pipeline.model.compile-surfel-math False
fi
stamp done
