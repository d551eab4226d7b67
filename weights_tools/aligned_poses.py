#!/usr/bin/env python3
"""A copy of a SLAM dump, or of a 7-Scenes-layout folder, whose poses are photometrically aligned with the ground-truth depth:
each keyframe's pose relative to the previous one is refined by direct image alignment (affine
brightness, Huber, coarse to fine) using the sensor depth of the keyframe, and the refined relative
poses are chained from the first keyframe. An oracle, not a method: it tells how much of the window's
loss on real keyframes comes from pose error that photometry sees (MODEL_CARD.md, session 27).
Prints each pair's correction (rotation, translation) and photometric error before and after.

    python3 weights_tools/aligned_poses.py ../shared/data/tum_fr1_rpy_orbslam3 OUT_DIR --sequence ../shared/data/tum_fr1_rpy
    python3 weights_tools/aligned_poses.py ../shared/data/tum_fr3_cabinet OUT_DIR     (a 7-Scenes-layout folder)
"""
import argparse
import csv
import os
import shutil
import struct
import zlib

import numpy as np
import torch
import torch.nn.functional as F

from slam_dump_with_gt_poses import write_dump_with_poses


def read_gray_png(path):
    """An 8- or 16-bit grayscale, non-interlaced PNG as a float64 array (the sequences' images; no PIL here)."""
    data = open(path, "rb").read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG file")
    pos, idat, w = 8, b"", 0
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            w, h, bits, color, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if color != 0 or bits not in (8, 16) or interlace:
                raise ValueError(f"{path}: only 8/16-bit grayscale non-interlaced PNGs are read")
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    bpp = bits // 8
    stride = w * bpp
    raw = zlib.decompress(idat)
    out = np.zeros((h, stride), dtype=np.int64)
    prev = np.zeros(stride, dtype=np.int64)
    for y in range(h):
        f, line = raw[y * (stride + 1)], np.frombuffer(raw, np.uint8, stride, y * (stride + 1) + 1).astype(np.int64)
        cur = np.zeros(stride, dtype=np.int64)
        if f in (0, 2):
            cur = (line + (prev if f == 2 else 0)) & 255
        else:  # sub, average and Paeth depend on the decoded left neighbour: byte by byte
            for x in range(stride):
                left = cur[x - bpp] if x >= bpp else 0
                up, ul = prev[x], (prev[x - bpp] if x >= bpp else 0)
                if f == 1:
                    pred = left
                elif f == 3:
                    pred = (left + up) // 2
                else:
                    pa, pb, pc = abs(up - ul), abs(left - ul), abs(left + up - 2 * ul)
                    pred = left if pa <= pb and pa <= pc else (up if pb <= pc else ul)
                cur[x] = (line[x] + pred) & 255
        out[y], prev = cur, cur
    if bpp == 2:
        out = out[:, 0::2] * 256 + out[:, 1::2]
    return out.astype(np.float64)


def skew(v):
    z = torch.zeros((), dtype=v.dtype)
    return torch.stack([torch.stack([z, -v[2], v[1]]), torch.stack([v[2], z, -v[0]]), torch.stack([-v[1], v[0], z])])


def pyramid(img, levels):
    out = [img]
    for _ in range(levels - 1):
        out.append(F.avg_pool2d(out[-1], 2))
    return out


