#!/usr/bin/env python3
"""The flip average in the twin, on shard folders: the code-0 MAE of the network, of the mean of its
proximity for the input and for the mirror image (mirrored back: what `Network::flip_average` does
at run time), of that mean weighted by 1/b, and of the interpolation channel.

    python weights_tools/flip_average_check.py WEIGHTS SHARDS [SHARDS ...]

WEIGHTS: runtime weights (.safetensors) or a training checkpoint. Use validation folders only."""
import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from train import FILL_CHANNEL, MemoryShards, depth_of_prox, load_weights_or_checkpoint  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("weights")
    ap.add_argument("shards", nargs="+")
    ap.add_argument("--avg-depth", type=float, default=2.0, help="the proximity constant a (train.py's)")
    ap.add_argument("--reproj-avg-px", type=float, default=1.0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_weights_or_checkpoint(args.weights)
    a = args.avg_depth
    for folder in args.shards:
        val = MemoryShards.tree(folder, a, args.reproj_avg_px)
        sums = {"plain": 0.0, "flip_mean": 0.0, "flip_mean_by_1/b": 0.0, "interp": 0.0}
        count = 0.0
        with torch.inference_mode():
            for i in range(0, len(val), 8):
                inp, depth = val.batch(np.arange(i, min(i + 8, len(val))))
                mask = (depth > 0).float()
                zero = inp.new_zeros(inp.shape[0], model.code_size)
                env, env_m = model.features(inp), model.features(inp.flip(-1))
                p, p_m = model.decode(env, zero)[0], model.decode(env_m, zero)[0].flip(-1)
                b, b_m = torch.exp(env[model.logb_names[0]]), torch.exp(env_m[model.logb_names[0]]).flip(-1)
                for name, q in (("plain", p), ("flip_mean", 0.5 * (p + p_m)), ("flip_mean_by_1/b", (p / b + p_m / b_m) / (1 / b + 1 / b_m)),
                                ("interp", inp[:, FILL_CHANNEL:FILL_CHANNEL + 1])):
                    sums[name] += float(((depth_of_prox(q, a) - depth).abs() * mask).sum())
                count += float(mask.sum())
        ratios = " ".join(f"{k} {v / count:.4f} m" for k, v in sums.items())
        print(f"{os.path.basename(folder.rstrip('/'))}: {ratios}; flip_mean / plain {sums['flip_mean'] / sums['plain']:.4f}", flush=True)


if __name__ == "__main__":
    main()
