#!/usr/bin/env bash
# One driver for every GPU call of the benchmarks: one shared setup step, then a subcommand.
#   bash benchmarks/device/gpu.sh [--dry-run] SUBCOMMAND ARGS...
# Run it on the GPU machine from the repository root; results go to $OUT. `help` lists the subcommands, and
# --dry-run (or GPU_DRY_RUN=1) prints every command a call would run, in order, without a GPU, setup or training.
set -o pipefail

usage() {
  cat <<'EOF'
usage: bash benchmarks/device/gpu.sh [--dry-run] SUBCOMMAND ARGS...

  setup                                      the shared setup step alone (every other subcommand runs it first)
  smoke SCENE [STEPS=2000]                   rasterizer parity, then atlasgs and splatfacto for STEPS steps
  quick SCENE [STEPS=300]                    quick parity and a few hundred atlasgs steps (s / 1k steps, memory)
  compare SCENE [STEPS=3000] [METHOD...]     each method (default: atlasgs splatfacto) trained, meshed, scored;
                                             one table_METHOD.md each. Env: SKIP_PARITY=1, PARITY_ARGS
  quality SCENE [STEPS=3000] ["VARIANTS"] [DEADLINE_S=540]
                                             ALONE methods (default splatfacto) trained one at a time (clean times),
                                             then VARIANTS (default "atlasgs atlasgs-seeded") concurrently; each
                                             exported and scored, cut at DEADLINE_S; tables.md and all.tgz.
                                             Env: ALONE="...", CONCURRENT=1 (ALONE together with the variants),
                                             KEEP="METHOD..." (their checkpoints, no optimiser state: checkpoints.tgz)
  pair STEPS [TIMEOUT_S=580]                 METHODS (default "splatfacto atlasgs") one after the other, each alone,
                                             same steps; one JSON and log per method. Env: EXPORT="METHOD..." (those
                                             runs then exported with the defaults, timed, and scored: METHOD.export.*)
  seeds STEPS ["SEEDS"=42 1 2 3 4] [VOXEL=0.02]
                                             the atlasgs preset at every seed at once on $SCENE, each exported
                                             (VOXEL, no structure step) and scored; seeds_table.md, seeds.tgz
  long METHOD STEPS [TIMEOUT_S=560]          one method alone for the longest schedule a call allows, no export
  speed SCENE [PROFILE_STEPS=600] [SPLATFACTO_STEPS=3000]
                                             profile of the preset (PROFILE_ARGS), of an older package (BEFORE=TGZ),
                                             then splatfacto alone. Env: PROFILE_TIMEOUT=170, SPLATFACTO_TIMEOUT=150
  ab SCENE [PROFILE_STEPS=600] [TIMEOUT_A_S=110] [TIMEOUT_B_S=TIMEOUT_A_S]
                                             same-call profile A/B of ns-train flags FLAG_A and FLAG_B (env)
  one-call SCENE [PROFILE_STEPS=800] [COMPARE_STEPS=3000] ["VARIANTS"]
                                             profile alone, splatfacto alone, the atlasgs VARIANTS (default
                                             "atlasgs atlasgs-no-2d atlasgs-no-structure") concurrently with parity,
                                             then separate-pass / BEFORE / eager profiles and the rasterizer speed.
                                             Env: BEFORE=TGZ, PROFILE_ARGS, SKIP_PROFILE=1
  urban SCENE [STEPS=3000] [TIMEOUT_S=560]   METHODS (default "atlasgs-urban splatfacto atlasgs-urban-no-structure")
                                             of benchmarks/urban_benchmark.py one after another on an urban scene:
                                             trained, exported at the scene's scale, scored at the urban scale
                                             (25 cm), ground and facade directions; results.json and table.md.
                                             Env: KEEP="METHOD..." (as for quality), CONCURRENT=1 (the
                                             methods all at once: contended times, about half the call)
  counts SCENE [STEPS=1000] [TIMEOUT_S=300]  kernel launches and host syncs per steady step, per phase, compiled and
                                             eager (benchmarks/step_proxy.py on the GPU preset: the CUDA runtime's
                                             calls, the schedule scaled to STEPS); counts.tgz
  help                                       this text

METHOD and VARIANTS are benchmarks/compare_methods.py names; SCENE a scene folder (e.g. .device/scenes/full);
`pair` and `long` train on $SCENE (default .device/scenes/full). Every subcommand writes gpu.txt (the card).
EOF
}

