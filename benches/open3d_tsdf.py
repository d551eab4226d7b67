#!/usr/bin/env python3
"""Open3D's ScalableTSDFVolume on the exact depth maps `codemapping fuse --dump DIR` fused (16-bit PNGs,
intrinsics and T_wc in DIR/frames.json), at the same voxel size and truncation: median integrate time
per frame, and the Chamfer distance between its mesh and ours (points sampled on both).

    codemapping fuse --dataset tum --path assets/tum_fr1_rpy --out /tmp/ours.ply --dump /tmp/fuse_in
    weights_tools/.venv/bin/python benches/open3d_tsdf.py /tmp/fuse_in /tmp/ours.ply [--voxel 0.02 --truncation 0.08]

Needs open3d 0.19.0 (`pip install open3d==0.19.0` in the git-ignored weights_tools/.venv; 0.20.0's
ScalableTSDFVolume integrates nothing, DESIGN.md)."""
import argparse, json, os, statistics, time

import numpy as np
import open3d as o3d


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dump")
    ap.add_argument("ours")
    ap.add_argument("--voxel", type=float, default=0.02)
    ap.add_argument("--truncation", type=float, default=0.08)
    ap.add_argument("--max-depth", type=float, default=4.0)
    ap.add_argument("--samples", type=int, default=200000)
    a = ap.parse_args()
    frames = json.load(open(os.path.join(a.dump, "frames.json")))
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=a.voxel, sdf_trunc=a.truncation, color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor)
    ms = []
    for f in frames:
        depth = o3d.io.read_image(f["depth"])
        gray = o3d.geometry.Image(np.zeros((f["height"], f["width"], 3), np.uint8))
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            gray, depth, depth_scale=5000.0, depth_trunc=a.max_depth, convert_rgb_to_intensity=False)
        k = o3d.camera.PinholeCameraIntrinsic(f["width"], f["height"], f["fx"], f["fy"], f["cx"], f["cy"])
        t_wc = np.array(f["t_wc"], dtype=np.float64).reshape(4, 4)
        t0 = time.perf_counter()
        vol.integrate(rgbd, k, np.linalg.inv(t_wc))
        ms.append((time.perf_counter() - t0) * 1e3)
    mesh = vol.extract_triangle_mesh()
    ours = o3d.io.read_triangle_mesh(a.ours)
    pa = np.asarray(ours.sample_points_uniformly(a.samples).points)
    pb = np.asarray(mesh.sample_points_uniformly(a.samples).points)
    ta = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pb)))
    tb = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pa)))
    def dists(points, tree):
        return np.array([np.sqrt(tree.search_knn_vector_3d(p, 1)[2][0]) for p in points[:: max(1, len(points) // 20000)]])
    d_ab, d_ba = dists(pa, ta), dists(pb, tb)
    print(json.dumps({
        "open3d": o3d.__version__, "frames": len(frames), "voxel_m": a.voxel, "truncation_m": a.truncation,
        "open3d_integrate_ms_median": statistics.median(ms),
        "open3d_triangles": len(mesh.triangles), "ours_triangles": len(ours.triangles),
        "chamfer_mean_m": float((d_ab.mean() + d_ba.mean()) / 2),
        "ours_to_open3d_median_m": float(np.median(d_ab)), "open3d_to_ours_median_m": float(np.median(d_ba)),
        "ours_to_open3d_p95_m": float(np.percentile(d_ab, 95)), "open3d_to_ours_p95_m": float(np.percentile(d_ba, 95)),
    }))


if __name__ == "__main__":
    main()
