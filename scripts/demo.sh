#!/usr/bin/env bash
# The main job on the embedded default scene, on the CPU: generate the small synthetic Atlanta-world
# room, check it, train atlasgs-small, evaluate the renders (ns-eval), export the mesh
# (ns-export atlasgs-mesh), score it against the ground truth (atlasgs-eval-mesh) and print a summary.
# Outputs go to $DEMO_DIR (default outputs/demo), each stage's full output to $DEMO_DIR/logs/.
# Run it again after an interruption: an existing scene is reused (never overwritten), and training
# resumes from the run's last checkpoint (saved every 100 steps).
# CPU threads: ATLASGS_CPU_THREADS, else OMP_NUM_THREADS, else half the cores (docs/training.md, "CPU threads").
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH"
OMP_NUM_THREADS=$(python -m atlasgs_ns.engine.cpu_threads)  # torch, open3d and the BLAS alike
export OMP_NUM_THREADS
# Only the deprecation notices that nerfstudio 1.1.5 and torch print on every start are hidden; every
# other warning (the plugin's own: a missing prior folder, LPIPS unavailable, ...) is shown.
export PYTHONWARNINGS="ignore::FutureWarning:torch.jit._script,ignore::FutureWarning:nerfstudio.field_components.activations,ignore::FutureWarning:nerfstudio.engine.trainer,ignore::UserWarning:nerfstudio.utils.writer"
demo=${DEMO_DIR:-outputs/demo}
steps=${DEMO_STEPS:-600}
logs="$demo/logs"
run="$demo/runs/scene/atlasgs-small/demo"
mkdir -p "$logs"
: >"$logs/timings.tsv"

# stage NAME NOTE SHOW CMD...: runs CMD with its whole output in logs/NAME.log, shows the lines matching the
# regex SHOW (and every warning or error message), records the seconds in logs/timings.tsv; on failure, the log's tail.
stage() {
  local name=$1 note=$2 show=$3 start=$SECONDS status
  shift 3
  echo "[demo] $name: $* (log: $logs/$name.log)"
  set +e
  "$@" 2>&1 | tee "$logs/$name.log" | grep --line-buffered -E "$show|[A-Za-z]*(Warning|Error): |^(warning|error): |: error: "
  status=${PIPESTATUS[0]}
  set -e
  if [ "$status" != 0 ]; then
    echo "[demo] $name failed (exit $status); the end of $logs/$name.log:" >&2
    tail -n 25 "$logs/$name.log" >&2
    exit "$status"
  fi
  printf '%s\t%s\t%s\n' "$name" "$((SECONDS - start))" "$note" >>"$logs/timings.tsv"
}
reused() { printf '%s\t0\treused\n' "$1" >>"$logs/timings.tsv"; echo "[demo] $1: reused ($2)"; }

if [ -f "$demo/scene/scene.json" ]; then
  reused scene "$demo/scene"
else
  stage scene "" "^scene |views|SfM" atlasgs-make-scene "$demo/scene" --preset small --seed 0
fi
stage check "" "SfM points|^OK" atlasgs-check-data "$demo/scene"

if [ -f "$run/demo_trained" ]; then
  reused train "$run"
else
  resume=() note="" last=""
  # the newest complete checkpoint (a checkpoint is a zip file: one cut short by a kill has no directory)
  for ckpt in $(ls "$run/nerfstudio_models" 2>/dev/null | grep -E '^step-[0-9]+\.ckpt$' | sort -r); do
    if python -c 'import sys, zipfile; zipfile.ZipFile(sys.argv[1]).close()' "$run/nerfstudio_models/$ckpt" 2>/dev/null; then
      last=$ckpt
      break
    fi
    echo "[demo] train: $ckpt was cut short while being saved; moved to $run/$ckpt.incomplete"
    mv "$run/nerfstudio_models/$ckpt" "$run/$ckpt.incomplete"
  done
  if [ -n "$last" ]; then
    resume=(--load-dir "$run/nerfstudio_models")
    note="resumed from $last"
    echo "[demo] train: resuming the interrupted run from $run/nerfstudio_models/$last"
  fi
  stage train "$note" "^[0-9]+ \([0-9.]+%\)|^Step|Done loading" \
    ns-train atlasgs-small --data "$demo/scene" --output-dir "$demo/runs" --timestamp demo --vis tensorboard \
    --max-num-iterations "$steps" --steps-per-save 100 \
    --logging.steps-per-log 50 --logging.local-writer.max-log-size 0 "${resume[@]}"
  touch "$run/demo_trained"
fi
stage eval "" "psnr|ssim" ns-eval --load-config "$run/config.yml" --output-path "$demo/eval.json"
stage export "" "^Wrote|Fusing" ns-export atlasgs-mesh --load-config "$run/config.yml" --output-dir "$demo/mesh" \
  --voxel-size 0.02 --overwrite True
stage mesh_metrics "" "F1|[0-9]\.[0-9]+ +[0-9]" atlasgs-eval-mesh --pred "$demo/mesh/mesh.ply" --scene "$demo/scene" \
  --output "$demo/mesh_metrics.json" --overwrite
python -m atlasgs_ns.bench.demo_summary "$demo"
