#!/usr/bin/env bash
# Re-makes, in one command, the data every training and evaluation in MODEL_CARD.md since session 20
# reads: the four validation sets (and session 25's fifth), the rendered scenes of the multi-view
# evaluations, HoloLens shards, and SCENES new rendered training scenes (60% exact, 20%
# RealSense-like, 20% Kinect-like; shards with 50-1000 points in even-numbered scenes, 50-400 in odd
# ones). About 12 minutes for 300 scenes on 2 cores.
#
#   weights_tools/make_data.sh DATA WORK [SCENES] [SEED]
#
# DATA: the data folder (../shared/data on the development machines); WORK: an empty scratch folder.
# SEED (default 71) seeds the training scenes: SEED, SEED+1 and SEED+2 for the three sensor kinds.
# Validation and held-out scenes keep their fixed seeds (555 and 999), which no training run uses.
# TRAIN_TEXTURES (default "7scenes_redkitchen hololens_office"): the DATA folders the training scenes
# crop their textures from. Use "hololens_office" when val_low_7scenes is a validation set: train.py
# refuses training scenes textured from a validation sequence.
# JOBS (default 1): training scenes sharded at a time (weights_tools/gpu_run.sh uses every core).
set -euo pipefail

if [ $# -lt 2 ]; then
    echo "usage: $0 DATA WORK [SCENES] [SEED]" >&2
    exit 2
fi
DATA=$1
WORK=$2
SCENES=${3:-300}
SEED=${4:-71}
JOBS=${JOBS:-1}
CM=${CODEMAPPING:-$(dirname "$0")/../target/release/codemapping}
for need in "$DATA/7scenes_redkitchen" "$DATA/hololens_office" "$DATA/tum_fr3_cabinet"; do
    [ -d "$need" ] || { echo "$0: $need is not a folder (DATA must hold 7scenes_redkitchen, hololens_office, tum_fr3_cabinet)" >&2; exit 1; }
done
[ -x "$CM" ] || { echo "$0: $CM is not built (cargo build --release, or set CODEMAPPING)" >&2; exit 1; }
if ! [[ "$SCENES" =~ ^[0-9]+$ ]] || [ "$SCENES" -lt 5 ]; then
    echo "$0: SCENES '$SCENES' must be a whole number of at least 5" >&2
    exit 1
fi
if ! [[ "$JOBS" =~ ^[0-9]+$ ]] || [ "$JOBS" -lt 1 ]; then
    echo "$0: JOBS '$JOBS' must be a whole number of at least 1" >&2
    exit 1
fi
mkdir -p "$WORK"
TEX=(--textures "$DATA/7scenes_redkitchen" --textures "$DATA/hololens_office")
TRAIN_TEX=()
for t in ${TRAIN_TEXTURES:-7scenes_redkitchen hololens_office}; do
    [ -d "$DATA/$t" ] || { echo "$0: TRAIN_TEXTURES names $t, which is not a folder of $DATA" >&2; exit 1; }
    TRAIN_TEX+=(--textures "$DATA/$t")
done
shards() { "$CM" make-training-data --dataset 7scenes "$@" > /dev/null; }
export -f shards  # the parallel training-scene workers below call it too

# Multi-view evaluation scenes: validation (seed 555) and held out (seed 999), steady camera and exposure changes.
"$CM" synth --out "$WORK/val_steady" --scenes 3 --frames-per-scene 20 --steady-camera --seed 555 --quiet "${TEX[@]}" > /dev/null
"$CM" synth --out "$WORK/heldout_steady" --scenes 3 --frames-per-scene 20 --steady-camera --seed 999 --quiet "${TEX[@]}" > /dev/null
"$CM" synth --out "$WORK/heldout" --scenes 3 --frames-per-scene 20 --seed 999 --quiet "${TEX[@]}" > /dev/null

# The four validation sets of train.py (--val and three --val-extra).
"$CM" synth --out "$WORK/synth_val" --scenes 3 --frames-per-scene 20 --seed 555 --quiet "${TEX[@]}" > /dev/null
for d in "$WORK"/synth_val/scene-*; do
    shards --path "$d" --out "$WORK/shards_val_synth/$(basename "$d")" --samples-per-frame 1 --seed 555 --input-fill edge-aware
    shards --path "$d" --out "$WORK/val_low_synth/$(basename "$d")" --samples-per-frame 1 --seed 556 --points-min 100 --points-max 250 --input-fill edge-aware
done
shards --path "$DATA/tum_fr3_cabinet" --out "$WORK/shards/tum_fr3_cabinet" --samples-per-frame 3 --seed 7 --crop-probability 0.0 --input-fill edge-aware
shards --path "$DATA/tum_fr3_cabinet" --out "$WORK/val_low_cabinet" --samples-per-frame 3 --seed 8 --crop-probability 0.0 --points-min 100 --points-max 250 --input-fill edge-aware

# A few-point validation set on real Kinect images that no run trains on: 7-Scenes redkitchen at
# 150-250 points, every 4th frame (MODEL_CARD.md, "Session 25": it ranks candidates at 200 points as
# fr1/rpy does, where the four sets above did not). Pass it as one more --val-extra; keep it out of --train.
shards --path "$DATA/7scenes_redkitchen" --out "$WORK/val_low_7scenes" --samples-per-frame 1 --stride 4 --seed 9 --crop-probability 0.0 --points-min 150 --points-max 250 --input-fill edge-aware

# Real training data (HoloLens), at both point ranges.
shards --path "$DATA/hololens_office" --out "$WORK/shards/hololens_office" --samples-per-frame 6 --seed 3 --outliers 0.05 --points-min 50 --input-fill edge-aware
shards --path "$DATA/hololens_office" --out "$WORK/shards_low_holo/hololens_office" --samples-per-frame 3 --seed 4 --outliers 0.05 --points-min 50 --points-max 400 --input-fill edge-aware
echo "validation, evaluation and HoloLens data in $WORK ($(date +%T))"

# Rendered training scenes and their shards.
exact=$((SCENES * 3 / 5)); realsense=$((SCENES / 5)); kinect=$((SCENES - exact - realsense))
"$CM" synth --out "$WORK/synth_e" --scenes "$exact" --frames-per-scene 20 --seed "$SEED" --quiet "${TRAIN_TEX[@]}" > /dev/null
"$CM" synth --out "$WORK/synth_r" --scenes "$realsense" --frames-per-scene 20 --seed $((SEED + 1)) --realsense --quiet "${TRAIN_TEX[@]}" > /dev/null
"$CM" synth --out "$WORK/synth_k" --scenes "$kinect" --frames-per-scene 20 --seed $((SEED + 2)) --kinect --quiet "${TRAIN_TEX[@]}" > /dev/null
# Each scene as (folder, kind, points), JOBS scenes at a time; xargs fails if any scene's shards do.
for kind in e r k; do
    for d in "$WORK/synth_$kind"/scene-*; do
        n=$((10#${d##*-}))
        points_max=1000
        if (( n % 2 )); then points_max=400; fi
        printf '%s\0%s\0%s\0' "$d" "$kind" "$points_max"
    done
done | CM="$CM" WORK="$WORK" SEED="$SEED" xargs -0 -n 3 -P "$JOBS" bash -c \
    'shards --path "$1" --out "$WORK/shards_new/${2}_$(basename "$1")" --samples-per-frame 1 --seed "$SEED" \
        --outliers 0.05 --points-min 50 --points-max "$3" --input-fill edge-aware' _
echo "$SCENES rendered training scenes' shards in $WORK/shards_new ($(date +%T))"
