"""Probe for issue [optimisation]: would a per-pixel code basis give the code authority?

The shipped decoder reaches level 0 through a 12x16 code grid, two bilinear upsamplings and sigmoid
gates, and its oracle (jacobian_rms.py: the code fitted to the ground truth) improves level-0 MAE by
0.01%. Here the trained network is frozen and a new level-0 head is trained on top of it:

    p(x) = p0(x) + sum_k c_k B_k(x),   B = conv(cat(feat0, input))   (32 basis maps, affine in c)

with the code fitted per image, `c = argmin sum Huber(B c - (p_gt - p0)) + prior |c|^2` over valid
pixels by reweighted least squares (`--huber 0`: plain least squares; the Gauss-Newton's zero-code
prior is 1), and the loss the L1 proximity error after
the fit (`--fit dense`), or with `c` fitted to the sparse points only and the loss on all pixels
(`--fit sparse`). Reported on the validation folder: level-0 depth MAE at code 0, at the dense
oracle code and at the sparse-fit code. Every op of this head exists in the runtime (concat,
conv2d, linear + reshape + nearest upsampling to broadcast the code, mul, conv1x1), so a head that
helps can become architecture v3 without a new kernel; nothing here is wired into the runtime yet.

    weights_tools/.venv/bin/python weights_tools/basis_probe.py WORK/checkpoints/ft_synth50/best.pt \
        --train WORK/shards2/7scenes WORK/shards2/hololens_office --val WORK/shards2/tum_fr3_cabinet
"""
import argparse
import json
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from export import load_checkpoint  # noqa: E402
from model import fit_code  # noqa: E402
from shards import ShardSet, depth_to_proximity  # noqa: E402