def align(gray_ref, depth_ref, gray_tgt, k, t_tgt_ref, levels=3, iters=60, huber=0.04):
    """Refine T_tgt<-ref (4x4) so that gray_tgt(project(T X_ref)) ~ a gray_ref + b at the valid depths."""
    g_ref = pyramid(gray_ref[None, None], levels)
    d_ref = [depth_ref[None, None]]
    for _ in range(levels - 1):  # the nearest valid depth per 2x2 block: min keeps holes from averaging in
        d = d_ref[-1]
        d_ref.append(-F.max_pool2d(-torch.where(d > 0, d, torch.full_like(d, 1e9)), 2))
    g_tgt = pyramid(gray_tgt[None, None], levels)
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    ab = torch.tensor([1.0, 0.0], dtype=torch.float64, requires_grad=True)
    r0 = torch.tensor(t_tgt_ref[:3, :3])
    t0 = torch.tensor(t_tgt_ref[:3, 3])

    def cost(level):
        s = 2 ** level
        fx, fy, cx, cy = k[0] / s, k[1] / s, (k[2] + 0.5) / s - 0.5, (k[3] + 0.5) / s - 0.5
        gr, dr, gt = g_ref[level][0, 0], d_ref[level][0, 0], g_tgt[level]
        h, w = gr.shape
        v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
        valid = (dr > 0.1) & (dr < 6.0)
        z = torch.where(valid, dr, torch.ones_like(dr))
        x = torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1).reshape(-1, 3)
        r = torch.linalg.matrix_exp(skew(xi[:3])) @ r0
        p = x @ r.T + (t0 + xi[3:])
        pu = fx * p[:, 0] / p[:, 2] + cx
        pv = fy * p[:, 1] / p[:, 2] + cy
        inside = valid.reshape(-1) & (p[:, 2] > 0.1) & (pu > 1) & (pu < w - 2) & (pv > 1) & (pv < h - 2)
        grid = torch.stack([(pu + 0.5) / w * 2 - 1, (pv + 0.5) / h * 2 - 1], -1).reshape(1, h, w, 2)
        warped = F.grid_sample(gt, grid, mode="bilinear", align_corners=False).reshape(-1)
        res = (ab[0] * warped + ab[1] - gr.reshape(-1))[inside]
        a = res.abs()
        rho = torch.where(a < huber, 0.5 * a * a, huber * (a - 0.5 * huber))
        return rho.mean(), a.mean().item(), int(inside.sum())

    with torch.no_grad():
        _, before, _ = cost(0)
    for level in reversed(range(levels)):
        opt = torch.optim.LBFGS([xi, ab], lr=1, max_iter=iters, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            c, _, _ = cost(level)
            c.backward()
            return c
        saved = (xi.detach().clone(), ab.detach().clone())
        try:
            opt.step(closure)
        except IndexError:  # torch's strong-Wolfe search fails on some flat costs: keep the level's start
            print(f"  level {level}: the line search failed; the level's start is kept", flush=True)
            with torch.no_grad():
                xi.copy_(saved[0])
                ab.copy_(saved[1])
    with torch.no_grad():
        _, after, n = cost(0)
        r = torch.linalg.matrix_exp(skew(xi[:3])) @ r0
        out = np.eye(4)
        out[:3, :3] = r.numpy()
        out[:3, 3] = (t0 + xi[3:]).numpy()
    angle = float(np.degrees(np.linalg.norm(xi[:3].detach().numpy())))
    shift = float(np.linalg.norm(xi[3:].detach().numpy()))
    return out, before, after, angle, shift, n


def sparse_depth(gray, depth, cell):
    """The depth at one pixel per cell x cell block, the one with the largest image gradient among
    those with a valid depth (as a sparse SLAM system's points sit on corners), 0 elsewhere."""
    gx = torch.zeros_like(gray)
    gy = torch.zeros_like(gray)
    gx[:, 1:-1] = gray[:, 2:] - gray[:, :-2]
    gy[1:-1] = gray[2:] - gray[:-2]
    score = torch.where((depth > 0.1) & (depth < 6.0), gx * gx + gy * gy, torch.full_like(gray, -1.0))
    h, w = gray.shape
    hc, wc = h // cell, w // cell
    blocks = score[:hc * cell, :wc * cell].reshape(hc, cell, wc, cell).permute(0, 2, 1, 3).reshape(hc, wc, -1)
    best, idx = blocks.max(-1)
    out = torch.zeros_like(depth)
    for by in range(hc):
        for bx in range(wc):
            if best[by, bx] >= 0:
                y, x = by * cell + int(idx[by, bx]) // cell, bx * cell + int(idx[by, bx]) % cell
                out[y, x] = depth[y, x]
    return out


def align_chain(poses, images, k, names, cell=0):
    """Refined camera-to-world poses: each one's pose relative to the previous refined by `align`
    (its own depth, the previous image), chained from the first, which stays as it is."""
    aligned = [poses[0]]
    prev = images(0)
    stats = []
    for i in range(1, len(poses)):
        cur = images(i)
        depth = sparse_depth(cur[0], cur[1], cell) if cell else cur[1]
        t_new, before, after, angle, shift, n = align(cur[0], depth, prev[0], k, np.linalg.inv(poses[i - 1]) @ poses[i])
        aligned.append(aligned[-1] @ t_new)
        stats.append((angle, shift, before, after))
        print(f"{names[i]}: rotation {angle:.3f} deg, translation {100 * shift:.2f} cm, "
              f"photometric |r| {before:.4f} -> {after:.4f} ({n} px)", flush=True)
        prev = cur
    s = np.array(stats)
    print(f"correction median rotation {np.median(s[:, 0]):.3f} deg (p90 {np.percentile(s[:, 0], 90):.3f}), "
          f"translation {100 * np.median(s[:, 1]):.2f} cm (p90 {100 * np.percentile(s[:, 1], 90):.2f}); "
          f"photometric |r| median {np.median(s[:, 2]):.4f} -> {np.median(s[:, 3]):.4f}")
    return aligned


def read_camera(folder):
    lines = [l for l in open(os.path.join(folder, "camera.txt")) if l.strip() and not l.lstrip().startswith("#")]
    fx, fy, cx, cy, _, _, scale = [float(v) for v in lines[0].split()[:7]]
    return (fx, fy, cx, cy), scale


def copy_files_but_poses(src, out):
    os.makedirs(out, exist_ok=True)
    for name in os.listdir(src):
        if not name.endswith(".pose.txt") and os.path.isfile(os.path.join(src, name)):
            shutil.copy(os.path.join(src, name), out)


def slam_dump(dump, sequence, out, cell):
    k, scale = read_camera(sequence)
    frames = {}
    for line in open(os.path.join(sequence, "associations.txt")):
        p = line.split()
        if len(p) >= 4:
            frames[p[0]] = (os.path.join(sequence, p[1]), os.path.join(sequence, p[3]))
    rows = list(csv.DictReader(open(os.path.join(dump, "keyframes.csv"))))
    poses = [np.array([[float(r[f"T_wc_{i}{j}"]) for j in range(4)] for i in range(4)]) for r in rows]

    def images(i):
        g, d = frames[rows[i]["timestamp"]]
        return torch.tensor(read_gray_png(g) / 255.0), torch.tensor(read_gray_png(d) / scale)
    aligned = align_chain(poses, images, k, [f"kf {r['kf_id']}" for r in rows], cell)
    write_dump_with_poses(dump, out, rows, aligned)
    print(f"wrote {out}: {len(rows)} keyframes")


def seven_scenes_folder(folder, out, cell):
    k, scale = read_camera(folder)
    stems = sorted(n[:-len(".pose.txt")] for n in os.listdir(folder) if n.endswith(".pose.txt"))
    poses = [np.loadtxt(os.path.join(folder, f"{s}.pose.txt")) for s in stems]

    def images(i):
        base = os.path.join(folder, stems[i])
        return torch.tensor(read_gray_png(base + ".gray.png") / 255.0), torch.tensor(read_gray_png(base + ".depth.png") / scale)
    aligned = align_chain(poses, images, k, stems, cell)
    copy_files_but_poses(folder, out)
    for s, p in zip(stems, aligned):
        np.savetxt(os.path.join(out, f"{s}.pose.txt"), p)
    print(f"wrote {out}: {len(stems)} frames")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("input", help="a SLAM dump (keyframes.csv; needs --sequence) or a 7-Scenes-layout folder (frame-*.pose.txt)")
    ap.add_argument("out")
    ap.add_argument("--sequence", help="for a SLAM dump: the TUM folder whose gray and depth its keyframes' timestamps name")
    ap.add_argument("--sparse-cell", type=int, default=0, help="align with the depth at one pixel per CELL x CELL block "
                    "only (the strongest gradient with a valid depth: about what a sparse SLAM system's points give); "
                    "0: the whole depth map (the oracle)")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if os.path.isfile(os.path.join(a.input, "keyframes.csv")):
        if not a.sequence:
            ap.error(f"{a.input} is a SLAM dump: --sequence must name the TUM folder of its images")
        slam_dump(a.input, a.sequence, a.out, a.sparse_cell)
    elif any(n.endswith(".pose.txt") for n in os.listdir(a.input)):
        seven_scenes_folder(a.input, a.out, a.sparse_cell)
    else:
        ap.error(f"{a.input} holds neither keyframes.csv nor frame-*.pose.txt")


if __name__ == "__main__":
    main()
