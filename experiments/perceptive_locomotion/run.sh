#!/usr/bin/env bash
# The full-scale run (the paper's 300 episodes per colour, 30 held-out layouts per colour), in the background.
# CPU-scale steps: see docs/perceptive_locomotion.md for what a 2-core machine reaches.
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
WORK="${1:-/tmp/perceptive-locomotion}"
mkdir -p "$WORK"
MUJOCO_GL=egl nice -n 10 python "$HERE/run.py" --work "$WORK" --episodes-per-color 300 --steps 2000 \
  --eval-every 500 --layouts-per-color 30 > "$WORK/log.txt" 2>&1