def gather(model, folders, limit, avg_depth, with_jacobian=False):
    """Frozen features of up to `limit` samples spread over `folders` (every shard's first rows):
    (feat [N, 21, H, W] f16 = feat0 + input, p0 [N, H, W], p_gt [N, H, W], mask [N, H, W],
    sparse target [N, H, W], sparse mask [N, H, W])."""
    per_folder = max(1, limit // len(folders))
    feats, p0s, gts, masks, sps, smasks, jacs = [], [], [], [], [], [], []
    with torch.no_grad():
        for folder in folders:
            s = ShardSet(folder, avg_depth=avg_depth, width=256, height=192)
            per_shard = max(1, per_folder // len(s.files))
            taken = 0
            for i in range(len(s.files)):
                if taken >= per_folder:
                    break
                arrays = s.read(i)
                n = min(per_shard, arrays["input"].shape[0], per_folder - taken)
                inp = torch.from_numpy(arrays["input"][:n].astype(np.float32))
                depth = arrays["depth"][:n].astype(np.float32)
                mask = arrays["mask"][:n].astype(np.float32)
                for j in range(0, n, 8):
                    env = model.features(inp[j:j + 8])
                    p0 = model.decode(env, torch.zeros(inp[j:j + 8].shape[0], model.code_size))[0]
                    feats.append(torch.cat([env["feat0"], inp[j:j + 8]], 1).half())
                    p0s.append(p0[:, 0])
                    if with_jacobian:
                        for r in range(inp[j:j + 8].shape[0]):
                            one = model.features(inp[j + r:j + r + 1])
                            jacs.append(model.jacobian_tangents(one)[0].reshape(1, model.code_size, *inp.shape[2:]).half())
                gts.append(torch.from_numpy(depth_to_proximity(depth, mask, avg_depth))[:, 0])
                masks.append(torch.from_numpy(mask)[:, 0])
                # input channels: gray, sparse proximity, error proximity, validity, interpolation
                sps.append(inp[:, 1])
                smasks.append(inp[:, 3])
                taken += n
    out = [torch.cat(x) for x in (feats, p0s, gts, masks, sps, smasks)]
    return out + [torch.cat(jacs)] if with_jacobian else out


def depth_of(p, a):
    return a / p.clamp(1e-3, 1.0) - a


def evaluate(head, data, prior, a, robust):
    feat, p0, gt, mask, sp, smask = data
    sums = {f"{m}_{k}": 0.0 for m in ("mae", "prox_l1") for k in ("code0", "dense_oracle", "sparse_fit")}
    with torch.no_grad():
        for i in range(0, feat.shape[0], 8):
            f, q0, g, m, s, sm = (x[i:i + 8] for x in data)
            basis = head(f.float())
            d_gt = depth_of(g, a)
            c_dense = fit_code(basis, (g - q0) * m, m, prior, robust)
            c_sparse = fit_code(basis, (s - q0) * sm, sm, prior, robust)
            for key, c in (("code0", None), ("dense_oracle", c_dense), ("sparse_fit", c_sparse)):
                p = q0 if c is None else q0 + (basis * c[:, :, None, None]).sum(1)
                per_image = lambda e: ((e.abs() * m).sum((1, 2)) / m.sum((1, 2)).clamp_min(1)).sum().item()  # noqa: E731
                sums[f"mae_{key}"] += per_image(depth_of(p, a) - d_gt)
                sums[f"prox_l1_{key}"] += per_image(p - g)
    out = {k: v / feat.shape[0] for k, v in sums.items()}
    for m in ("mae", "prox_l1"):
        out[f"{m}_dense_oracle_ratio"] = out[f"{m}_dense_oracle"] / out[f"{m}_code0"]
        out[f"{m}_sparse_fit_ratio"] = out[f"{m}_sparse_fit"] / out[f"{m}_code0"]
    return out


def shipped_decoder_bounds(model, folder, limit, prior, a, robust):
    """evaluate()'s numbers with B = the shipped decoder's J0 = dp0/dc on the same samples."""
    data = gather(model, [folder], limit, a, with_jacobian=True)
    jac = data.pop()
    # evaluate() calls head(features): pass each sample's position and look its Jacobian up.
    positions = torch.arange(jac.shape[0]).reshape(-1, 1, 1, 1).half()
    return evaluate(lambda pos: jac[pos[:, 0, 0, 0].long()].float(), [positions] + data[1:], prior, a, robust)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("--train", nargs="+", required=True)
    ap.add_argument("--val", required=True)
    ap.add_argument("--train-samples", type=int, default=384)
    ap.add_argument("--val-samples", type=int, default=64)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--kernel", type=int, default=3, choices=[1, 3])
    ap.add_argument("--basis", type=int, default=32, help="code size (basis maps)")
    ap.add_argument("--prior", type=float, default=1.0)
    ap.add_argument("--fit", choices=["dense", "sparse"], default="dense")
    ap.add_argument("--huber", type=float, default=0.002, help="robust fit threshold (proximity); 0: least squares")
    ap.add_argument("--avg-depth", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--unfreeze", action="store_true",
                    help="train the network with the head (lr --net-lr), loss = L1 after the fit + L1 at code 0")
    ap.add_argument("--net-lr", type=float, default=1e-4)
    ap.add_argument("--out", help="JSON report")
    ap.add_argument("--save", help="torch.save the trained head (and, with --unfreeze, the network) here")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    model = load_checkpoint(args.checkpoint, 192, 256).eval()
    t0 = time.time()
    train = gather(model, args.train, args.train_samples, args.avg_depth)
    val = gather(model, [args.val], args.val_samples, args.avg_depth)
    print(f"features: {train[0].shape[0]} train, {val[0].shape[0]} val samples in {time.time() - t0:.0f} s", flush=True)
    report_base = shipped_decoder_bounds(model, args.val, args.val_samples, args.prior, args.avg_depth, args.huber)
    print("the shipped decoder's own J0, same fits:", json.dumps(report_base), flush=True)
    head = nn.Conv2d(train[0].shape[1], args.basis, args.kernel, padding=args.kernel // 2)
    nn.init.normal_(head.weight, std=0.01)
    nn.init.zeros_(head.bias)
    report = {"args": vars(args), "shipped_decoder": report_base, "before": evaluate(head, val, args.prior, args.avg_depth, args.huber)}
    print("untrained head:", json.dumps(report["before"]), flush=True)
    groups = [{"params": head.parameters(), "lr": args.lr}]
    if args.unfreeze:
        # The inputs again (the features change with the network): gray..interpolation channels
        # are the last 5 of the stored features.
        model.train()
        groups.append({"params": model.parameters(), "lr": args.net_lr})
    opt = torch.optim.Adam(groups)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    n = train[0].shape[0]
    for step in range(args.steps):
        idx = torch.randint(0, n, (args.batch,))
        f, q0, g, m, s, sm = (x[idx] for x in train)
        if args.unfreeze:
            inp = f[:, -5:].float()
            env = model.features(inp)
            q0 = model.decode(env, torch.zeros(inp.shape[0], model.code_size))[0][:, 0]
            f = torch.cat([env["feat0"], inp], 1)
        basis = head(f.float())
        if args.fit == "dense":
            c = fit_code(basis, (g - q0) * m, m, args.prior, args.huber)
        else:
            c = fit_code(basis, (s - q0) * sm, sm, args.prior, args.huber)
        p = q0 + (basis * c[:, :, None, None]).sum(1)
        loss = ((p - g).abs() * m).sum() / m.sum().clamp_min(1)
        if args.unfreeze:
            loss = loss + ((q0 - g).abs() * m).sum() / m.sum().clamp_min(1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == args.steps - 1:
            print(f"step {step}: loss {loss.item():.5f} ({time.time() - t0:.0f} s)", flush=True)
    if args.unfreeze:
        # Features, p0 and so the code-0 MAE change with the network: gather them again.
        model.eval()
        val = gather(model, [args.val], args.val_samples, args.avg_depth)
        train = gather(model, args.train, 64, args.avg_depth)
        report["unfrozen_decoder"] = shipped_decoder_bounds(model, args.val, args.val_samples, args.prior, args.avg_depth, args.huber)
        print("the trained network's own J0:", json.dumps(report["unfrozen_decoder"]), flush=True)
    report["after"] = evaluate(head, val, args.prior, args.avg_depth, args.huber)
    report["train_after"] = evaluate(head, [x[:64] for x in train], args.prior, args.avg_depth, args.huber)
    report["seconds"] = time.time() - t0
    print("trained head, validation:", json.dumps(report["after"]), flush=True)
    print("trained head, training samples:", json.dumps(report["train_after"]), flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(report, fh, indent=1)
    if args.save:
        torch.save({"head": head.state_dict(), "model": model.state_dict() if args.unfreeze else None, "args": vars(args)}, args.save)


if __name__ == "__main__":
    main()
