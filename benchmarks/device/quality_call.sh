#!/usr/bin/env bash
# Mesh quality in one 10-minute call: splatfacto trained alone (clean time), then the atlasgs variants trained
# concurrently (separate processes; scores valid, train times contended), each exported with the same exporter
# and scored with the same evaluator (benchmarks/compare_methods.py), with a few test/train renders.
# Usage: bash benchmarks/device/quality_call.sh SCENE STEPS "ATLASGS_METHODS" [DEADLINE_S]
# Every compare is cut at DEADLINE_S (default 540) from the start so that what finished still comes back.
# Env: CONCURRENT=1 starts splatfacto together with the variants (no clean splatfacto time).
set -o pipefail
scene=${1:?scene}; steps=${2:-3000}; variants=${3:-atlasgs atlasgs-unseeded}; deadline=${4:-540}
t0=$(date +%s); stamp() { echo "[+$(( $(date +%s) - t0 )) s] $*"; }
left() { echo $(( deadline - ($(date +%s) - t0) )); }
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -1 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
compare() {  # method
  timeout $(left) python3 benchmarks/compare_methods.py --scene $scene --steps $steps --methods $1 --out /tmp/compare_$1 \
    > /tmp/compare_$1.out 2>&1
  cp /tmp/compare_$1/table.md $OUT/table_$1.md 2>/dev/null; cp /tmp/compare_$1/*.train.json /tmp/compare_$1/*.metrics.json $OUT/ 2>/dev/null
  for f in /tmp/compare_$1/*.log; do grep -iE "Traceback|Error" -A4 $f | head -10; done
}
stamp "splatfacto alone"; compare splatfacto & sf=$!
# CONCURRENT=1: no clean splatfacto time (everything starts at once; for a short device budget)
[ -n "$CONCURRENT" ] || for i in $(seq 1 200); do
  [ -f /tmp/compare_splatfacto/splatfacto.train.json ] && break; kill -0 $sf 2>/dev/null || break; sleep 2
done
stamp "atlasgs variants concurrently: $variants"
pids=""; for m in $variants; do compare $m & pids="$pids $!"; done
wait $sf $pids
stamp "all finished"
cat $OUT/table_*.md 2>/dev/null | sort -u
tar czf /tmp/all.tgz -C /tmp $(cd /tmp && ls -d compare_*/*.log compare_*/*.json compare_*/*_renders 2>/dev/null) \
  && mv /tmp/all.tgz $OUT/all.tgz
stamp done
