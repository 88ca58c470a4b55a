#!/usr/bin/env bash
# Speed in one call, everything alone on the GPU and back to back on the same card:
#   1. profile of atlasgs as configured now (PROFILE_ARGS: extra ns-train arguments, e.g. the seeding flags)
#   2. profile of an older package (BEFORE=.device/OLD.tgz, a `git archive` of an earlier commit), same scene
#   3. splatfacto trained alone for STEPS steps (s/1k steps, the 1.5x reference)
# Usage: bash benchmarks/device/speed_call.sh SCENE PROFILE_STEPS SPLATFACTO_STEPS   (PROFILE_TIMEOUT, SPLATFACTO_TIMEOUT: s)
set -o pipefail
scene=${1:?scene}; pstep=${2:-600}; ssteps=${3:-3000}
t0=$(date +%s); stamp() { echo "[+$(( $(date +%s) - t0 )) s] $*"; }
source benchmarks/device/setup_env.sh > /tmp/setup_env.log 2>&1; tail -1 /tmp/setup_env.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/gpu.txt
profile() {  # name [extra ns-train args]
  name=$1; shift
  timeout ${PROFILE_TIMEOUT:-170} python3 benchmarks/profile_training.py --steps $pstep --out $OUT/$name.json \
    -- atlasgs --data $scene --output-dir /tmp/prof_runs --vis tensorboard "$@" > $OUT/$name.txt 2>&1
  grep -E "Traceback|Error" -A3 $OUT/$name.txt | head -8; grep -A24 "ms/step steady" $OUT/$name.txt | head -24
}
stamp "profile (now)"; profile profile_now $PROFILE_ARGS
if [ -n "$BEFORE" ]; then
  stamp "profile of $BEFORE"
  mkdir -p /tmp/before && tar xzf $BEFORE -C /tmp/before
  python3 -m pip install -q --no-deps --no-index --no-build-isolation --target /tmp/site_before /tmp/before >/dev/null 2>&1
  PYTHONPATH=/tmp/site_before:$PYTHONPATH profile profile_before
fi
stamp "splatfacto alone, $ssteps steps"
source benchmarks/device/train_alone.sh
SCENE=$scene train_alone splatfacto splatfacto $ssteps ${SPLATFACTO_TIMEOUT:-150} 0
stamp done
