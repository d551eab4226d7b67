"""The code's authority: rms of J = dp/dc per pyramid level (proximity per unit code), and the rms
depth change in metres for a unit code, over validation samples. Session 2 found J0 rms 2.3e-5 for v2:
the code then cannot move full-resolution depth, so multi-view refinement cannot help.

    weights_tools/.venv/bin/python weights_tools/jacobian_rms.py CKPT.pt [CKPT2.pt ...] \
        --val /work/shards2/tum_fr3_cabinet --samples 8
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
    args = ap.parse_args()
    s = ShardSet(args.val, avg_depth=args.avg_depth, reproj_avg_px=1.0, width=256, height=192)
    inp = torch.from_numpy(s.read(0)["input"][: args.samples].astype(np.float32))
    out = {}
    for ck in args.checkpoints:
        model = load_checkpoint(ck, 192, 256).eval()
        rms, depth_rms = [0.0] * 3, 0.0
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
        out[ck] = {"J_rms": [r ** 0.5 for r in rms], "depth_m_per_unit_code_rms": depth_rms ** 0.5}
        print(ck, json.dumps(out[ck]), flush=True)


if __name__ == "__main__":
    main()
