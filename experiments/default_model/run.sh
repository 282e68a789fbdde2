#!/usr/bin/env bash
# How the shipped default model (omg_core/assets/models/default) was made, start to end.
# WORK is scratch space outside the repository; ../shared/data/g1-moves is the real G1 motion.
set -euo pipefail
WORK=${WORK:-/work/omg-work}
HERE=$(cd "$(dirname "$0")" && pwd)

# 1. data: g1-moves at 30 FPS + captions + a human_ref proxy per clip, 5 of 52 clips held out
python "$HERE/build_dataset.py" "$WORK"
# 2. the model. RECIPE=migrate (default: what was shipped) carries the omg 0.1 default model over to the official
#    feature codec (root 6D = rotation rows, history clamped at a clip's start): its weights, from git, re-expressed
#    in the new features by migrate_codec.py, then 600 steps of stage 2c's recipe on the dataset rebuilt by this omg
#    (fp32: bf16 autocast is ~4x slower than fp32 on CPUs without bf16 matmuls; ~31 min on a 2-core AVX2 EPYC).
#    RECIPE=scratch runs the omg 0.1 recipe itself (2a-2c) on the official codec instead: ~7 h on that CPU.
RECIPE=${RECIPE:-migrate}
if [ "$RECIPE" = scratch ]; then
    FP32=(--set precision=fp32 --set num_threads=1)
    # 2a. train (resumable with --resume after any interruption)
    omg train --config "$HERE/train.yaml" --data "$WORK/dataset" --out "$WORK/default-run" --json "${FP32[@]}"
    # 2b. continue it with noise augmentation of the history (robustness to its own history when replanning)
    omg finetune --modality text --from "$WORK/default-run" --data "$WORK/dataset" --out "$WORK/hn-run" --steps 1500 \
        --batch-size 64 --lr 2e-4 --set lr_schedule.warmup_steps=50 --set lr_schedule.min_lr=1e-5 --set ema.enabled=true \
        --set ema.decay=0.999 --set history_noise=0.3 --set checkpoint.every=250 --set checkpoint.keep_last=2 \
        --set validation.every=500 --set validation.max_batches=8 --json "${FP32[@]}"
    # 2c. continue it with the clips' openings oversampled (25 % of samples), so that the caption matters
    python "$HERE/openings.py" --base "$WORK/hn-run" --data "$WORK/dataset" --out "$WORK/mig-run" --steps 2500 \
        --threads 1 --precision fp32
else
    OLD="$WORK/omg-0.1-default"  # the omg 0.1 model: made by stages 2a-2c on omg 0.1's feature convention
    mkdir -p "$OLD/modalities"
    for f in config.json model.safetensors normalizer.safetensors modalities/text.safetensors modalities/human_ref.safetensors; do
        git -C "$HERE" show "e24f2c8:omg_core/assets/models/default/$f" > "$OLD/$f"
    done
    python "$HERE/migrate_codec.py" "$OLD" "$WORK/dataset" "$WORK/migrated"
    python "$HERE/openings.py" --base "$WORK/migrated" --data "$WORK/dataset" --out "$WORK/mig-run" --steps 600 \
        --threads 1 --precision fp32
fi
# 3. stage it with its recommended guidance (text 1.0: no CFG; 2.5 drifts in long rollouts), then evaluate it
#    on the held-out clips (val split) exactly as `omg generate` runs it: 2 s reconstruction vs the
#    repeat-last-frame baseline, 30 s rollouts, and whether the caption is followed from rest
#    --data adds the training frames' per-channel range to the normalizer: generation clips each step's x0 to it
python "$HERE/ship.py" "$WORK/mig-run" --guidance text=1.0 --data "$WORK/dataset" --dest "$WORK/mig-ship"
omg eval --model "$WORK/mig-ship" --data "$WORK/dataset" --task human_ref --num-samples 64 --out "$WORK/ev-hr" --json
omg eval --model "$WORK/mig-ship" --data "$WORK/dataset" --task text --num-samples 64 --out "$WORK/ev-text" --json
omg eval --model "$WORK/mig-ship" --data "$WORK/dataset" --task text --num-samples 64 --samples-per-window 8 --no-sim \
    --out "$WORK/ev-text-k8" --json
omg eval --model "$WORK/mig-ship" --data "$WORK/dataset" --task rollout --num-samples 24 --execute-seconds 0.5 \
    --no-sim --out "$WORK/ev-roll-05" --json
omg eval --model "$WORK/mig-ship" --data "$WORK/dataset" --task rollout --num-samples 24 --execute-seconds 2.0 \
    --no-sim --out "$WORK/ev-roll-2" --json
python "$HERE/text_openings.py" --model "$WORK/mig-ship" --data "$WORK/dataset" --split train --json
python "$HERE/text_openings.py" --model "$WORK/mig-ship" --data "$WORK/dataset" --split val --json
# 4. copy it into the package (fails over 20 MB)
python "$HERE/ship.py" "$WORK/mig-run" --guidance text=1.0 --data "$WORK/dataset" \
    --eval-dir "$WORK/ev-hr" --eval-dir "$WORK/ev-text" --eval-dir "$WORK/ev-text-k8" --eval-dir "$WORK/ev-roll-05" \
    --eval-dir "$WORK/ev-roll-2"
# The shipped default model (omg_core/assets/models/default): see experiments/default_model/MODEL_CARD.md.
