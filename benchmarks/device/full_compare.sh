#!/usr/bin/env bash
# GPU experiment on the full synthetic scene: rasterizer parity, then each method trained for STEPS
# steps, meshed with the same exporter (torch TSDF) and scored with the same evaluator.
# Usage (GPU machine, repo root): bash benchmarks/device/full_compare.sh SCENE STEPS [METHOD ...]
# Brings back: gpu.txt parity.txt table_METHOD.md (one per method, written as each finishes) logs.tgz
set -o pipefail
scene=${1:?scene}; steps=${2:-3000}; shift 2; methods=${*:-atlasgs splatfacto}
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -2 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
[ -n "$SKIP_PARITY" ] || timeout 150 python3 benchmarks/rasterizer_parity.py ${PARITY_ARGS} 2>&1 | tee $OUT/parity.txt | tail -30
for m in $methods; do
  python3 benchmarks/compare_methods.py --scene $scene --steps $steps --methods $m --out /tmp/compare_$m 2>&1 | tail -4
  cp /tmp/compare_$m/table.md $OUT/table_$m.md 2>/dev/null
  for f in /tmp/compare_$m/*.log; do grep -iE "Traceback|Error" -A4 $f | head -12; done
  tar czf $OUT/logs.tgz -C /tmp $(cd /tmp && ls -d compare_*/*.log compare_*/*.json 2>/dev/null)
done