# ------------------------------------------------------------------------------------------- shared helpers
t0=$(date +%s)
stamp() { echo "[+$(( $(date +%s) - t0 )) s] $*"; }
left() { echo $(( $1 - ($(date +%s) - t0) )); }  # seconds left of a budget of $1 s from the start

dry_run=${GPU_DRY_RUN:-}
if [ "$1" = "--dry-run" ]; then dry_run=1; shift; fi
if [ -n "$dry_run" ]; then
  # Every command that needs the GPU machine prints itself (to the terminal, past any redirection) instead.
  exec 3>&1
  _say() { echo "[dry-run] $*" >&3; }
  python3() { _say python3 "$@"; }
  nvidia-smi() { _say nvidia-smi "$@"; }
  tar() { _say tar "$@"; }
  mv() { _say mv "$@"; }
  timeout() { local limit=$1; shift; _say "timeout $limit:"; "$@"; }
  sleep() { :; }
fi

setup() {
  # Installs the carried wheels and this package into /tmp/site and restores gsplat's prebuilt CUDA extension
  # (the machine has torch, not nerfstudio; README.md of this folder says what to carry).
  if [ -n "$dry_run" ]; then _say "setup: pip install .device/wheels/*.whl and . into /tmp/site, gsplat extension"; return 0; fi
  command python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .device/wheels/*.whl || return 1
  command python3 -m pip install -q --no-deps --no-index --no-build-isolation --target /tmp/site . >/dev/null 2>&1 \
    || command python3 -m pip install --no-deps --no-index --no-build-isolation --target /tmp/site . || return 1
  export PYTHONPATH=/tmp/site
  local ext=$HOME/.cache/torch_extensions/py312_cu130
  mkdir -p "$ext" && command tar xzf .device/gsplat-1.4.0-build-py312-cu130-sm90.tgz -C "$ext" || return 1
  find /tmp/site/gsplat/cuda/csrc -type f -exec touch -d 2000-01-01 {} + || return 1
  export MAX_JOBS=16 TORCH_CUDA_ARCH_LIST=9.0 PYTHONUNBUFFERED=1
  command python3 -c "import gsplat, torch; from gsplat.cuda._backend import _C; print('gsplat', gsplat.__version__, 'torch', torch.__version__, torch.cuda.get_device_name())"
}

gpu_info() { nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"; }

errors_of() { grep -aiE "Traceback|Error" -A4 "$@" 2>/dev/null | head -12; }

parity() {  # TIMEOUT_S [rasterizer_parity.py args]: into $OUT/parity.txt
  local limit=$1; shift
  timeout "$limit" python3 benchmarks/rasterizer_parity.py "$@" > "$OUT/parity.txt" 2>&1
  grep -E "FAIL|PARITY|Error" "$OUT/parity.txt" | head -5; tail -25 "$OUT/parity.txt"
}

profile() {  # NAME TIMEOUT_S SCENE PROFILE_STEPS [profile_training.py options] -- [extra ns-train args]
  local name=$1 limit=$2 scene=$3 steps=$4; shift 4
  local options=()
  while [ $# -gt 0 ] && [ "$1" != "--" ]; do options+=("$1"); shift; done
  [ "$1" = "--" ] && shift
  timeout "$limit" python3 benchmarks/profile_training.py --steps "$steps" "${options[@]}" --out "$OUT/$name.json" \
    -- atlasgs --data "$scene" --output-dir /tmp/prof_runs --vis tensorboard "$@" > "$OUT/$name.txt" 2>&1
  grep -E "Traceback|Error" -A3 "$OUT/$name.txt" | head -8; grep -A24 "ms/step steady" "$OUT/$name.txt" | head -24
}

install_before() {  # BEFORE (a `git archive` .tgz of an older commit) -> /tmp/site_before
  mkdir -p /tmp/before && tar xzf "$BEFORE" -C /tmp/before
  python3 -m pip install -q --no-deps --no-index --no-build-isolation --target /tmp/site_before /tmp/before >/dev/null 2>&1
}

compare() {  # METHOD SCENE STEPS [TIMEOUT_S]: train, export, evaluate into /tmp/compare_METHOD
  local method=$1 scene=$2 steps=$3 limit=${4:-100000}
  timeout "$limit" python3 benchmarks/compare_methods.py --scene "$scene" --steps "$steps" --methods "$method" \
    --out "/tmp/compare_$method" > "/tmp/compare_$method.out" 2>&1
  errors_of /tmp/compare_$method/*.log
}

wait_for_training() {  # METHOD PID [TRIES=300]: until METHOD's training result exists (its export may still run),
  # PID ends or TRIES checks 2 s apart have passed
  local i; for i in $(seq 1 "${3:-300}"); do
    [ -f "/tmp/compare_$1/$1.train.json" ] && return 0; kill -0 "$2" 2>/dev/null || return 0; sleep 2
  done
}

pack_compare_results() {  # [what to include] -> $OUT/FILE.tgz (only 8 files come back from a call)
  local file=$1; shift
  # shellcheck disable=SC2068  # the patterns are globbed inside /tmp
  tar czf "/tmp/$file" -C /tmp $(cd /tmp && ls -d $@ 2>/dev/null) && mv "/tmp/$file" "$OUT/$file"
}

train_alone() {  # METHOD TAG STEPS TIMEOUT_S TRAIN_VIEWS [extra ns-train args]: $OUT/TAG.json and TAG.log
  # one benchmark method (its compare_methods.py flags, the paper schedule scaled to STEPS, no evaluation during
  # training) through train_and_measure; prints errors and the headline figures, returns the training's status
  local name=$1 tag=$2 steps=$3 limit=$4 views=$5; shift 5
  local args
  args=$(command python3 - "${SCENE:-.device/scenes/full}" "$name" "$steps" "$tag" "$@" <<'PY'
import shlex, sys
sys.path.insert(0, "benchmarks")
from compare_methods import ns_train_args
scene, name, steps, tag, extra = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5:]
print(shlex.join(ns_train_args(name, scene, steps, f"/tmp/runs_{tag}", extra)))
PY
) || return 1
  echo "$tag, $steps steps: $args"
  # shellcheck disable=SC2086  # $args is a shlex-joined argument list without spaces inside arguments
  timeout "$limit" python3 -m atlasgs_ns.bench.train_and_measure --out "$OUT/$tag.json" --train-views "$views" -- $args \
    > "$OUT/$tag.log" 2>&1
  local rc=$?
  grep -E "Traceback|Error" -A3 "$OUT/$tag.log" | head -8
  grep -E "seconds_per_1k|train_seconds|test_psnr|anchors|gaussians|peak|render_fps|render_ms" "$OUT/$tag.json" 2>/dev/null
  return $rc
}

no_eval="--vis tensorboard --steps-per-eval-image 1000000 --steps-per-eval-all-images 1000000 --steps-per-eval-batch 0"

# ------------------------------------------------------------------------------------------- subcommands
cmd_setup() { gpu_info; }

cmd_smoke() {
  local scene=${1:?scene} steps=${2:-2000}
  gpu_info; parity 600
  local common="$no_eval --output-dir /tmp/runs --max-num-iterations $steps"
  # shellcheck disable=SC2086
  python3 -m atlasgs_ns.bench.train_and_measure --out "$OUT/atlasgs.json" -- atlasgs --data "$scene" $common \
    > "$OUT/atlasgs.log" 2>&1; grep -vE "^\s*$|Step \(|it/s" "$OUT/atlasgs.log" | tail -25
  # shellcheck disable=SC2086
  python3 -m atlasgs_ns.bench.train_and_measure --out "$OUT/splatfacto.json" -- splatfacto --data "$scene" $common \
    atlasgs-data > "$OUT/splatfacto.log" 2>&1; tail -25 "$OUT/splatfacto.log"
}

cmd_quick() {
  local scene=${1:?scene} steps=${2:-300}
  gpu_info; parity 70 --quick
  # shellcheck disable=SC2086
  timeout 150 python3 -m atlasgs_ns.bench.train_and_measure --out "$OUT/atlasgs_quick.json" -- atlasgs --data "$scene" \
    --max-num-iterations "$steps" --output-dir /tmp/runs $no_eval --steps-per-save 1000000 \
    --pipeline.model.growth.start-step 100 --pipeline.model.growth.interval 100 > "$OUT/atlasgs_quick.log" 2>&1
  grep -E "Traceback|Error|seconds|anchors|psnr|peak" "$OUT/atlasgs_quick.log" | head -20
}

cmd_compare() {
  local scene=${1:?scene} steps=${2:-3000}; shift; [ $# -gt 0 ] && shift
  local methods=${*:-atlasgs splatfacto} m
  gpu_info
  # shellcheck disable=SC2086
  [ -n "$SKIP_PARITY" ] || parity 150 $PARITY_ARGS
  for m in $methods; do
    compare "$m" "$scene" "$steps"; tail -4 "/tmp/compare_$m.out"
    cp "/tmp/compare_$m/table.md" "$OUT/table_$m.md" 2>/dev/null
    pack_compare_results logs.tgz 'compare_*/*.log' 'compare_*/*.json' 'compare_*/*_mesh/*.json'
  done
}

cmd_quality() {
  local scene=${1:?scene} steps=${2:-3000} variants=${3:-atlasgs atlasgs-seeded} deadline=${4:-540}
  local m p pids=""
  gpu_info
  quality_one() {  # at most 8 files come back: one table for all methods, the rest goes into all.tgz
    compare "$1" "$scene" "$steps" "$(left "$deadline")"
    tail -n +3 "/tmp/compare_$1/table.md" >> "$OUT/tables.md" 2>/dev/null
  }
  for m in ${ALONE-splatfacto}; do  # one after another, each training alone (an export may overlap the next)
    stamp "$m alone"; quality_one "$m" & p=$!; pids="$pids $p"
    [ -n "$CONCURRENT" ] || wait_for_training "$m" "$p"
  done
  stamp "atlasgs variants concurrently: $variants"
  for m in $variants; do quality_one "$m" & pids="$pids $!"; done
  # shellcheck disable=SC2086
  wait $pids
  stamp "all finished"
  head -2 "$(ls /tmp/compare_*/table.md 2>/dev/null | head -1)" 2>/dev/null; cat "$OUT/tables.md" 2>/dev/null
  pack_compare_results all.tgz 'compare_*/*.log' 'compare_*/*.json' 'compare_*/*_mesh/*.json' 'compare_*/*_renders'
  # shellcheck disable=SC2086  # KEEP: methods whose checkpoints (no optimiser state) come back for a re-export
  [ -z "$KEEP" ] || python3 benchmarks/device/keep_checkpoints.py /tmp/runs "$OUT/checkpoints.tgz" $KEEP
}

