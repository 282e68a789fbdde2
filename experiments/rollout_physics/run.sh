#!/usr/bin/env bash
# Generated motion in physics (issue 18): 30 s rollouts with the tracker in the loop. Every 2 s plan is
# executed in MuJoCo (one continuous simulation) and the stream replans from the *executed* state; the real
# continuations of the same windows are executed by the same tracker. Two replanning rates: every 2 s
# (the whole plan) and every 0.5 s (the pipeline's default).
#
#   WORK=/tmp/omg-work N=8 TRACKER=wbc MODEL=omg_core/assets/models/default experiments/rollout_physics/run.sh
#
# WORK is scratch space outside the repository (the dataset is the default model's, built from
# ../shared/data/g1-moves); results land in $WORK/ev-roll-cl-{2.0,0.5}/results.json.
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
WORK=${WORK:-/work/omg-work}
N=${N:-8}
TRACKER=${TRACKER:-wbc}
MODEL=${MODEL:-$REPO/omg_core/assets/models/default}
if [ ! -f "$WORK/dataset/manifest.json" ]; then
  python "$REPO/experiments/default_model/build_dataset.py" "$WORK"
fi
for EXECUTE in 2.0 0.5; do
  omg eval --model "$MODEL" --data "$WORK/dataset" --task rollout --num-samples "$N" --rollout-seconds 30 \
      --execute-seconds "$EXECUTE" --closed-loop --tracker "$TRACKER" --out "$WORK/ev-roll-cl-$EXECUTE" --json \
      > "$WORK/ev-roll-cl-$EXECUTE.json"
  python - "$WORK/ev-roll-cl-$EXECUTE.json" <<'PY'
import json, sys
report = json.load(open(sys.argv[1]))
rows = report["metrics"], report.get("reference") or {}
print(sys.argv[1], {name: {k: row.get(k) for k in ("upright_rate", "fall_rate", "finite_rate", "min_pelvis_height_m",
                                                      "max_pelvis_height_m")} for name, row in zip(("model", "real"), rows)})
PY
done
