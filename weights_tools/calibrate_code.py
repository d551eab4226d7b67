#!/usr/bin/env python3
"""Calibrates a per-pixel code basis (architecture v4) so that the runtime's unit zero-code prior means
what it says: the codes that fit the ground truth become N(0, I) distributed.

Per training sample, the code is fitted to the ground truth at level 0 (model.fit_code: Huber, with a
negligible prior, --prior: the code the data alone asks for), and the second moment of those codes,
C = E[c c^T], is whitened away: with C = L L^T, the basis becomes B' = B L (basis0's output channels mixed by L), so the same
depth corrections take the codes c' = L^-1 c, whose second moment is the identity. p(c) = p0 + B c
is unchanged in what it can express; only the code's units change (exactly, since basis0 is a conv
without activation). The spread is then measured again on held-out samples (--val), which the
whitening never saw:

    weights_tools/.venv/bin/python weights_tools/calibrate_code.py CKPT --train WORK/shards_synth \
        --train WORK/shards/hololens_office --val WORK/shards/tum_fr3_cabinet --out CKPT_CALIBRATED

With a prior that matters the fit is not scale-free (a basis scaled down makes the prior win), so the
calibration uses the data-dominated fit, and the report also gives the spread under the runtime's
unit prior after calibration (`after_unit_prior`), which is below 1 where the data leaves a code
dimension undetermined. Prints the fitted codes' rms before and after (train and validation) and
writes the calibrated checkpoint (same format as train.py's, so `train.py --ship` exports it).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from export import load_checkpoint  # noqa: E402
from model import fit_code  # noqa: E402
from train import MemoryShards, prox_of_depth  # noqa: E402


@torch.no_grad()
def fitted_codes(model, sets, per_set: int, prior: float, huber: float, batch: int = 4) -> torch.Tensor:
    """Codes fitted to the ground truth of `per_set` samples of each shard set (evenly spaced), [S, K]."""
    out = []
    for s in sets:
        idx = np.linspace(0, len(s) - 1, min(per_set, len(s))).round().astype(int)
        for i in range(0, len(idx), batch):
            inp, depth = s.batch(idx[i:i + batch])
            mask = (depth > 0).to(torch.float32)
            g = prox_of_depth(depth, mask, 2.0)
            env = model.features(inp)
            p0 = model.decode(env, inp.new_zeros(inp.shape[0], model.code_size))[0][:, 0]
            jac = model.batch_jacobian(env)[0]
            m0 = mask[:, 0]
            out.append(fit_code(jac, (g[:, 0] - p0) * m0, m0, prior, huber))
    return torch.cat(out)


def whiten_basis(model, second_moment: torch.Tensor) -> torch.Tensor:
    """basis0 <- basis0 L with second_moment = L L^T; returns L."""
    l = torch.linalg.cholesky(second_moment.double())
    w, b = model.get_parameter("basis0.weight"), model.get_parameter("basis0.bias")
    with torch.no_grad():
        # output channel j of the new basis = sum_k L[k, j] (old channel k)
        w.copy_(torch.einsum("kj,kchw->jchw", l, w.double()).to(w.dtype))
        b.copy_(torch.einsum("kj,k->j", l, b.double()).to(b.dtype))
    return l


def spread(c: torch.Tensor) -> dict:
    rms = c.pow(2).mean(dim=0).sqrt()
    return {"rms": float(c.pow(2).mean().sqrt()), "rms_per_dim_min": float(rms.min()),
            "rms_per_dim_max": float(rms.max()), "mean_abs_mean": float(c.mean(dim=0).abs().mean())}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--train", action="append", required=True, help="shard folder (or folder of scene folders)")
    ap.add_argument("--val", action="append", required=True, help="held-out shard folder, for the check")
    ap.add_argument("--out", required=True)
    ap.add_argument("--per-set", type=int, default=256, help="samples per --train folder")
    ap.add_argument("--prior", type=float, default=1e-4, help="prior of the calibration fit (negligible)")
    ap.add_argument("--huber", type=float, default=0.002)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_checkpoint(args.checkpoint, 192, 256).eval()
    if not any(n["name"] == "basis0" for n in model.nodes) or not any(n["name"] == "y1" for n in model.nodes):
        raise SystemExit(f"{args.checkpoint}: not an architecture v4 network (no pooled basis0)")
    train = [MemoryShards.tree(f, 2.0, 1.0) for f in args.train]
    val = [MemoryShards.tree(f, 2.0, 1.0) for f in args.val]
    c_train = fitted_codes(model, train, args.per_set, args.prior, args.huber)
    c_val = fitted_codes(model, val, args.per_set, args.prior, args.huber)
    report = {"before": {"train": spread(c_train), "val": spread(c_val)}, "samples": {"train": len(c_train), "val": len(c_val)}}
    second = (c_train.T.double() @ c_train.double()) / len(c_train)
    # a ridge of 1e-6 of the mean variance keeps the factor finite if a dimension is unused
    second = second + 1e-6 * second.diag().mean() * torch.eye(second.shape[0], dtype=second.dtype)
    l = whiten_basis(model, second)
    report["whitening_scale"] = {"diag_min": float(l.diag().min()), "diag_max": float(l.diag().max())}
    report["after"] = {"train": spread(fitted_codes(model, train, args.per_set, args.prior, args.huber)),
                       "val": spread(fitted_codes(model, val, args.per_set, args.prior, args.huber))}
    report["after_unit_prior"] = {"val": spread(fitted_codes(model, val, args.per_set, 1.0, args.huber))}
    print(json.dumps(report, indent=1))
    ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    sd = ck["model"] if isinstance(ck, dict) and "model" in ck else ck
    sd = dict(sd)
    for k in ("basis0.weight", "basis0.bias"):
        sd[k] = model.get_parameter(k).detach().clone()
    out = dict(ck) if isinstance(ck, dict) and "model" in ck else {"arch": model.arch}
    out["model"] = sd
    out["code_calibration"] = report
    torch.save(out, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
