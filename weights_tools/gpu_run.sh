#!/usr/bin/env bash
# The [depth-learning] training run for a machine with an NVIDIA GPU, PyTorch with CUDA and Vulkan,
# started bare and offline. One command does everything:
#   1. makes the data with weights_tools/make_data.sh on the bundle's sequences: SCENES new rendered
#      training scenes (rendered on that GPU; 60% exact, 20% RealSense-like, 20% Kinect-like, seeds
#      SEED..SEED+2), their shards JOBS at a time, HoloLens shards and the validation sets;
#   2. trains for MINUTES of wall time (train.py on CUDA when PyTorch sees a GPU) from the committed
#      weights (CODEMAPPING_GPU_INIT), with the recipe of the shipped weights (session 20's R6,
#      weights_tools/MODEL_CARD.md): Laplace NLL plus edge-, far- and L1-weighted depth at code 0, the
#      new scenes at weight 1.5 beside HoloLens (0.6 at 50-1000 points, 0.4 at 50-400), and best.pt
#      chosen by the worst of four validation sets (tum_fr3_cabinet and 3 rendered scenes of a seed
#      no training uses, each at the shards' points and at 100-250). CODEMAPPING_GPU_MODE picks the
#      network: code0 (default: v2 without the VAE encoder, as R6), vae (v2 with its encoder) or v4
#      (the pooled per-pixel basis, fitted-code objective);
#   3. writes the checkpoint, its logs and run.log into OUT (at most 8 files: what the device tool
#      brings back).
# Usage: weights_tools/gpu_run.sh BUNDLE OUT [MINUTES] [SCENES] [JOBS]
#   BUNDLE: made by weights_tools/gpu_bundle.sh (binary + small real data, under 64 MiB).
#   Defaults: MINUTES 5, SCENES 300, JOBS = the machine's cores. The whole run must end inside the
#   device's 10-minute command limit: 5 training minutes leave ~4 for the data (on 2 CPU cores with 5
#   scenes they took 3.7 minutes, mostly the validation and HoloLens shards, made one at a time) and
#   loading; run.log's time stamps say how long each part took.
#   Environment: CODEMAPPING_GPU_SEED (the scenes' seed, default 121: no earlier run rendered it),
#   CODEMAPPING_GPU_LR (default 1.5e-4, R6's; from scratch 1e-3), CODEMAPPING_GPU_BATCH (default 32),
#   CODEMAPPING_GPU_WORK (scratch folder, default /tmp/codemapping-gpu-run).
# The checkpoint ships only through the usual rules (train.py --ship, held-out evaluation, provenance,
# MODEL_CARD.md); this script never writes into the repository.
# Tested on the CPU (no GPU, 2 cores) with: weights_tools/gpu_run.sh BUNDLE OUT 1 5 2, for
# CODEMAPPING_GPU_MODE code0 (session 30).
set -euo pipefail
bundle="$(cd "${1:?usage: gpu_run.sh BUNDLE OUT [MINUTES] [SCENES] [JOBS]}" && pwd)"
out="${2:?usage: gpu_run.sh BUNDLE OUT [MINUTES] [SCENES] [JOBS]}"
minutes="${3:-5}"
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

stamp "bundle: $(tr '\n' ';' < "$bundle/provenance.txt")"
"$bin" info
python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"
device="$(python3 -c "import torch; print('cuda' if torch.cuda.is_available() else 'cpu')")"

stamp "data: $scenes rendered training scenes, $jobs at a time, and the validation sets"
CODEMAPPING="$bin" JOBS="$jobs" "$root/weights_tools/make_data.sh" "$bundle/data" "$work" "$scenes" "${CODEMAPPING_GPU_SEED:-121}"

# CODEMAPPING_GPU_INIT: a .safetensors or .pt to start from (default: the committed weights), or "scratch".
init="${CODEMAPPING_GPU_INIT:-$root/assets/weights/codemapping_v2.safetensors}"
init_args=()
lr="${CODEMAPPING_GPU_LR:-1.5e-4}"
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
    --train "$work/shards_new:1.5" --train "$work/shards/hololens_office:0.6" --train "$work/shards_low_holo/hololens_office:0.4" \
    --val "$work/shards/tum_fr3_cabinet" --val-extra "$work/shards_val_synth" --val-extra "$work/val_low_cabinet" \
    --val-extra "$work/val_low_synth" --best-by worst --out "$work/ckpt" --minutes "$minutes" \
    --batch "${CODEMAPPING_GPU_BATCH:-32}" --lr "$lr" --lr-min 1e-5 --warmup 50 --val-every 60 --ckpt-every 120 \
    --l1-weight 40 --edge-weight 4 --far-weight 3 --seed 31

for f in best.pt train.csv val.csv val_extra.csv config.json; do cp "$work/ckpt/$f" "$out/"; done
stamp "done: $(ls "$out" | tr '\n' ' ')"
