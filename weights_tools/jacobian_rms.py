"""The code's authority: rms of J = dp/dc per pyramid level (proximity per unit code), the rms depth
change in metres for a unit code, and the oracle: the level-0 depth MAE at the code that best fits
the ground truth (least squares on p0 + J c - p_gt over valid pixels, with the zero-code prior
|c|^2) against the MAE at code 0. No multi-view optimisation can beat the oracle with this decoder.
Session 2 found J0 rms 2.3e-5 for v2: the code cannot move full-resolution depth.

    weights_tools/.venv/bin/python weights_tools/jacobian_rms.py CKPT.pt [CKPT2.pt ...] \
        --val WORK/shards2/tum_fr3_cabinet --samples 8
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from export import load_checkpoint  # noqa: E402
from shards import ShardSet  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--val", required=True)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--avg-depth", type=float, default=2.0)
    ap.add_argument("--prior", type=float, default=1.0, help="weight of |c|^2 in the oracle fit (the GN's zero-code prior is 1)")
    args = ap.parse_args()
    s = ShardSet(args.val, avg_depth=args.avg_depth, reproj_avg_px=1.0, width=256, height=192)
    shard = s.read(0)
    inp = torch.from_numpy(shard["input"][: args.samples].astype(np.float32))
    depth_gt = torch.from_numpy(shard["depth"][: args.samples].astype(np.float32))
    out = {}
    for ck in args.checkpoints:
        model = load_checkpoint(ck, 192, 256).eval()
        rms, depth_rms = [0.0] * 3, 0.0
        mae0, mae_oracle = 0.0, 0.0
        with torch.no_grad():
            for i in range(inp.shape[0]):
                env = model.features(inp[i:i + 1])
                jac = model.jacobian_tangents(env)
                p0 = model.decode(env, torch.zeros(1, model.code_size))[0][0, 0]
                for l in range(3):
                    rms[l] += jac[l].pow(2).mean().item() / inp.shape[0]
                # |dd/dp| = a / p^2: the depth change of a unit step along each code axis
                dd = jac[0] * (args.avg_depth / p0.clamp_min(1e-3) ** 2)
                depth_rms += dd.pow(2).mean().item() / inp.shape[0]
                # oracle code: min |J c - (p_gt - p0)|^2 + |c|^2 over valid pixels (float64)
                d = depth_gt[i, 0]
                valid = (d > 0) & torch.isfinite(d)
                p_gt = args.avg_depth / (d[valid] + args.avg_depth)
                a = jac[0][:, valid].double().T
                r = (p_gt - p0[valid]).double()
                c = torch.linalg.solve(a.T @ a + args.prior * torch.eye(a.shape[1], dtype=a.dtype) + 1e-12 * torch.eye(a.shape[1], dtype=a.dtype), a.T @ r)
                p_c = (p0[valid].double() + a @ c).clamp(1e-3, 1.0)
                depth_of = lambda p: args.avg_depth / p - args.avg_depth  # noqa: E731
                mae0 += (depth_of(p0[valid].double().clamp(1e-3, 1.0)) - d[valid]).abs().mean().item() / inp.shape[0]
                mae_oracle += (depth_of(p_c) - d[valid]).abs().mean().item() / inp.shape[0]
        out[ck] = {"J_rms": [r ** 0.5 for r in rms], "depth_m_per_unit_code_rms": depth_rms ** 0.5,
                   "mae_code0": mae0, "mae_oracle_code": mae_oracle, "oracle_ratio": mae_oracle / max(mae0, 1e-12)}
        print(ck, json.dumps(out[ck]), flush=True)


if __name__ == "__main__":
    main()
