#!/usr/bin/env python3
"""How much a 4-keyframe window translates: per window, the largest baseline and rotation between its
newest keyframe and the other three. What the photometric factor can learn about depth grows with the
baseline; rotation carries none.

    weights_tools/window_parallax.py --slam ../shared/data/tum_fr1_rpy_orbslam3 WORK/heldout_steady/scene-0000 ...

`--slam DIR`: a SLAM keyframe folder (keyframes.csv with T_wc_RC columns), windows of consecutive
keyframes. Each SCENE folder: frame-NNNNNN.pose.txt (4x4 camera-to-world), keyframes every `--stride`
frames, as `eval --multiview --stride` takes them.
"""
import argparse
import csv
import glob
import os

import numpy as np

WINDOW = 4


def report(poses, tag: str) -> None:
    if len(poses) < WINDOW:
        print(f"{tag}: {len(poses)} keyframes, fewer than a window ({WINDOW})")
        return
    baseline, rotation = [], []
    for i in range(WINDOW - 1, len(poses)):
        new = poses[i]
        others = poses[i - WINDOW + 1:i]
        baseline.append(max(np.linalg.norm(new[:3, 3] - p[:3, 3]) for p in others))
        cos = [(np.trace(new[:3, :3].T @ p[:3, :3]) - 1.0) / 2.0 for p in others]
        rotation.append(max(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))) for c in cos))
    cm = np.array(baseline) * 100.0
    print(f"{tag}: {len(cm)} windows, baseline median {np.median(cm):.1f} cm "
          f"(p10 {np.percentile(cm, 10):.1f}, p90 {np.percentile(cm, 90):.1f}), rotation median {np.median(rotation):.1f} deg")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--slam", action="append", default=[], help="SLAM keyframe folder (keyframes.csv)")
    ap.add_argument("--stride", type=int, default=2, help="keyframe every N frames of a scene folder")
    ap.add_argument("scenes", nargs="*", help="scene folders with frame-NNNNNN.pose.txt")
    args = ap.parse_args()
    if not args.slam and not args.scenes:
        ap.error("give --slam DIR or scene folders")
    for folder in args.slam:
        path = os.path.join(folder, "keyframes.csv")
        if not os.path.isfile(path):
            raise SystemExit(f"{folder}: no keyframes.csv")
        rows = list(csv.DictReader(open(path)))
        poses = [np.array([float(r[f"T_wc_{a}{b}"]) for a in range(4) for b in range(4)]).reshape(4, 4) for r in rows]
        report(poses, folder)
    for scene in args.scenes:
        files = sorted(glob.glob(os.path.join(scene, "frame-*.pose.txt")))
        if not files:
            raise SystemExit(f"{scene}: no frame-NNNNNN.pose.txt")
        report([np.loadtxt(f) for f in files[::args.stride]], scene)


if __name__ == "__main__":
    main()
