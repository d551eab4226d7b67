"""Where the linear fill's error is on a SLAM dump's real keyframes, and what the points' depth errors
cost (MODEL_CARD.md, session 18). Needs numpy, scipy and pillow. Analysis only, at the stored 320x240.

    weights_tools/.venv/bin/python weights_tools/slam_error_anatomy.py ../shared/data/tum_fr1_rpy_orbslam3 ../shared/data/tum_fr1_rpy

Prints the MAE of the linear fill in inverse depth (nearest point outside the hull) from all points,
from the points at the ground truth's depth (a bound), and without the points whose depth or
reprojection error is large; the share of pixels and error by distance to the nearest point; and the
median relative depth error by reprojection error."""
import csv
import sys

import numpy as np
from PIL import Image
from scipy.interpolate import LinearNDInterpolator
from scipy.spatial import Delaunay, cKDTree


def main(dump, sequence):
    assoc = {}
    for line in open(f"{sequence}/associations.txt"):
        if line.strip() and not line.startswith("#"):
            a = line.split()
            assoc[float(a[0])] = a[3]
    stamps = np.array(sorted(assoc))
    keyframes = {r["kf_id"]: float(r["timestamp"]) for r in csv.DictReader(open(f"{dump}/keyframes.csv"))}
    obs = {}
    for r in csv.DictReader(open(f"{dump}/observations.csv")):
        # 640x480 pixels -> the stored 320x240 (dump README)
        obs.setdefault(r["kf_id"], []).append(((float(r["u"]) - 0.5) / 2, (float(r["v"]) - 0.5) / 2, float(r["depth_cam"]),
                                               float(r["mean_reproj_err"]), float(r["sensor_depth"])))
    w, h = 320, 240
    yy, xx = np.mgrid[0:h, 0:w]
    pix = np.stack([xx.ravel(), yy.ravel()], 1)

    def fill(pts):
        p = np.array([q[:3] for q in pts])
        inv = LinearNDInterpolator(p[:, :2], 1 / p[:, 2])(xx, yy)
        nearest = cKDTree(p[:, :2]).query(pix)[1].reshape(h, w)
        return 1 / np.where(np.isnan(inv), 1 / p[nearest, 2], inv)

    variants = {"all points": [0.0, 0], "points at the ground truth's depth (bound)": [0.0, 0],
                "without points > 10% off (oracle)": [0.0, 0], "without reprojection error > 3 px": [0.0, 0]}
    bands = ["outside the hull", "< 5 px from a point", "5-10 px", "10-20 px", ">= 20 px"]
    band_err, band_px = np.zeros(5), np.zeros(5)
    for kf, ts in keyframes.items():
        gt = np.array(Image.open(f"{sequence}/{assoc[stamps[np.argmin(np.abs(stamps - ts))]]}"), dtype=np.float64) / 5000
        pts = obs[kf]

        def gt_at(q):
            return gt[min(max(int(round(q[1])), 0), h - 1), min(max(int(round(q[0])), 0), w - 1)]

        chosen = {"all points": pts,
                  "points at the ground truth's depth (bound)": [(q[0], q[1], gt_at(q) if gt_at(q) > 0 else q[2]) for q in pts],
                  "without points > 10% off (oracle)": [q for q in pts if gt_at(q) <= 0 or abs(q[2] - gt_at(q)) < 0.1 * gt_at(q)],
                  "without reprojection error > 3 px": [q for q in pts if q[3] <= 3]}
        valid = gt > 0
        errors = {name: np.abs(fill(sel) - gt) for name, sel in chosen.items()}
        for name, e in errors.items():
            variants[name][0] += e[valid].sum()
            variants[name][1] += valid.sum()
        p = np.array([q[:2] for q in pts])
        inside = (Delaunay(p).find_simplex(pix) >= 0).reshape(h, w)
        dist = cKDTree(p).query(pix)[0].reshape(h, w)
        band = np.where(~inside, 0, np.digitize(dist, [5, 10, 20]) + 1)
        err = errors["all points"]
        for b in range(5):
            m = valid & (band == b)
            band_err[b] += err[m].sum()
            band_px[b] += m.sum()
    base = variants["all points"][0] / variants["all points"][1]
    for name, (e, n) in variants.items():
        print(f"{name:45s} MAE {e / n:.4f} m ({e / n / base:.4f}x)")
    for b in range(5):
        print(f"{bands[b]:22s} {band_px[b] / band_px.sum():.3f} of pixels, {band_err[b] / band_err.sum():.3f} of the error, MAE {band_err[b] / band_px[b]:.3f} m")
    flat = [q for pts in obs.values() for q in pts if q[4] > 0]
    rep = np.array([q[3] for q in flat])
    rel = np.array([abs(q[2] - q[4]) / q[4] for q in flat])
    for lo, hi in ((0, 1), (1, 1.5), (1.5, 2), (2, 3), (3, 5), (5, 9.9)):
        m = (rep >= lo) & (rep < hi)
        print(f"reprojection error [{lo}, {hi}) px: {m.sum():5d} observations, median relative depth error {np.median(rel[m]):.4f}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
