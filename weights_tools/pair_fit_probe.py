#!/usr/bin/env python3
"""What the photometric code fit does on held-out view pairs (weights_tools/factors.py).

For `--count` fixed pairs of a ViewPairs folder (shards of rendered scenes, crop probability 0) and a
v3/v4 runtime weights file: the photometric cost at the code fitted to the ground truth against code
0's, then per Gauss-Newton step from code 0 (factors.photometric_gauss_newton: the window's prior and
damping, the samples valid at code 0 kept) the cost, the level-0 depth MAE against code 0's (mean of
the pairs' ratios and pooled), and the code's norm; last, the cosine between the photometric code
and the ground-truth one.

    python weights_tools/pair_fit_probe.py --weights FILE --pairs DIR [--huber 0.02] [--prior 1] [--gaps 2,4,6]
        [--sigma 0.02 [--misregistration 1]] [--brightness]

--sigma adds the runtime's photometric uncertainty term (GaussNewtonOptions::photometric_uncertainty,
with the network's level-0 log b); the last line then also gives the worst pair.
"""
import argparse
import sys

import numpy as np
import torch

from factors import ViewPairs, image_level, photometric, photometric_gauss_newton, sample_grid
from model import fit_code
from train import depth_of_prox, load_weights_or_checkpoint, prox_of_depth


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--pairs", required=True)
    ap.add_argument("--huber", type=float, default=0.1)
    ap.add_argument("--prior", type=float, default=1.0)
    ap.add_argument("--gaps", default="2,4,6")
    ap.add_argument("--count", type=int, default=16)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--avg-depth", type=float, default=2.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sigma", type=float, default=0.0, help="the uncertainty term's image noise (0: off)")
    ap.add_argument("--misregistration", type=float, default=0.0, help="the term's misregistration (pixels)")
    ap.add_argument("--brightness", action="store_true", help="fit each pair's affine brightness (the window's default)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    a = args.avg_depth
    model = load_weights_or_checkpoint(args.weights)
    pairs = ViewPairs(args.pairs, a, 1.0, gaps=tuple(int(g) for g in args.gaps.split(",")))
    n = min(args.count, len(pairs))
    b = pairs.batch(np.random.default_rng(0).choice(len(pairs), n, replace=False))
    with torch.no_grad():
        env = model.features(b["input"])
        p0 = model.decode(env, torch.zeros(n, model.code_size))[0][:, 0]
        basis = model.batch_jacobian(env)[0]
        depth = b["depth"]
        mask = (depth > 0).float()
        u, v = sample_grid(192, 256, 2)
        pix = (v * 256 + u).long()
        li, lj = image_level(b["input"][:, 0]), image_level(b["gray_j"])

        def factor(c):
            p = (p0 + (basis * c[:, :, None, None]).sum(1)).reshape(n, -1)[:, pix]
            return photometric(li, lj, p, u, v, b["rot"], b["trans"], b["intrinsics"], a, args.huber, 1.0)

        def cost(c, keep):
            f = factor(c)
            e = f["e"].abs()
            huber = torch.where(e <= args.huber, 0.5 * e * e, args.huber * (e - 0.5 * args.huber))
            return (huber * (keep & f["valid"])).sum(1)

        def mae(c):
            p = p0 + (basis * c[:, :, None, None]).sum(1)
            return ((depth_of_prox(p[:, None], a) - depth).abs() * mask).sum((1, 2, 3)) / mask.sum((1, 2, 3))

        zero = torch.zeros(n, basis.shape[1])
        keep = factor(zero)["valid"]
        c_gt = fit_code(basis, (prox_of_depth(depth, mask, a)[:, 0] - p0) * mask[:, 0], mask[:, 0], args.prior, 0.002)
        e0, m0 = cost(zero, keep), mae(zero)
        print("photometric cost at the ground-truth code / at code 0, per pair:", (cost(c_gt, keep) / e0).numpy().round(3))
        print(f"MAE at the ground-truth code / code 0: pooled {float(mae(c_gt).sum() / m0.sum()):.4f}")
        c = zero
        log_b = [env[k] for k in model.logb_names][0][:, 0]
        sigma = args.sigma if args.sigma > 0 else None
        steps = photometric_gauss_newton(p0, basis, b["input"][:, 0], b["gray_j"], b["rot"], b["trans"], b["intrinsics"],
                                         a, prior=args.prior, iterations=args.steps, huber=args.huber, log_b=log_b,
                                         sigma=sigma, pixels=args.misregistration, brightness=args.brightness)
        for step, c in enumerate(steps):
            m = mae(c)
            print(f"step {step}: cost / cost at code 0 {float((cost(c, keep) / e0).mean()):.3f}, MAE / code 0's: mean "
                  f"{float((m / m0).mean()):.4f}, pooled {float(m.sum() / m0.sum()):.4f}; |c| {float(c.norm(dim=1).mean()):.3f}")
        print(f"worst pair: MAE / code 0's {float((m / m0).max()):.3f}")
        cos = (c * c_gt).sum(1) / (c.norm(dim=1) * c_gt.norm(dim=1)).clamp_min(1e-12)
        print("cosine(photometric code, ground-truth code):", cos.numpy().round(2))


if __name__ == "__main__":
    sys.exit(main())
