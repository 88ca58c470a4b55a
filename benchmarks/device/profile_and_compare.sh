#!/usr/bin/env bash
# One GPU call: parity (full + trained surfels), rasterizer speed, a profiled atlasgs run, then each method
# trained, meshed and scored. Every step has its own timeout so one failure cannot eat the call.
# Usage (GPU machine, repo root): bash benchmarks/device/profile_and_compare.sh SCENE PROFILE_STEPS COMPARE_STEPS [METHOD ...]
# Env: SKIP_PARITY=1, SKIP_SPEED=1, SKIP_PROFILE=1, PROFILE_ARGS="..." (extra ns-train args for the profiled run)
# Brings back: gpu.txt parity.txt speed.txt profile.txt profile.json table_METHOD.md logs.tgz
set -o pipefail
scene=${1:?scene}; pstep=${2:-1600}; csteps=${3:-3000}; shift 3; methods=${*:-atlasgs splatfacto}
t0=$(date +%s); stamp() { echo "[+$(( $(date +%s) - t0 )) s] $*"; }
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -2 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
if [ -z "$SKIP_PROFILE" ]; then
  stamp profile
  timeout 200 python3 benchmarks/profile_training.py --steps $pstep --out $OUT/profile.json --dump-surfels /tmp/trained_surfels.pt \
    -- atlasgs --data $scene --output-dir /tmp/prof_runs --vis tensorboard $PROFILE_ARGS > $OUT/profile.txt 2>&1
  grep -E "Traceback|Error" -A3 $OUT/profile.txt | head; grep -A40 "ms/step steady" $OUT/profile.txt | head -60
fi
if [ -z "$SKIP_PARITY" ]; then
  stamp parity
  surf=""; [ -f /tmp/trained_surfels.pt ] && surf="--surfels /tmp/trained_surfels.pt"
  timeout 150 python3 benchmarks/rasterizer_parity.py $surf > $OUT/parity.txt 2>&1; grep -E "FAIL|PARITY|Error" $OUT/parity.txt | head
fi
if [ -z "$SKIP_SPEED" ]; then
  stamp speed
  timeout 100 python3 benchmarks/rasterizer_speed.py --repeats 3 > $OUT/speed.txt 2>&1; tail -12 $OUT/speed.txt
fi
for m in $methods; do
  stamp "compare $m"
  python3 benchmarks/compare_methods.py --scene $scene --steps $csteps --methods $m --out /tmp/compare_$m 2>&1 | tail -3
  cp /tmp/compare_$m/table.md $OUT/table_$m.md 2>/dev/null
  for f in /tmp/compare_$m/*.log; do grep -iE "Traceback|Error" -A4 $f | head -12; done
  tar czf $OUT/logs.tgz -C /tmp $(cd /tmp && ls -d compare_*/*.log compare_*/*.json 2>/dev/null)
done
stamp done
