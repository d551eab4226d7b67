#!/usr/bin/env bash
# The [depth-learning] training run for a machine with an NVIDIA GPU, PyTorch with CUDA and Vulkan,
# started bare and offline. One command does everything:
#   1. renders SCENES synthetic scenes on that GPU (`codemapping synth`, textures cropped from the
#      training sequences in the bundle only),
#   2. makes training shards of them and of the bundle's real sequences (`make-training-data`),
#   3. trains for MINUTES of wall time (train.py on CUDA when PyTorch sees a GPU), from the committed
#      weights (CODEMAPPING_GPU_INIT), with the Laplace NLL plus the edge-weighted L1 in depth at code 0.
#      CODEMAPPING_GPU_MODE picks the recipe: code0 (default: v2 without the VAE encoder, session 10's
#      R1), vae (v2 with its VAE encoder, sessions 6-9), v4 (the pooled per-pixel basis, fitted-code
#      objective). Validation: tum_fr3_cabinet and 3 rendered scenes of a seed no training uses.
#   4. writes the checkpoint, its logs and run.log into OUT (at most 8 files: what the device tool
#      brings back).
# Usage: weights_tools/gpu_run.sh BUNDLE OUT [MINUTES] [SCENES] [JOBS]
#   BUNDLE: made by weights_tools/gpu_bundle.sh (binary + small real data, under 64 MiB).
#   Defaults: MINUTES 6, SCENES 300, JOBS = the machine's cores. The whole run must end inside the
#   device's 10-minute command limit: 6 training minutes leave ~3 for rendering, shards and loading.
# The checkpoint ships only through the usual rules (train.py --ship, validation, provenance,
# MODEL_CARD.md); this script never writes into the repository.
# Tested on the CPU (no GPU, 2 cores shared with two training runs) with: weights_tools/gpu_run.sh BUNDLE OUT 1 4 1,
# for CODEMAPPING_GPU_MODE code0 and v4 (session 10).
set -euo pipefail
bundle="$(cd "${1:?usage: gpu_run.sh BUNDLE OUT [MINUTES] [SCENES] [JOBS]}" && pwd)"
out="${2:?usage: gpu_run.sh BUNDLE OUT [MINUTES] [SCENES] [JOBS]}"
minutes="${3:-6}"
scenes="${4:-300}"
jobs="${5:-$(nproc)}"
root="$(cd "$(dirname "$0")/.." && pwd)"
bin="$bundle/codemapping"
work="${CODEMAPPING_GPU_WORK:-/tmp/codemapping-gpu-run}"
mkdir -p "$out"
rm -rf "$work"
mkdir -p "$work"
exec > >(tee -a "$out/run.log") 2>&1
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}" PYTHONUNBUFFERED=1
stamp() { echo "[$(date +%T), ${SECONDS} s] $*"; }

stamp "bundle: $(cat "$bundle/provenance.txt" | tr '\n' ';')"
"$bin" info | head -4
python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"
device="$(python3 -c "import torch; print('cuda' if torch.cuda.is_available() else 'cpu')")"
data="$bundle/data"

stamp "rendering $scenes scenes (half Kinect-like) and 3 validation scenes"
half=$((scenes / 2))
"$bin" synth --out "$work/synth" --scenes "$((scenes - half))" --frames-per-scene 20 --seed 101 --quiet \
    --textures "$data/7scenes_redkitchen" --textures "$data/hololens_office"
"$bin" synth --out "$work/synth_kinect" --scenes "$half" --frames-per-scene 20 --seed 102 --kinect --quiet \
    --textures "$data/7scenes_redkitchen" --textures "$data/hololens_office"
"$bin" synth --out "$work/synth_val" --scenes 3 --frames-per-scene 20 --seed 555 --quiet \
    --textures "$data/7scenes_redkitchen" --textures "$data/hololens_office"

