#!/usr/bin/env bash
# GPU experiment on the full synthetic scene: rasterizer parity, then the methods trained for STEPS
# steps each, meshed with the same exporter (torch TSDF) and scored with the same evaluator.
# Usage (GPU machine, repo root): bash benchmarks/device/full_compare.sh SCENE STEPS [METHOD ...]
# Brings back (at most 8 files): gpu.txt parity.txt table.md results.json logs.tgz
set -o pipefail
scene=${1:?scene}; steps=${2:-3000}; shift 2; methods=${*:-atlasgs splatfacto}
source benchmarks/device/setup_env.sh 2>&1 | tail -2
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
[ -n "$SKIP_PARITY" ] || timeout 150 python3 benchmarks/rasterizer_parity.py ${PARITY_ARGS} 2>&1 | tee $OUT/parity.txt | tail -30
mkdir -p /tmp/compare
python3 benchmarks/compare_methods.py --scene $scene --steps $steps --methods $methods --out /tmp/compare 2>&1 | tail -20
cp /tmp/compare/table.md /tmp/compare/results.json $OUT/ 2>/dev/null
for f in /tmp/compare/*.log; do echo "== $f"; grep -iE "error|Traceback|exception" -A3 $f | head -20; done
tar czf $OUT/logs.tgz -C /tmp/compare $(cd /tmp/compare && ls *.log *.json 2>/dev/null)
