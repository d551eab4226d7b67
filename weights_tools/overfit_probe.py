#!/usr/bin/env python3
"""Can the v2 architecture beat the interpolation at depth edges at all? A capacity probe, not a
training run: it fits the network at code 0 to a few training samples (no augmentation, no VAE,
edge-weighted L1 in depth, train.py's l1_depth_term) and reports, on those same samples, the MAE of
the network and of its interpolation input, overall and at depth edges (train.py's
depth_edge_weights: the `edge` class of `codemapping eval`). If the edge MAE cannot fall well below
the interpolation's even on the samples it is fitted to, the limit is the architecture or its input,
not data or training time. Nothing here is validation: the samples are training data.

  python weights_tools/overfit_probe.py --shards SHARDS/hololens_office --samples 32 --steps 1500 \\
      --init assets/weights/codemapping_v2.safetensors --out WORK/overfit.csv
(`--init scratch`: the fresh residual initialisation instead of the committed weights.)
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from model import CodeVAE, FILL_CHANNEL, init_weights, residual_init  # noqa: E402
from train import MemoryShards, depth_edge_weights, depth_of_prox, l1_depth_term, load_runtime_weights  # noqa: E402


@torch.no_grad()
def measure(model: CodeVAE, inp: torch.Tensor, depth: torch.Tensor, a: float) -> dict:
    """MAE (m) of the network at code 0 and of the interpolation channel, overall and at edges."""
    model.eval()
    mask = (depth > 0).float()
    edge = (depth_edge_weights(depth, mask, 1.0) > 1.0).float() * mask
    out = {"net": 0.0, "interp": 0.0, "net_edge": 0.0, "interp_edge": 0.0}
    for i in range(0, inp.shape[0], 8):
        x, d, m, e = inp[i:i + 8], depth[i:i + 8], mask[i:i + 8], edge[i:i + 8]
        env = model.features(x)
        p = model.decode(env, x.new_zeros(x.shape[0], model.code_size))[0]
        err_net = (depth_of_prox(p, a) - d).abs()
        err_interp = (depth_of_prox(x[:, FILL_CHANNEL:FILL_CHANNEL + 1], a) - d).abs()
        out["net"] += float((err_net * m).sum())
        out["interp"] += float((err_interp * m).sum())
        out["net_edge"] += float((err_net * e).sum())
        out["interp_edge"] += float((err_interp * e).sum())
    model.train()
    n, ne = float(mask.sum()), float(edge.sum())
    return {"net": out["net"] / n, "interp": out["interp"] / n, "net_edge": out["net_edge"] / ne,
            "interp_edge": out["interp_edge"] / ne, "edge_share": ne / n}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shards", required=True, help="a training shard folder")
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--edge-weight", type=float, default=4.0)
    ap.add_argument("--init", default="assets/weights/codemapping_v2.safetensors", help="runtime weights, or 'scratch'")
    ap.add_argument("--avg-depth", type=float, default=2.0)
    ap.add_argument("--reproj-avg-px", type=float, default=1.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--every", type=int, default=100, help="steps between measurements")
    ap.add_argument("--out", required=True, help="CSV of the measurements")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    a = args.avg_depth
    data = MemoryShards(args.shards, a, args.reproj_avg_px, args.samples)
    inp = torch.from_numpy(data.input.astype(np.float32))
    depth = torch.from_numpy(data.depth.astype(np.float32))
    model = CodeVAE(192, 256, with_vae=True)
    init_weights(model)
    residual_init(model)
    if args.init != "scratch":
        load_runtime_weights(model, args.init)
    model.vae = None
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    rng = np.random.default_rng(0)
    rows = []
    t0 = time.time()
    with open(args.out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "seconds", "net_mae", "interp_mae", "net_edge_mae", "interp_edge_mae", "edge_share"])
        for step in range(args.steps + 1):
            if step % args.every == 0 or step == args.steps:
                m = measure(model, inp, depth, a)
                row = [step, round(time.time() - t0, 1), m["net"], m["interp"], m["net_edge"], m["interp_edge"], m["edge_share"]]
                w.writerow(row)
                f.flush()
                rows.append(row)
                print(f"step {step}: net/interp {m['net'] / m['interp']:.4f}, at edges {m['net_edge'] / m['interp_edge']:.4f} "
                      f"({m['edge_share']:.1%} of pixels), {time.time() - t0:.0f} s", flush=True)
            if step == args.steps:
                break
            idx = rng.choice(inp.shape[0], size=min(args.batch, inp.shape[0]), replace=False)
            x, d = inp[idx], depth[idx]
            mask = (d > 0).float()
            env = model.features(x)
            p = model.decode(env, x.new_zeros(x.shape[0], model.code_size))[0]
            loss = l1_depth_term(p, d, mask, depth_edge_weights(d, mask, args.edge_weight), a)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()


if __name__ == "__main__":
    main()
