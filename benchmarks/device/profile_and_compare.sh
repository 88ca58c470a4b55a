#!/usr/bin/env bash
# One GPU call: a profiled atlasgs run, each method trained/meshed/scored, parity (full + trained surfels),
# rasterizer speed, and optionally the same profile of an older version of the package (before/after).
# Every step has its own timeout so one failure cannot eat the call; results come back as they are written.
# Usage (GPU machine, repo root): bash benchmarks/device/profile_and_compare.sh SCENE PROFILE_STEPS COMPARE_STEPS [METHOD ...]
# Env: SKIP_PARITY=1 SKIP_SPEED=1 SKIP_PROFILE=1; MERGED=1 also profiles --pipeline.model.semantic-pass merged; PROFILE_ARGS="..." extra ns-train args of the profiled runs;
#      BEFORE=.device/OLD.tgz (git archive of an older package) profiles that version too, last.
# Brings back: gpu.txt profile.txt profile.json table_METHOD.md parity.txt speed.txt profile_before.txt logs.tgz
set -o pipefail
scene=${1:?scene}; pstep=${2:-800}; csteps=${3:-3000}; shift 3; methods=${*:-atlasgs splatfacto}
t0=$(date +%s); stamp() { echo "[+$(( $(date +%s) - t0 )) s] $*"; }
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -2 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
profile() {  # name [extra ns-train args]
  name=$1; shift
  timeout 200 python3 benchmarks/profile_training.py --steps $pstep --out $OUT/$name.json --dump-surfels /tmp/${name}_surfels.pt \
    -- atlasgs --data $scene --output-dir /tmp/prof_runs --vis tensorboard $PROFILE_ARGS "$@" > $OUT/$name.txt 2>&1
  grep -E "Traceback|Error" -A3 $OUT/$name.txt | head; grep -A30 "ms/step steady" $OUT/$name.txt | head -30
}
[ -n "$SKIP_PROFILE" ] || { stamp profile; profile profile; }
for m in $methods; do
  stamp "compare $m"
  python3 benchmarks/compare_methods.py --scene $scene --steps $csteps --methods $m --out /tmp/compare_$m 2>&1 | tail -3
  cp /tmp/compare_$m/table.md $OUT/table_$m.md 2>/dev/null
  for f in /tmp/compare_$m/*.log; do grep -iE "Traceback|Error" -A4 $f | head -12; done
  tar czf $OUT/logs.tgz -C /tmp $(cd /tmp && ls -d compare_*/*.log compare_*/*.json 2>/dev/null)
done
if [ -z "$SKIP_PARITY" ]; then
  stamp parity
  surf=""; [ -f /tmp/profile_surfels.pt ] && surf="--surfels /tmp/profile_surfels.pt"
  timeout 150 python3 benchmarks/rasterizer_parity.py $surf > $OUT/parity.txt 2>&1; grep -E "FAIL|PARITY|Error" $OUT/parity.txt | head
fi
if [ -n "$MERGED" ]; then stamp "profile merged semantic pass"; profile profile_merged --pipeline.model.semantic-pass merged; fi
if [ -n "$BEFORE" ]; then
  stamp "profile of $BEFORE"
  mkdir -p /tmp/before && tar xzf $BEFORE -C /tmp/before
  python3 -m pip install -q --no-deps --no-index --no-build-isolation --target /tmp/site_before /tmp/before >/dev/null 2>&1
  PYTHONPATH=/tmp/site_before:$PYTHONPATH profile profile_before
fi
if [ -z "$SKIP_SPEED" ]; then
  stamp speed
  timeout 100 python3 benchmarks/rasterizer_speed.py --repeats 3 > $OUT/speed.txt 2>&1; tail -12 $OUT/speed.txt
fi
stamp done
