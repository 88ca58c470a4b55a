# Sourced by the device scripts: `train_alone METHOD TAG STEPS TIMEOUT_S TRAIN_VIEWS [extra ns-train args]` trains
# one benchmark method (a compare_methods.py name: its flags, the paper schedule scaled to STEPS, no evaluation during
# training) through train_and_measure into $OUT/TAG.json and $OUT/TAG.log, prints errors and the headline figures,
# and returns the training's exit status. Scene: $SCENE (default .device/scenes/full).
train_alone() {
  local name=$1 tag=$2 steps=$3 limit=$4 views=$5; shift 5
  local args
  args=$(python3 - "${SCENE:-.device/scenes/full}" "$name" "$steps" "$tag" "$@" <<'PY'
import shlex, sys
sys.path.insert(0, "benchmarks")
from compare_methods import ns_train_args
scene, name, steps, tag, extra = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5:]
print(shlex.join(ns_train_args(name, scene, steps, f"/tmp/runs_{tag}", extra)))
PY
)
  echo "$tag, $steps steps: $args"
  timeout $limit python3 -m atlasgs_ns.bench.train_and_measure --out $OUT/$tag.json --train-views $views -- $args \
    > $OUT/$tag.log 2>&1
  local rc=$?
  grep -E "Traceback|Error" -A3 $OUT/$tag.log | head -8
  grep -E "seconds_per_1k|train_seconds|test_psnr|anchors|gaussians|peak|render_fps|render_ms" $OUT/$tag.json 2>/dev/null
  return $rc
}