cmd_pair() {
  local steps=${1:?steps} limit=${2:-580} method
  gpu_info
  for method in ${METHODS:-splatfacto atlasgs}; do  # each gets the time left: a slow call cuts off the last one
    stamp "$method"; train_alone "$method" "$method" "$steps" $(( $(left "$limit") - 5 )) 8 || stamp "$method: exit status $?"
  done
  for method in $EXPORT; do  # the export with its defaults (structure included), timed, then scored
    export_and_score "$method" "$(run_dir_of "$OUT/$method.json")/config.yml" "$OUT/$method.export" "$(left "$limit")"
  done
  for log in "$OUT"/*.log; do  # the trainer's last step-rate line of each run (a cut-off run has no JSON)
    [ -f "$log" ] && echo "$(basename "$log"): $(grep -aE "^ *[0-9]+ +\(.*ms" "$log" | tail -1 | tr -s ' ')"
  done
}

run_dir_of() {  # train_and_measure JSON -> the run's output folder
  command python3 -c "import json, sys; print(json.load(open(sys.argv[1]))['output_dir'])" "$1" 2>/dev/null
}

export_and_score() {  # METHOD CONFIG PREFIX TIMEOUT_S [export args]: PREFIX.log (export), PREFIX.metrics.json, timed
  local method=$1 config=$2 prefix=$3 limit=$4; shift 4
  local started=$(date +%s)
  timeout "$limit" python3 -m atlasgs_ns.export --load-config "$config" --output-dir "/tmp/mesh_$(basename "$prefix")" \
    --backend torch --overwrite True "$@" > "$prefix.log" 2>&1
  local rc=$?
  stamp "$method export: exit status $rc, $(( $(date +%s) - started )) s"
  grep -aE "Fused mesh|Structure step|Wrote|seconds|Traceback|Error" "$prefix.log" | tail -8
  [ $rc -eq 0 ] || return $rc
  timeout 120 python3 -m atlasgs_ns.eval.eval_mesh --pred "/tmp/mesh_$(basename "$prefix")/mesh.ply" \
    --scene "${SCENE:-.device/scenes/full}" --output "$prefix.metrics.json" --overwrite --backend torch > "$prefix.eval.log" 2>&1
  grep -oE '"(F1|CD|Acc|Comp)": [0-9.]+' "$prefix.metrics.json" 2>/dev/null | tr '\n' ' '; echo
}

cmd_seeds() {  # the preset at several seeds at once (concurrent: valid scores, contended times)
  local steps=${1:?steps} seeds=${2:-42 1 2 3 4} voxel=${3:-0.02} s pids=""
  local scene=${SCENE:-.device/scenes/full}
  gpu_info
  for s in $seeds; do
    ( train_alone atlasgs "seed_$s" "$steps" "$(left 420)" 8 --machine.seed "$s" > /dev/null
      export_and_score atlasgs "$(run_dir_of "$OUT/seed_$s.json")/config.yml" "/tmp/seed_$s.export" 150 \
        --voxel-size "$voxel" --semantic-mesh False ) & pids="$pids $!"
    sleep 2
  done
  # shellcheck disable=SC2086
  wait $pids
  command python3 benchmarks/device/seeds_table.py "$OUT" /tmp $seeds | tee "$OUT/seeds_table.md"
  mv /tmp/seed_*.export.* "$OUT/" 2>/dev/null
  tar czf /tmp/seeds.tgz -C "$OUT" $(cd "$OUT" && ls seed_* 2>/dev/null) && rm -f "$OUT"/seed_* && mv /tmp/seeds.tgz "$OUT/"
}

cmd_long() {
  local method=${1:?method} steps=${2:?steps} limit=${3:-560}
  gpu_info
  stamp "$method alone"
  train_alone "$method" "$method.$steps" "$steps" "$(left "$limit")" 8
  cat "$OUT/$method.$steps.json" 2>/dev/null
}

cmd_speed() {
  local scene=${1:?scene} pstep=${2:-600} ssteps=${3:-3000}
  gpu_info
  stamp "profile (now)"
  # shellcheck disable=SC2086
  profile profile_now "${PROFILE_TIMEOUT:-170}" "$scene" "$pstep" -- $PROFILE_ARGS
  if [ -n "$BEFORE" ]; then
    stamp "profile of $BEFORE"; install_before
    PYTHONPATH=/tmp/site_before:$PYTHONPATH profile profile_before "${PROFILE_TIMEOUT:-170}" "$scene" "$pstep" --
  fi
  stamp "splatfacto alone, $ssteps steps"
  SCENE=$scene train_alone splatfacto splatfacto "$ssteps" "${SPLATFACTO_TIMEOUT:-150}" 0
}

cmd_ab() {
  local scene=${1:?scene} pstep=${2:-600} limit_a=${3:-110}; local limit_b=${4:-$limit_a} side flags limit
  gpu_info
  for side in A B; do
    flags=FLAG_$side; limit=limit_${side,,}; stamp "profile $side: ${!flags}"
    # shellcheck disable=SC2086
    profile "profile_$side" "${!limit}" "$scene" "$pstep" --phase-steps 60 --count-steps 0 --profiler-steps 0 \
      --fps-frames 30 -- ${!flags}
  done
}

cmd_one_call() {
  local scene=${1:?scene} pstep=${2:-800} csteps=${3:-3000} variants=${4:-atlasgs atlasgs-no-2d atlasgs-no-structure}
  local sf m pids="" surf=()
  gpu_info
  one_profile() {  # NAME [extra ns-train args]: with the trained surfels for the parity check
    local name=$1; shift
    # shellcheck disable=SC2086
    profile "$name" 150 "$scene" "$pstep" --dump-surfels "/tmp/${name}_surfels.pt" -- $PROFILE_ARGS "$@"
  }
  one_compare() {
    compare "$1" "$scene" "$csteps"
    cp "/tmp/compare_$1/table.md" "$OUT/table_$1.md" 2>/dev/null; cp "/tmp/compare_$1/results.json" "$OUT/results_$1.json" 2>/dev/null
  }
  [ -n "$SKIP_PROFILE" ] || { stamp profile; one_profile profile; }
  stamp "splatfacto alone"; one_compare splatfacto & sf=$!
  wait_for_training splatfacto "$sf" 200
  stamp "atlasgs variants concurrently: $variants"
  for m in $variants; do one_compare "$m" & pids="$pids $!"; done
  [ -f /tmp/profile_surfels.pt ] && surf=(--surfels /tmp/profile_surfels.pt)
  parity 150 "${surf[@]}"
  # shellcheck disable=SC2086
  wait $sf $pids
  cat "$OUT"/table_*.md 2>/dev/null | sort -u
  pack_compare_results logs.tgz 'compare_*/*.log' 'compare_*/*.json' 'compare_*/*_mesh/*.json'
  stamp "separate-semantic-pass profile"; one_profile profile_separate --pipeline.model.rasterizer.semantic-pass separate
  if [ -n "$BEFORE" ]; then
    stamp "profile of $BEFORE"; install_before
    PYTHONPATH=/tmp/site_before:$PYTHONPATH one_profile profile_before
  fi
  stamp "eager profile (nothing compiled)"
  one_profile profile_eager --pipeline.model.rasterizer.compile False
  stamp speed; timeout 60 python3 benchmarks/rasterizer_speed.py --repeats 3 > "$OUT/speed.txt" 2>&1; tail -8 "$OUT/speed.txt"
  tar czf /tmp/all.tgz -C "$OUT" . && mv /tmp/all.tgz "$OUT/all.tgz"  # one file holds everything (only 8 come back)
}

cmd_urban() {
  local scene=${1:?scene} steps=${2:-3000} limit=${3:-560}
  local methods=${METHODS:-atlasgs-urban splatfacto atlasgs-urban-no-structure} m pids=""
  gpu_info
  if [ -z "$CONCURRENT" ]; then
    # shellcheck disable=SC2086
    timeout "$(left "$limit")" python3 benchmarks/urban_benchmark.py --scene "$scene" --mode gpu --steps "$steps" \
      --methods $methods --out /tmp/urban --runs /tmp/runs_urban > "$OUT/urban.log" 2>&1
  else  # one process per method, all at once (contended times, valid scores), each into a folder of its own
    for m in $methods; do
      timeout "$(left "$limit")" python3 benchmarks/urban_benchmark.py --scene "$scene" --mode gpu --steps "$steps" \
        --methods "$m" --out "/tmp/urban/$m" --runs /tmp/runs_urban > "$OUT/urban_$m.log" 2>&1 & pids="$pids $!"
    done
    # shellcheck disable=SC2086
    wait $pids
    python3 benchmarks/urban_benchmark.py --merge /tmp/urban/*/results.json --out /tmp/urban > "$OUT/urban.log" 2>&1
  fi
  errors_of /tmp/urban/*.log /tmp/urban/*/*.log; tail -8 "$OUT/urban.log"
  cp /tmp/urban/results.json /tmp/urban/table.md "$OUT/" 2>/dev/null
  pack_compare_results urban_logs.tgz 'urban/*.log' 'urban/*.json' 'urban/*_mesh/*.json' 'urban/*/*.log' \
    'urban/*/*.json' 'urban/*/*_mesh/*.json'
  # shellcheck disable=SC2086  # KEEP: as in `quality`
  [ -z "$KEEP" ] || python3 benchmarks/device/keep_checkpoints.py /tmp/runs_urban "$OUT/checkpoints.tgz" $KEEP
}

