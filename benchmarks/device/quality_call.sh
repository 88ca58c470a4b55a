#!/usr/bin/env bash
# Mesh quality in one 10-minute call: the ALONE methods trained one at a time (clean times), then the atlasgs variants trained
# concurrently (separate processes; scores valid, train times contended), each exported with the same exporter
# and scored with the same evaluator (benchmarks/compare_methods.py), with a few test/train renders.
# Usage: bash benchmarks/device/quality_call.sh SCENE STEPS "ATLASGS_METHODS" [DEADLINE_S]
# Every compare is cut at DEADLINE_S (default 540) from the start so that what finished still comes back.
# Env: ALONE="splatfacto atlasgs" methods trained alone first (default splatfacto); CONCURRENT=1 starts them together
# with the variants (no clean times).
set -o pipefail
scene=${1:?scene}; steps=${2:-3000}; variants=${3:-atlasgs atlasgs-seeded}; deadline=${4:-540}
t0=$(date +%s); stamp() { echo "[+$(( $(date +%s) - t0 )) s] $*"; }
left() { echo $(( deadline - ($(date +%s) - t0) )); }
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -1 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
compare() {  # method
  timeout $(left) python3 benchmarks/compare_methods.py --scene $scene --steps $steps --methods $1 --out /tmp/compare_$1 \
    > /tmp/compare_$1.out 2>&1
  # at most 8 files come back: one table for all methods, the rest goes into all.tgz
  tail -n +3 /tmp/compare_$1/table.md >> $OUT/tables.md 2>/dev/null
  for f in /tmp/compare_$1/*.log; do grep -iE "Traceback|Error" -A4 $f | head -10; done
}
# ALONE (default "splatfacto"): methods trained one after another, each alone on the GPU (clean train times; the
# next one starts when the previous training ends, so an export may overlap the next training)
alone=${ALONE-splatfacto}; pids=""
for m in $alone; do
  stamp "$m alone"; compare $m & p=$!; pids="$pids $p"
  [ -n "$CONCURRENT" ] || for i in $(seq 1 300); do
    [ -f /tmp/compare_$m/$m.train.json ] && break; kill -0 $p 2>/dev/null || break; sleep 2
  done
done
stamp "atlasgs variants concurrently: $variants"
for m in $variants; do compare $m & pids="$pids $!"; done
wait $pids
stamp "all finished"
head -2 $(ls /tmp/compare_*/table.md 2>/dev/null | head -1) 2>/dev/null; cat $OUT/tables.md 2>/dev/null
tar czf /tmp/all.tgz -C /tmp $(cd /tmp && ls -d compare_*/*.log compare_*/*.json compare_*/*_renders 2>/dev/null) \
  && mv /tmp/all.tgz $OUT/all.tgz
stamp done
