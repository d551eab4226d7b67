#!/usr/bin/env python3
"""Our fused mesh against Open3D 0.19's ScalableTSDFVolume on the same depth maps (`codemapping fuse
--dump DIR`: 16-bit PNGs, intrinsics and T_wc in DIR/frames.json), same voxel size and truncation:
triangle counts and two Chamfer distances, each the mean of both directions.

    codemapping fuse --dataset tum --path assets/tum_fr1_rpy --out /tmp/ours.ply --dump /tmp/fuse_in
    PYTHON weights_tools/mesh_compare.py /tmp/fuse_in /tmp/ours.ply [--open3d-out /tmp/open3d.ply]

PYTHON: a venv with `pip install open3d==0.19.0 numpy` (0.20.0's ScalableTSDFVolume integrates
nothing, DESIGN.md).

- `points`: the measure benches/RESULTS.md has used since 2026-12-15 (benches/open3d_tsdf.py):
  200k points sampled uniformly (by area) on each mesh, every 10th of them to its nearest sampled
  point of the other mesh. With ~1.3 cm between samples it measures the sampling as much as the
  surfaces: Open3D's mesh against itself gives 6.5 mm.
- `surface`: the same samples (fixed seed), each to the nearest point of the other mesh's
  *triangles* (Open3D's RaycastingScene.compute_distance): the distance between the surfaces.
  Also the fraction of samples farther than 1, 2 and 4 cm ("far off": surface one mesh has and
  the other lacks)."""
import argparse, json, os

import numpy as np
import open3d as o3d


def open3d_mesh(dump, voxel, truncation, max_depth):
    frames = json.load(open(os.path.join(dump, "frames.json")))
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel, sdf_trunc=truncation, color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor)
    for f in frames:
        depth = o3d.io.read_image(f["depth"])
        colour = o3d.geometry.Image(np.zeros((f["height"], f["width"], 3), np.uint8))
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            colour, depth, depth_scale=5000.0, depth_trunc=max_depth, convert_rgb_to_intensity=False)
        k = o3d.camera.PinholeCameraIntrinsic(f["width"], f["height"], f["fx"], f["fy"], f["cx"], f["cy"])
        vol.integrate(rgbd, k, np.linalg.inv(np.array(f["t_wc"], dtype=np.float64).reshape(4, 4)))
    return vol.extract_triangle_mesh(), len(frames)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dump")
    ap.add_argument("ours")
    ap.add_argument("--voxel", type=float, default=0.02)
    ap.add_argument("--truncation", type=float, default=0.08)
    ap.add_argument("--max-depth", type=float, default=4.0)
    ap.add_argument("--samples", type=int, default=200000)
    ap.add_argument("--open3d-out", help="also write Open3D's mesh here (PLY)")
    a = ap.parse_args()
    ref, frames = open3d_mesh(a.dump, a.voxel, a.truncation, a.max_depth)
    if a.open3d_out:
        o3d.io.write_triangle_mesh(a.open3d_out, ref)
    ours = o3d.io.read_triangle_mesh(a.ours)
    o3d.utility.random.seed(0)
    pa = np.asarray(ours.sample_points_uniformly(a.samples).points)
    pb = np.asarray(ref.sample_points_uniformly(a.samples).points)

    def to_points(points, other):
        tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(other)))
        return np.array([np.sqrt(tree.search_knn_vector_3d(p, 1)[2][0]) for p in points[:: max(1, len(points) // 20000)]])

    def to_surface(points, mesh):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()

    def summary(ab, ba):
        out = {"mean_m": float((ab.mean() + ba.mean()) / 2)}
        for name, d in (("ours_to_open3d", ab), ("open3d_to_ours", ba)):
            out[name] = {"mean_m": float(d.mean()), "median_m": float(np.median(d)), "p95_m": float(np.percentile(d, 95)),
                         "beyond_1cm": float((d > 0.01).mean()), "beyond_2cm": float((d > 0.02).mean()), "beyond_4cm": float((d > 0.04).mean())}
        return out

    print(json.dumps({
        "open3d": o3d.__version__, "frames": frames, "voxel_m": a.voxel, "truncation_m": a.truncation,
        "ours_triangles": len(ours.triangles), "open3d_triangles": len(ref.triangles),
        "triangle_ratio": len(ours.triangles) / max(1, len(ref.triangles)),
        "ours_vertices": len(ours.vertices), "ours_has_colours": ours.has_vertex_colors(),
        "chamfer_points": summary(to_points(pa, pb), to_points(pb, pa)),
        "chamfer_surface": summary(to_surface(pa, ref), to_surface(pb, ours)),
    }, indent=1))


if __name__ == "__main__":
    main()