cmd_counts() {
  local scene=${1:?scene} steps=${2:-1000} limit=${3:-300}
  gpu_info
  timeout "$limit" python3 benchmarks/step_proxy.py --out /tmp/counts -- atlasgs --data "$scene" \
    --max-num-iterations "$steps" --output-dir /tmp/runs_counts --vis tensorboard > "$OUT/counts.log" 2>&1
  errors_of "$OUT/counts.log"; cp /tmp/counts/tables.md "$OUT/" 2>/dev/null; head -40 /tmp/counts/tables.md 2>/dev/null
  pack_compare_results counts.tgz 'counts/*.json'
}

# ------------------------------------------------------------------------------------------- dispatch
command=${1:-help}; shift 2>/dev/null
case "$command" in
  help|-h|--help) usage; exit 0 ;;
  setup|smoke|quick|compare|quality|pair|seeds|long|speed|ab|urban|counts) handler=cmd_$command ;;
  one-call) handler=cmd_one_call ;;
  *) echo "gpu.sh: unknown subcommand '$command'" >&2; usage >&2; exit 2 ;;
esac
if [ -z "$OUT" ]; then
  [ -n "$dry_run" ] || { echo "gpu.sh: \$OUT is not set (the folder whose files come back from the call)" >&2; exit 2; }
  OUT=$(mktemp -d)
fi
setup > /tmp/setup_env.log 2>&1 || { cat /tmp/setup_env.log; echo "gpu.sh: setup failed" >&2; exit 1; }
tail -1 /tmp/setup_env.log
"$handler" "$@"
stamp done
