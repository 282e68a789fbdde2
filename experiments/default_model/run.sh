#!/usr/bin/env bash
# How the shipped default model v2 (omg_core/assets/models/default: text, audio, human_ref, pico) was made,
# start to end. WORK is scratch space outside the repository; ../shared/data holds the real G1 motion and music.
# Every training stage checkpoints and resumes: rerun this script after an interruption.
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
WORK=${WORK:-$REPO/../omg-work}
OMG="python -m omg_core.cli.main"
export OMP_NUM_THREADS=1  # one thread is fastest on a shared 2-core CPU; bf16 autocast is slower there (fp32)
mkdir -p "$WORK"

# 0. the start: default model v1 (text + human_ref; omg 0.1's model carried over to the official feature codec by
#    migrate_codec.py, then 600 steps of openings.py), as committed in d129ab0. Its own recipe is run.sh at 5728aec (RECIPE=migrate).
if [ ! -f "$WORK/base-v1/config.json" ]; then
    mkdir -p "$WORK/base-v1.tmp"
    git -C "$REPO" archive d129ab0 omg_core/assets/models/default | tar -x -C "$WORK/base-v1.tmp"
    mv "$WORK/base-v1.tmp/omg_core/assets/models/default" "$WORK/base-v1" && rm -rf "$WORK/base-v1.tmp"
fi

# 1. data: g1-moves at 30 FPS + captions + a human_ref proxy per clip, and a retimed copy of every dance clip dancing
#    to real music (the audio proxy, audio_proxy.py; held-out clips hear music no training clip hears).
python "$HERE/build_dataset.py" "$WORK"          # -> WORK/dataset, WORK/audio-proxy.json

# 2. add audio: zero-init audio encoder + FiLM adapter on the v1 model, every weight trained, openings oversampled.
#    (The shipped run began with --steps 1500 and was resumed at its step-250 checkpoint with --steps 750, the
#    cosine schedule re-planned from there, to fit the session's time; a rerun of this line plans 750 from the start.)
python "$HERE/openings.py" --modality audio --base "$WORK/base-v1" --data "$WORK/dataset" --out "$WORK/audio-run" \
    --steps 750 --threads 1 --precision fp32
# 3. add pico (derived from each window's motion: the devices a G1 would wear), dropped half the time so that the
#    other modalities keep training without it
python "$HERE/openings.py" --modality pico --modality-config '{"dropout": 0.5}' --base "$WORK/audio-run" \
    --data "$WORK/dataset" --out "$WORK/pico-run" --steps 500 --threads 1 --precision fp32

# 4. stage it (recommended guidance text 1.0, as v1: 2.5 drifts in long text rollouts; x0 clipped to the data range)
python "$HERE/ship.py" "$WORK/pico-run" --guidance text=1.0 --data "$WORK/dataset" --weights-dtype float16 --dest "$WORK/v2-ship"
M="$WORK/v2-ship"; D="$WORK/dataset"
# 5. evaluate on the held-out clips (val split), exactly as omg generate runs it
$OMG eval --model "$M" --data "$D" --task human_ref --num-samples 64 --no-sim --out "$WORK/ev-hr" --json > "$WORK/ev-hr.json"
$OMG eval --model "$M" --data "$D" --task pico --num-samples 64 --no-sim --out "$WORK/ev-pico" --json > "$WORK/ev-pico.json"
$OMG eval --model "$M" --data "$D" --task pico --num-samples 64 --no-sim --guidance pico=0 \
    --out "$WORK/ev-pico-dropped" --json > "$WORK/ev-pico-dropped.json"          # the same model, pico dropped
$OMG eval --model "$M" --data "$D" --task audio --num-samples 64 --no-sim --out "$WORK/ev-audio" --json > "$WORK/ev-audio.json"
$OMG eval --model "$M" --data "$D" --task audio --num-samples 64 --no-sim --pairing shuffled \
    --out "$WORK/ev-audio-shuffled" --json > "$WORK/ev-audio-shuffled.json"     # another window's music
$OMG eval --model "$M" --data "$D" --task text --num-samples 64 --no-sim --samples-per-window 8 \
    --out "$WORK/ev-text-k8" --json > "$WORK/ev-text-k8.json"
$OMG eval --model "$M" --data "$D" --task rollout --num-samples 24 --execute-seconds 2.0 --no-sim \
    --out "$WORK/ev-roll-2" --json > "$WORK/ev-roll-2.json"
$OMG eval --model "$M" --data "$D" --task rollout --num-samples 24 --execute-seconds 0.5 --no-sim \
    --out "$WORK/ev-roll-05" --json > "$WORK/ev-roll-05.json"
python "$HERE/text_openings.py" --model "$M" --data "$D" --split train --steps 10 --json > "$WORK/openings-train.json"
python "$HERE/text_openings.py" --model "$M" --data "$D" --split val --steps 10 --json > "$WORK/openings-val.json"
python "$HERE/vision_x0_change.py" --model "$M" --data "$D" --json > "$WORK/vision-x0.json"

# 6. copy it into the package (fails over 20 MB), with the evaluations' summaries in its metadata
python "$HERE/ship.py" "$WORK/pico-run" --guidance text=1.0 --data "$D" --weights-dtype float16 --eval-dir "$WORK/ev-hr" \
    --eval-dir "$WORK/ev-pico" --eval-dir "$WORK/ev-pico-dropped" --eval-dir "$WORK/ev-audio" \
    --eval-dir "$WORK/ev-audio-shuffled" --eval-dir "$WORK/ev-text-k8" --eval-dir "$WORK/ev-roll-2" \
    --eval-dir "$WORK/ev-roll-05"
# The shipped default model (omg_core/assets/models/default): see experiments/default_model/MODEL_CARD.md.
