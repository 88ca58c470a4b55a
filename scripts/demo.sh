#!/usr/bin/env bash
# The main job on the embedded default scene, on the CPU: generate the small synthetic Atlanta-world
# room, check it, train atlasgs-small, evaluate the renders (ns-eval), export the mesh
# (ns-export atlasgs-mesh) and score it against the ground truth (atlasgs-eval-mesh).
# Outputs go to $DEMO_DIR (default outputs/demo); an existing scene there is reused, never overwritten.
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH" PYTHONWARNINGS=ignore
demo=${DEMO_DIR:-outputs/demo}
mkdir -p "$demo"
if [ ! -f "$demo/scene/scene.json" ]; then
  atlasgs-make-scene "$demo/scene" --preset small --seed 0
fi
atlasgs-check-data "$demo/scene"
run="$demo/runs/scene/atlasgs-small/demo"
if [ ! -f "$run/demo_trained" ]; then
  rm -rf "$run"
  ns-train atlasgs-small --data "$demo/scene" --output-dir "$demo/runs" --timestamp demo --vis tensorboard \
    --max-num-iterations "${DEMO_STEPS:-600}"
  touch "$run/demo_trained"
fi
ns-eval --load-config "$run/config.yml" --output-path "$demo/eval.json"
ns-export atlasgs-mesh --load-config "$run/config.yml" --output-dir "$demo/mesh" --voxel-size 0.02 --overwrite True
atlasgs-eval-mesh --pred "$demo/mesh/mesh.ply" --scene "$demo/scene" --output "$demo/mesh_metrics.json" --overwrite
echo "[demo] done: renders $demo/eval.json, mesh $demo/mesh/mesh.ply, mesh metrics $demo/mesh_metrics.json"
