#!/usr/bin/env bash
# Everything the GPU issues need in one 10-minute call, timing-sensitive parts alone on the GPU:
#   1. profiled atlasgs run (alone): ms/step by phase, FPS, trained surfels for the parity check
#   2. splatfacto trained alone (clean time), then meshed and scored
#   3. once splatfacto's training is done: atlasgs and its ablations trained *concurrently* (separate processes;
#      their mesh scores are unaffected, their train times are contended and not reported as speed) + parity
#   4. alone again: merged-semantic-pass profile, the profile of an older package (BEFORE), merged + compiled
#      losses, rasterizer speed
# Usage: bash benchmarks/device/one_call.sh SCENE PROFILE_STEPS COMPARE_STEPS "ATLASGS_METHODS"
# Env: BEFORE=.device/OLD.tgz; PROFILE_ARGS extra ns-train args of the profiled runs.
set -o pipefail
scene=${1:?scene}; pstep=${2:-800}; csteps=${3:-3000}; variants=${4:-atlasgs atlasgs-no-2d atlasgs-no-structure}
t0=$(date +%s); stamp() { echo "[+$(( $(date +%s) - t0 )) s] $*"; }
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -1 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
profile() {  # name [extra ns-train args]
  name=$1; shift
  timeout 150 python3 benchmarks/profile_training.py --steps $pstep --out $OUT/$name.json --dump-surfels /tmp/${name}_surfels.pt \
    -- atlasgs --data $scene --output-dir /tmp/prof_runs --vis tensorboard $PROFILE_ARGS "$@" > $OUT/$name.txt 2>&1
  grep -E "Traceback|Error" -A3 $OUT/$name.txt | head -8; grep -A24 "ms/step steady" $OUT/$name.txt | head -24
}
compare() {  # method
  python3 benchmarks/compare_methods.py --scene $scene --steps $csteps --methods $1 --out /tmp/compare_$1 > /tmp/compare_$1.out 2>&1
  cp /tmp/compare_$1/table.md $OUT/table_$1.md 2>/dev/null; cp /tmp/compare_$1/results.json $OUT/results_$1.json 2>/dev/null
  for f in /tmp/compare_$1/*.log; do grep -iE "Traceback|Error" -A4 $f | head -10; done
}
[ -n "$SKIP_PROFILE" ] || { stamp profile; profile profile; }
stamp "splatfacto alone"; compare splatfacto & sf=$!
for i in $(seq 1 200); do [ -f /tmp/compare_splatfacto/splatfacto.train.json ] && break; kill -0 $sf 2>/dev/null || break; sleep 2; done
stamp "atlasgs variants concurrently: $variants"
pids=""; for m in $variants; do compare $m & pids="$pids $!"; done
surf=""; [ -f /tmp/profile_surfels.pt ] && surf="--surfels /tmp/profile_surfels.pt"
timeout 150 python3 benchmarks/rasterizer_parity.py $surf > $OUT/parity.txt 2>&1; grep -E "FAIL|PARITY|Error" $OUT/parity.txt | head -5
wait $sf $pids
cat $OUT/table_*.md 2>/dev/null | sort -u
tar czf $OUT/logs.tgz -C /tmp $(cd /tmp && ls -d compare_*/*.log compare_*/*.json 2>/dev/null)
stamp "merged profile"; profile profile_merged --pipeline.model.semantic-pass merged
if [ -n "$BEFORE" ]; then
  stamp "profile of $BEFORE"
  mkdir -p /tmp/before && tar xzf $BEFORE -C /tmp/before
  python3 -m pip install -q --no-deps --no-index --no-build-isolation --target /tmp/site_before /tmp/before >/dev/null 2>&1
  PYTHONPATH=/tmp/site_before:$PYTHONPATH profile profile_before
fi
stamp "merged + compiled losses profile"; profile profile_compiled --pipeline.model.semantic-pass merged --pipeline.model.losses.compile True
stamp speed; timeout 60 python3 benchmarks/rasterizer_speed.py --repeats 3 > $OUT/speed.txt 2>&1; tail -8 $OUT/speed.txt
tar czf /tmp/all.tgz -C $OUT . && mv /tmp/all.tgz $OUT/all.tgz  # one file holds everything (only 8 come back)
stamp done
