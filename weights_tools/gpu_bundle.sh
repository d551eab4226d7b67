#!/usr/bin/env bash
# Makes the folder that weights_tools/gpu_run.sh needs on a bare, offline GPU machine (under 64 MiB):
#   codemapping          the release binary, stripped (built here: cargo build --release)
#   data/<sequence>/     small real subsets in the 7-Scenes layout (camera.txt, frame-*.{color,depth,pose}):
#                        every STRIDE-th frame of the training sequences (they are also the synthetic
#                        scenes' texture sources) and all of the validation sequence
#   provenance.txt       where each subset came from
# Usage: weights_tools/gpu_bundle.sh DATA_DIR BUNDLE_DIR [STRIDE]
#   DATA_DIR: the folder holding 7scenes_redkitchen/, hololens_office/ and tum_fr3_cabinet/ (../shared/data
#   on the development machines). TUM fr1/rpy, the evaluation sequence, is never copied.
set -euo pipefail
data="${1:?usage: gpu_bundle.sh DATA_DIR BUNDLE_DIR [STRIDE]}"
bundle="${2:?usage: gpu_bundle.sh DATA_DIR BUNDLE_DIR [STRIDE]}"
stride="${3:-8}"
root="$(cd "$(dirname "$0")/.." && pwd)"
bin="$root/target/release/codemapping"
[ -x "$bin" ] || { echo "gpu_bundle: $bin is missing: run cargo build --release first" >&2; exit 1; }

rm -rf "$bundle"
mkdir -p "$bundle/data"
strip -o "$bundle/codemapping" "$bin"

# Every stride-th frame of a 7-Scenes-layout sequence (all frames when stride is 1).
subset() {
    local src="$data/$1" dst="$bundle/data/$1" step="$2" i=0
    [ -f "$src/camera.txt" ] || { echo "gpu_bundle: $src/camera.txt is missing" >&2; exit 1; }
    mkdir -p "$dst"
    cp "$src/camera.txt" "$dst/"
    for pose in $(ls "$src"/frame-*.pose.txt | sort); do
        if [ $((i % step)) -eq 0 ]; then
            stem="${pose%.pose.txt}"
            cp "$pose" "$stem".*.png "$dst/"
        fi
        i=$((i + 1))
    done
    echo "$1: every ${step}th frame of $src ($(ls "$dst"/*.pose.txt | wc -l) frames)" >> "$bundle/provenance.txt"
}
subset 7scenes_redkitchen "$stride"
subset hololens_office "$((stride / 2 > 0 ? stride / 2 : 1))"
subset tum_fr3_cabinet 1
du -sh "$bundle"
size=$(du -sm "$bundle" | cut -f1)
[ "$size" -lt 60 ] || { echo "gpu_bundle: $bundle is $size MiB; the device carries at most 64 MiB: raise STRIDE" >&2; exit 1; }