stamp "shards: synthetic scenes ($jobs at a time), then the real sequences"
# Gross outliers in the training points (not in validation), so the reprojection-error channel means something.
outliers="${CODEMAPPING_GPU_OUTLIERS:-0.05}"
# 50-1000 points per training sample, so that the image has more to do than the fill leaves.
points_min="${CODEMAPPING_GPU_POINTS_MIN:-50}"
# The interpolation channel's fill: the shipped weights' (session 17); the shards record it and
# train.py --ship writes it into the weights.
input_fill="${CODEMAPPING_GPU_INPUT_FILL:-edge-aware}"
export bin work outliers points_min input_fill
ls -d "$work"/synth/scene-* "$work"/synth_kinect/scene-* | xargs -P "$jobs" -I{} sh -c \
    '"$bin" make-training-data --dataset 7scenes --path "$1" --out "$work/shards_synth/$(basename "$(dirname "$1")")_$(basename "$1")" --samples-per-frame 1 --seed 101 --outliers "$outliers" --points-min "$points_min" --input-fill "$input_fill" > /dev/null' _ {}
ls -d "$work"/synth_val/scene-* | xargs -P "$jobs" -I{} sh -c \
    '"$bin" make-training-data --dataset 7scenes --path "$1" --out "$work/shards_val_synth/$(basename "$1")" --samples-per-frame 1 --seed 555 --input-fill "$input_fill" > /dev/null' _ {}
"$bin" make-training-data --dataset 7scenes --path "$data/hololens_office" --out "$work/shards_real/hololens_office" --samples-per-frame 6 --seed 3 --outliers "$outliers" --points-min "$points_min" --input-fill "$input_fill" > /dev/null
"$bin" make-training-data --dataset 7scenes --path "$data/tum_fr3_cabinet" --out "$work/shards_val" --samples-per-frame 3 --seed 7 --crop-probability 0.0 --input-fill "$input_fill" > /dev/null

# CODEMAPPING_GPU_INIT: a .safetensors or .pt to start from (default: the committed weights), or "scratch".
init="${CODEMAPPING_GPU_INIT:-$root/assets/weights/codemapping_v2.safetensors}"
init_args=()
lr="${CODEMAPPING_GPU_LR:-2e-4}"  # a fine-tune's (session 6); from scratch, 1e-3 (the v2 base run)
[ "$init" = scratch ] && lr="${CODEMAPPING_GPU_LR:-1e-3}"
[ "$init" = scratch ] || init_args=(--init "$init")
mode="${CODEMAPPING_GPU_MODE:-code0}"
case "$mode" in
    code0) mode_args=(--code0-only) ;;
    vae) mode_args=() ;;
    v4) mode_args=(--arch-version 4 --v4-objective fit --fit-prior 1 --basis-lr-mult 10)
        [ "$init" = scratch ] && { echo "gpu_run: v4 starts from v2 weights, not scratch" >&2; exit 1; } ;;
    *) echo "gpu_run: CODEMAPPING_GPU_MODE $mode: code0, vae or v4" >&2; exit 1 ;;
esac
stamp "training ($mode) for $minutes minutes on $device, from ${init}"
python3 "$root/weights_tools/train.py" --device "$device" --threads "$jobs" "${init_args[@]}" "${mode_args[@]}" \
    --train "$work/shards_synth:1.5" --train "$work/shards_real/hololens_office:1.0" \
    --val "$work/shards_val" --val-extra "$work/shards_val_synth" --out "$work/ckpt" --minutes "$minutes" --batch "${CODEMAPPING_GPU_BATCH:-32}" \
    --lr "$lr" --lr-min 1e-5 --warmup 100 --val-every 60 --ckpt-every 120 \
    --l1-weight "${CODEMAPPING_GPU_L1:-20}" --edge-weight "${CODEMAPPING_GPU_EDGE:-2}"

for f in best.pt train.csv val.csv val_extra.csv config.json; do cp "$work/ckpt/$f" "$out/"; done
stamp "done: $(ls "$out" | tr '\n' ' ')"
