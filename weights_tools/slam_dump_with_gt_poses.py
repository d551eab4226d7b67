#!/usr/bin/env python3
"""A copy of a SLAM dump (README.md, "SLAM dumps") whose keyframe poses are the dataset's motion-capture
ground truth instead of the SLAM system's: TUM `groundtruth.txt` interpolated at each keyframe's
timestamp, expressed relative to the first keyframe (the dump's world frame). Everything else is
copied unchanged. What it is for: telling the window's sensitivity to pose error (MODEL_CARD.md,
session 12).

    python3 weights_tools/slam_dump_with_gt_poses.py ../shared/data/tum_fr1_rpy_orbslam3 \
        ../shared/data/tum_fr1_rpy/groundtruth.txt OUT_DIR
"""
import argparse
import csv
import os
import shutil

import numpy as np


def quat_to_rotation(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose_at(gt, t):
    """Camera-to-world at time t: positions interpolated linearly, quaternions normalised-linearly."""
    i = min(max(int(np.searchsorted(gt[:, 0], t)), 1), len(gt) - 1)
    a, b = gt[i - 1], gt[i]
    f = (t - a[0]) / (b[0] - a[0])
    qa, qb = a[4:8], b[4:8] if np.dot(a[4:8], b[4:8]) >= 0 else -b[4:8]
    q = qa * (1 - f) + qb * f
    pose = np.eye(4)
    pose[:3, :3] = quat_to_rotation(q / np.linalg.norm(q))
    pose[:3, 3] = a[1:4] * (1 - f) + b[1:4] * f
    return pose


def write_dump_with_poses(dump, out, rows, poses):
    """Copies the SLAM dump `dump` to `out` with `keyframes.csv`'s rows (as read by csv.DictReader)
    given the camera-to-world `poses` (4x4, one per row); every other file unchanged."""
    os.makedirs(out, exist_ok=True)
    for name in os.listdir(dump):
        if name != "keyframes.csv" and os.path.isfile(os.path.join(dump, name)):
            shutil.copy(os.path.join(dump, name), out)
    for r, pose in zip(rows, poses):
        for i in range(4):
            for j in range(4):
                r[f"T_wc_{i}{j}"] = repr(float(pose[i, j]))
    with open(os.path.join(out, "keyframes.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dump")
    ap.add_argument("groundtruth")
    ap.add_argument("out")
    a = ap.parse_args()
    gt = np.array([[float(x) for x in line.split()] for line in open(a.groundtruth) if line.strip() and not line.startswith("#")])
    rows = list(csv.DictReader(open(os.path.join(a.dump, "keyframes.csv"))))
    first_inv = np.linalg.inv(pose_at(gt, float(rows[0]["timestamp"])))
    write_dump_with_poses(a.dump, a.out, rows, [first_inv @ pose_at(gt, float(r["timestamp"])) for r in rows])
    print(f"wrote {a.out}: {len(rows)} keyframes with motion-capture poses")


if __name__ == "__main__":
    main()
