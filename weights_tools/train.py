#!/usr/bin/env python3
"""Train the codemapping CodeVAE (architecture v1, 256x192) on training-shard folders.

    weights_tools/.venv/bin/python weights_tools/train.py \
        --train WORK/shards/7scenes:1 --train WORK/shards/hololens_office:1 \
        --val WORK/shards/tum_fr3_cabinet --out WORK/checkpoints/run1 --minutes 50

Each `--train FOLDER[:WEIGHT[:MAX]]` is a shard folder written by `codemapping make-training-data`, or a
folder of such folders (one per `codemapping synth` scene; the first MAX by name when given) read as one
source; a batch draws its samples from the sources with probability proportional to WEIGHT (default 1),
uniformly within one.
All shards are held in memory (as stored, F16), about 0.54 MB per sample. Before loading, the shards'
provenance is checked (provenance.py): no training shard may come from the validation set's source or a
--holdout folder, directly or through the textures of a synthetic scene.

Per step: random horizontal flip, gray gain/bias jitter, depth-scale augmentation (GT depth and the
sparse depths multiplied by one s per sample, log-uniform in [--scale-min, --scale-max]; the sparse
proximity channel is recomputed from d = a/p - a where the validity channel is set), then the VAE pass
(encoder -> mu, logvar -> sampled code -> decoder) and the loss of DESIGN.md: Laplace NLL
|p - p_gt| / b + log b summed over valid pixels at every level, plus KL of the code. With
--zero-code-weight w > 0 the NLL of the decoder at code 0 (what `single_view` evaluates) is added with
weight w; with --l1-weight w > 0, w x the scale-normalised L1 in depth at code 0 (the error `codemapping
eval` measures), weighted 1 + --edge-weight within 2 px of ground-truth depth jumps (eval's edge class)
(+ --far-weight beyond 3 m, eval's far class).

With --code0-only (v2) there is no VAE encoder at all: the loss is the NLL of the code-0 prediction at every
level plus the L1 term. Single view is the code-0 prediction, and a fine-tune from runtime weights otherwise
starts with a fresh encoder whose random codes pull the decoder (the first 20-40 minutes of sessions 7-9's
runs made validation worse).

Validation: --val, and each --val-extra folder (e.g. rendered scenes of a seed no training used), report
the MAE of the code-0 prediction, of the interpolation, and both within 2 px of a ground-truth depth jump
(eval's `edge` rule). With --val-extra, best.pt keeps the lowest mean over the validation sets of
network MAE / interp MAE, so that one Kinect scene does not choose the weights alone; with --best-by worst,
the lowest of the largest such ratio (e.g. validation sets with few points beside the usual ones).

With --arch-version 3 (the per-pixel code basis, ARCHITECTURE.md) training starts from a checkpoint
(--init: v2 weights are upgraded by model.upgrade_v2_to_v3) and has no VAE encoder: per image the code
is fitted to the ground truth at level 0 (Huber IRLS with the zero-code prior, --fit-prior,
--fit-huber), and the loss is the NLL at code 0 plus --fit-weight x the error at the fitted code at
every level. Validation adds the MAE at that fitted code (the oracle), and best.pt keeps the lowest
mean of the code-0 and oracle MAE.

With --pairs (v3/v4; [code-authority] item 2) each step also draws --pair-batch view pairs of rendered
scenes (factors.ViewPairs: frames 2, 4 or 6 apart, exact poses, no flips, the same brightness and
scale change for both views), fits view i's code by the runtime's photometric factor against view j
(factors.fit_code_photometric: --pair-iterations Gauss-Newton steps from code 0 at level 0, every
--pair-step pixels, --pair-prior, --pair-huber) and adds --pair-weight x the error at that code at every
level. With --val-pairs, validation reports the held-out pairs' MAE at code 0 and at that code, and
best.pt keeps the lowest of the latter.

Adam; learning rate: linear warm-up over --warmup steps, then cosine decay from --lr to --lr-min over
the wall-time budget (--minutes; the schedule follows elapsed training time, so a resumed run continues
where it stopped; a step that takes more than 10x the median of the last 50, as when the process is
paused with SIGSTOP for a benchmark, counts as that median, from the 11th step on). Validation every
--val-every seconds: MAE in metres of the zero-code level-0 prediction on the --val folder (all
samples, no augmentation); the best-on-validation weights are kept in best.pt.

Output folder (--out, keep it out of git): last.pt (resumable: model, optimiser, step, elapsed time, RNG),
best.pt, train.csv (per step), val.csv (per validation), loss.png (if matplotlib is installed).
`--resume` continues from last.pt; `--init CKPT` starts from a checkpoint's weights with a fresh optimiser
and schedule.

Shipping (no training):
    weights_tools/.venv/bin/python weights_tools/train.py --ship WORK/checkpoints/v1/best.pt \
        --val WORK/shards/tum_fr3_cabinet
writes assets/weights/codemapping_v2.safetensors (F16 when the f16 quantisation error of the twin is below
0.9 x --f16-tol at every level, else F32) and tests/fixtures/shipped_expected.safetensors (the expected
outputs of tests/net_shipped.rs); see ship().
"""
from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from model import (CodeVAE, FILL_CHANNEL, init_weights, loss as vae_loss, LEVELS, gt_pyramid, residual_init,  # noqa: E402
                   add_basis_hidden, fit_code, is_basis_parameter, upgrade_v2_to_v3, upgrade_v2_to_v4,
                   v4_fix_code_path)
from shards import ShardSet  # noqa: E402
from factors import ViewPairs, fit_code_photometric  # noqa: E402
from provenance import check as check_provenance, LeakError, parse_train, shard_folders  # noqa: E402


# Where the network trains (--device); shards stay in host memory and batches move there.
DEVICE = torch.device("cpu")
# Ground truth beyond this depth (m) is eval's `far` class (src/eval/classes.rs FAR_DEPTH).
FAR_DEPTH = 3.0


# --------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------
class MemoryShards:
    """All samples of one shard folder in memory: input [S,4,H,W], depth [S,1,H,W] (stored dtypes)."""

    def __init__(self, folder: str, avg_depth: float, reproj_avg_px: float, max_samples: int = 0):
        s = ShardSet(folder, avg_depth=avg_depth, reproj_avg_px=reproj_avg_px, width=256, height=192)
        inputs, depths = [], []
        n = 0
        for i in range(len(s.files)):
            a = s.read(i)
            inputs.append(a["input"])
            d = a["depth"]
            d = np.where(np.isfinite(d) & (d > 0) & (d < 60.0), d, 0).astype(d.dtype)
            depths.append(d)
            n += a["input"].shape[0]
            if max_samples and n >= max_samples:
                break
        self.input = np.concatenate(inputs)
        self.depth = np.concatenate(depths)
        # The interpolation channel's fill (`make-training-data --input-fill`); one per run.
        self.input_fill = s.metadata.get("input_fill", "linear")
        if max_samples:
            self.input, self.depth = self.input[:max_samples], self.depth[:max_samples]
        self.folder = folder
        self.metadata = s.metadata

    def __len__(self):
        return self.input.shape[0]

    @classmethod
    def tree(cls, folder: str, avg_depth: float, reproj_avg_px: float, max_samples: int = 0,
             max_subfolders: int = 0):
        """A shard folder, or a folder of shard folders (e.g. one per `codemapping synth` scene,
        sorted by name, the first `max_subfolders` of them when > 0) read as one source."""
        folders = shard_folders(folder, max_subfolders)
        if folders == [folder]:
            return cls(folder, avg_depth, reproj_avg_px, max_samples)
        parts = [cls(f, avg_depth, reproj_avg_px, max_samples) for f in folders]
        check_one_input_fill(parts)
        parts[0].input = np.concatenate([p.input for p in parts])
        parts[0].depth = np.concatenate([p.depth for p in parts])
        parts[0].folder = folder
        return parts[0]

    def batch(self, idx):
        inp = torch.from_numpy(self.input[idx].astype(np.float32))
        depth = torch.from_numpy(self.depth[idx].astype(np.float32))
        return inp, depth


class DiskShards:
    """MemoryShards' interface over the shard files themselves: a batch reads only its rows (safetensors
    slices, through the page cache), so a training set may be larger than memory. Opening checks each
    folder's index and each file's input and depth shapes against it (MemoryShards, which reads every
    file whole, also checks each file's metadata and mask)."""

    def __init__(self, folder: str, avg_depth: float, reproj_avg_px: float, max_subfolders: int = 0):
        from safetensors import safe_open
        self.rows = []  # (file, row in file)
        self.metadata, self.input_fill = None, None
        for f in shard_folders(folder, max_subfolders):
            s = ShardSet(f, avg_depth=avg_depth, reproj_avg_px=reproj_avg_px, width=256, height=192)
            fill = s.metadata.get("input_fill", "linear")
            if self.input_fill is not None and fill != self.input_fill:
                raise SystemExit(f"{folder}: its shard folders mix input fills ({self.input_fill}, {fill} in {f})")
            self.metadata, self.input_fill = s.metadata, fill
            for path, count in zip(s.files, s.counts):
                with safe_open(path, "np") as h:
                    shapes = {n: h.get_slice(n).get_shape() for n in ("input", "depth")}
                if shapes["input"][0] != count or shapes["depth"][0] != count or shapes["input"][2:] != [192, 256]:
                    raise SystemExit(f"{path}: tensor shapes {shapes} do not match its index ({count} samples, 192x256)")
                self.rows += [(path, j) for j in range(count)]
        self.folder = folder

    def __len__(self):
        return len(self.rows)

    def batch(self, idx):
        from safetensors import safe_open
        inputs, depths = [], []
        for i in idx:
            path, j = self.rows[int(i)]
            with safe_open(path, "np") as h:
                inputs.append(h.get_slice("input")[j:j + 1].astype(np.float32))
                depths.append(h.get_slice("depth")[j:j + 1].astype(np.float32))
        depth = np.concatenate(depths)
        depth = np.where(np.isfinite(depth) & (depth > 0) & (depth < 60.0), depth, 0).astype(np.float32)
        return torch.from_numpy(np.concatenate(inputs)), torch.from_numpy(depth)


def check_one_input_fill(sets) -> str:
    """The one interpolation-channel fill of `sets` (MemoryShards); shards of two fills are an error:
    the network learns one, and its weights' `input_fill` metadata names it to the runtime."""
    fills = sorted({s.input_fill for s in sets})
    if len(fills) != 1:
        raise SystemExit("shards of different input fills mixed: " +
                         ", ".join(f"{s.folder}: {s.input_fill}" for s in sets))
    return fills[0]


def augment(inp: torch.Tensor, depth: torch.Tensor, a: float, rng: np.random.Generator, args, pair=None):
    """In place on float32 batch tensors; returns (inp, depth, mask). With `pair` (a ViewPairs batch),
    view j's gray gets view i's brightness change and the translation its depth scale, and nothing is
    flipped, so that the two views stay consistent."""
    n = inp.shape[0]
    flip = rng.random(n) < 0.5
    if pair is None and flip.any():
        fi = torch.from_numpy(np.nonzero(flip)[0])
        inp[fi] = inp[fi].flip(-1)
        depth[fi] = depth[fi].flip(-1)
    gain = torch.from_numpy(rng.uniform(1 - args.gain_jitter, 1 + args.gain_jitter, n).astype(np.float32))
    bias = torch.from_numpy(rng.uniform(-args.bias_jitter, args.bias_jitter, n).astype(np.float32))
    inp[:, 0] = (inp[:, 0] * gain[:, None, None] + bias[:, None, None]).clamp(0.0, 1.0)
    if pair is not None:
        pair["gray_j"] = (pair["gray_j"] * gain[:, None, None] + bias[:, None, None]).clamp(0.0, 1.0)
    if args.scale_max > args.scale_min:
        s = np.exp(rng.uniform(math.log(args.scale_min), math.log(args.scale_max), n)).astype(np.float32)
        s = torch.from_numpy(s)[:, None, None]
        # p = a / (d + a) -> a / (s d + a) = p / (s (1 - p) + p): exact for the sparse points, and
        # for the interpolation channel too (linear interpolation in inverse depth commutes with s).
        for ch, valid in ((1, inp[:, 3] > 0), (FILL_CHANNEL, inp[:, FILL_CHANNEL] > 0)):
            p = inp[:, ch]
            inp[:, ch] = torch.where(valid, p / (s * (1 - p) + p).clamp_min(1e-12), torch.zeros_like(p))
        depth.mul_(s[:, None])
        if pair is not None:
            pair["trans"] = pair["trans"] * s[:, :, 0]
    mask = (depth > 0).to(torch.float32)
    return inp, depth, mask


def parse_crop(text: str, args):
    """--crop HxW -> (H, W), or None when empty."""
    if not text:
        return None
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--crop {text!r}: expected HxW, e.g. 96x128")
    if h <= 0 or w <= 0 or h % 16 or w % 16 or h > 192 or w > 256:
        raise SystemExit(f"--crop {text}: H and W must be positive multiples of 16, at most 192x256")
    if not args.code0_only or args.arch_version != 2 or args.pairs:
        raise SystemExit("--crop needs v2 with --code0-only (and no --pairs)")
    return h, w


def depth_edge_weights(depth: torch.Tensor, mask: torch.Tensor, edge_weight: float, jump: float = 0.10,
                       radius: int = 2) -> torch.Tensor:
    """Per-pixel weights [N,1,H,W]: 1 + edge_weight within `radius` px (a (2r+1)^2 window) of a ground-truth
    depth jump of more than `jump` of the nearer depth between valid 4-neighbours: the `edge` class of
    `codemapping eval` (src/eval/classes.rs), where interpolation errs most."""
    d, v = depth[:, 0], mask[:, 0] > 0
    near = torch.zeros_like(v)
    for dim in (1, 2):
        a, b = d.narrow(dim, 1, d.shape[dim] - 1), d.narrow(dim, 0, d.shape[dim] - 1)
        both = v.narrow(dim, 1, d.shape[dim] - 1) & v.narrow(dim, 0, d.shape[dim] - 1)
        j = both & ((a - b).abs() > jump * torch.minimum(a, b))
        near.narrow(dim, 1, d.shape[dim] - 1).logical_or_(j)
        near.narrow(dim, 0, d.shape[dim] - 1).logical_or_(j)
    k = 2 * radius + 1
    near = torch.nn.functional.max_pool2d(near[:, None].float(), k, stride=1, padding=radius)
    return 1.0 + edge_weight * near


def l1_depth_term(prox0: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, weights: torch.Tensor, a: float):
    """Scale-normalised L1 in depth at code 0: sum over valid pixels of w |d - d_gt| / mean(d_gt), mean over
    the batch (the MAE that `codemapping eval` measures, made independent of the scene's scale)."""
    scale = (depth * mask).sum(dim=(1, 2, 3)) / mask.sum(dim=(1, 2, 3)).clamp_min(1.0)
    err = (depth_of_prox(prox0, a) - depth).abs() * weights * mask
    return (err.sum(dim=(1, 2, 3)) / scale.clamp_min(1e-3)).mean()


def prox_of_depth(depth, mask, a):
    return torch.where(mask > 0, a / (depth + a), torch.zeros_like(depth))


def depth_of_prox(p, a):
    p = p.clamp(1e-3, 1.0 - 1e-6)
    return a / p - a


# --------------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------------
def has_code_basis(model: CodeVAE) -> bool:
    return any(n["op"] == "code_basis" for n in model.nodes)


def extra_val_sources(folders) -> list:
    """The sources of extra validation folders (folders of scene folders too), held out from training."""
    from provenance import read_provenance
    out = []
    for folder in folders:
        for f in shard_folders(folder, 0):
            prov = read_provenance(f)
            out.append(prov["source"] if prov else f)
    return out


def prox_at_code(prox0, jac, c):
    """The proximity at code c at every level, p_l = p0_l + J_l c (the decoder is affine in the code)."""
    return [p[:, 0] + (j * c[:, :, None, None]).sum(1) for p, j in zip(prox0, jac)]


def fitted_code_error(fitted, logb, gts, masks):
    """The error at a fitted code, in the NLL's units: |p - p_gt| / b summed over every level's pixels,
    per image (b not trained by it)."""
    total = torch.zeros(())
    for p, lb, g, m in zip(fitted, logb, gts, masks):
        total = total + ((p[:, None] - g).abs() * torch.exp(-lb.detach()) * m).sum() / p.shape[0]
    return total


def fitted_prox(model: CodeVAE, env, prox0, prox_gt, mask, prior: float, huber: float):
    """v3's training objective: the code fitted per image to the ground truth at level 0 (robust, with
    the zero-code prior; model.fit_code), and the proximity it gives at every level (fine to coarse)."""
    jac = model.batch_jacobian(env)
    g0, m0 = prox_gt[:, 0], mask[:, 0]
    c = fit_code(jac[0], (g0 - prox0[0][:, 0]) * m0, m0, prior, huber)
    return prox_at_code(prox0, jac, c), c


def pair_fitted_prox(model: CodeVAE, env, prox0, pair, a: float, args):
    """[code-authority] item 2: view i's code fitted by the runtime's photometric factor against view j
    (factors.fit_code_photometric: Gauss-Newton from code 0 with the window's prior and weights),
    and the proximity it gives at every level."""
    jac = model.batch_jacobian(env)
    sigma = args.pair_uncertainty if args.pair_uncertainty > 0 else None
    log_b = env[model.logb_names[0]][:, 0]
    c = fit_code_photometric(prox0[0][:, 0], jac[0], env[model.input_name][:, 0], pair["gray_j"], pair["rot"],
                             pair["trans"], pair["intrinsics"], a, prior=args.pair_prior, step=args.pair_step,
                             iterations=args.pair_iterations, huber=args.pair_huber, log_b=log_b, sigma=sigma,
                             pixels=args.pair_misregistration, brightness=args.pair_brightness)
    return prox_at_code(prox0, jac, c), c


@torch.no_grad()
def validate_pairs(model: CodeVAE, pairs: ViewPairs, a: float, args, count: int = 48, batch: int = 8) -> dict:
    """Level-0 depth MAE of view i at code 0 and at the code its photometric factor against view j
    chooses (pair_fitted_prox), on `count` fixed pairs: what one pair of the window gains."""
    model.eval()
    idx_all = np.random.default_rng(0).choice(len(pairs), size=min(count, len(pairs)), replace=False)
    zero_sum = fit_sum = cnt = code_sq = 0.0
    for i in range(0, len(idx_all), batch):
        b = {k: v.to(DEVICE) for k, v in pairs.batch(idx_all[i:i + batch]).items()}
        inp, depth = b["input"], b["depth"]
        mask = (depth > 0).to(torch.float32)
        env = model.features(inp)
        prox = model.decode(env, inp.new_zeros(inp.shape[0], model.code_size))
        pf, c = pair_fitted_prox(model, env, prox, b, a, args)
        zero_sum += float(((depth_of_prox(prox[0], a) - depth).abs() * mask).sum())
        fit_sum += float(((depth_of_prox(pf[0][:, None], a) - depth).abs() * mask).sum())
        cnt += float(mask.sum())
        code_sq += float(c.pow(2).sum())
    model.train()
    return {"pair_zero_mae": zero_sum / cnt, "pair_fit_mae": fit_sum / cnt,
            "pair_code_rms": math.sqrt(code_sq / (len(idx_all) * model.code_size))}


@torch.no_grad()
def validate(model: CodeVAE, val: MemoryShards, a: float, batch: int = 8, fit_prior: float = 1.0,
             fit_huber: float = 0.002) -> dict:
    """Code-0 level-0 metrics on the validation folder; for v3 also `val_oracle_mae`, the MAE at the
    code fitted to the ground truth (fitted_prox): what the code can reach at best."""
    model.eval()
    oracle = has_code_basis(model)
    abs_sum, sq_sum, rel_sum, cnt, nll_sum, interp_sum, oracle_sum = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    edge_sum, edge_interp_sum, edge_cnt = 0.0, 0.0, 0.0
    far_sum, far_interp_sum, far_cnt = 0.0, 0.0, 0.0
    code_sq, code_n = 0.0, 0
    for i in range(0, len(val), batch):
        idx = np.arange(i, min(i + batch, len(val)))
        inp, depth = (t.to(DEVICE) for t in val.batch(idx))
        mask = (depth > 0).to(torch.float32)
        # Features once: the code-0 decode and (v3) the fitted code both use them.
        env = model.features(inp)
        prox = model.decode(env, inp.new_zeros(inp.shape[0], model.code_size))
        logb = [env[k] for k in model.logb_names]
        d = depth_of_prox(prox[0], a)
        err = (d - depth).abs() * mask
        abs_sum += float(err.sum())
        interp_err = (depth_of_prox(inp[:, FILL_CHANNEL:FILL_CHANNEL + 1], a) - depth).abs() * mask
        interp_sum += float(interp_err.sum())
        edge = (depth_edge_weights(depth, mask, 1.0) > 1.0).to(torch.float32) * mask
        edge_sum += float((err * edge).sum())
        edge_interp_sum += float((interp_err * edge).sum())
        edge_cnt += float(edge.sum())
        # eval's `far` class: beyond FAR_DEPTH and not an edge pixel
        far = (depth > FAR_DEPTH).to(torch.float32) * mask * (1.0 - edge)
        far_sum += float((err * far).sum())
        far_interp_sum += float((interp_err * far).sum())
        far_cnt += float(far.sum())
        sq_sum += float((err ** 2).sum())
        rel_sum += float((err / depth.clamp_min(1e-6) * mask).sum())
        cnt += float(mask.sum())
        g = prox_of_depth(depth, mask, a)
        nll_sum += float(((torch.abs(prox[0] - g) * torch.exp(-logb[0]) + logb[0]) * mask).sum())
        if oracle:
            pf, c = fitted_prox(model, env, prox, g, mask, fit_prior, fit_huber)
            oracle_sum += float(((depth_of_prox(pf[0][:, None], a) - depth).abs() * mask).sum())
            code_sq += float(c.pow(2).sum())
            code_n += c.numel()
    model.train()
    out = {"val_mae": abs_sum / cnt, "val_interp_mae": interp_sum / cnt, "val_rmse": math.sqrt(sq_sum / cnt), "val_absrel": rel_sum / cnt,
           "val_nll0_per_px": nll_sum / cnt,
           "val_edge_mae": edge_sum / max(edge_cnt, 1.0), "val_edge_interp_mae": edge_interp_sum / max(edge_cnt, 1.0),
           "val_far_mae": far_sum / max(far_cnt, 1.0), "val_far_interp_mae": far_interp_sum / max(far_cnt, 1.0)}
    if oracle:
        out["val_oracle_mae"] = oracle_sum / cnt
        # rms per dimension of the codes fitted to the ground truth: ~1 when the runtime's unit prior
        # means what it says
        out["val_code_rms"] = math.sqrt(code_sq / max(code_n, 1))
    return out


def val_sparse_baseline(val: MemoryShards, a: float) -> dict:
    """MAE of the sparse points themselves on the validation set (context for the number above)."""
    abs_sum, cnt = 0.0, 0.0
    for i in range(len(val)):
        inp, depth = val.batch(np.array([i]))
        m = (inp[:, 3:4] > 0) & (depth > 0)
        d = depth_of_prox(inp[:, 1:2], a)
        abs_sum += float(((d - depth).abs() * m).sum())
        cnt += float(m.sum())
    return {"sparse_mae": abs_sum / max(cnt, 1)}


# --------------------------------------------------------------------------------------------------
# Checkpoints, plot
# --------------------------------------------------------------------------------------------------
def load_runtime_weights(model: CodeVAE, path: str):
    """Loads a runtime weights file (e.g. the committed assets/weights/codemapping_v2.safetensors) into the
    twin: every non-encoder tensor must be there with its shape and the architecture must be the model's;
    the VAE encoder (not in runtime files) keeps its fresh initialisation. Checkpoints do not survive a
    machine; the committed weights do."""
    from safetensors import safe_open
    with safe_open(path, framework="pt") as f:
        arch = json.loads(f.metadata()["codemapping.arch"])
        tensors = {k: f.get_tensor(k).to(torch.float32) for k in f.keys()}
    if arch != model.arch:
        raise SystemExit(f"{path}: its codemapping.arch is not this model's architecture")
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    missing = [k for k in missing if not k.startswith("vae.")]
    if missing or unexpected:
        raise SystemExit(f"{path}: does not fit the model: missing {missing}, unexpected {unexpected}")


def load_weights_or_checkpoint(path: str) -> CodeVAE:
    """The twin in eval mode, from runtime weights (`.safetensors`, e.g. weights_tools/candidates/: built
    from their own metadata) or from a training checkpoint."""
    if path.endswith(".safetensors"):
        model = CodeVAE(arch=json.loads(safe_metadata(path)["codemapping.arch"]), with_vae=False)
        load_runtime_weights(model, path)
    else:
        from export import load_checkpoint
        model = load_checkpoint(path, 192, 256)
    return model.eval()


def safe_metadata(path: str) -> dict:
    from safetensors import safe_open
    with safe_open(path, "pt") as f:
        return f.metadata() or {}


def save_ckpt(path, model, opt, state, args, ema=None):
    tmp = path + ".tmp"
    torch.save({"model": model.state_dict(), "arch": model.arch, "opt": opt.state_dict() if opt else None,
                "state": state, "args": vars(args), "ema": ema.state_dict() if ema is not None else None,
                "torch_rng": torch.get_rng_state()}, tmp)
    os.replace(tmp, path)


def plot(out_dir: str, png: str):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot", file=sys.stderr)
        return False
    tr = list(csv.DictReader(open(os.path.join(out_dir, "train.csv"))))
    vpath = os.path.join(out_dir, "val.csv")
    va = list(csv.DictReader(open(vpath))) if os.path.exists(vpath) else []
    fig, ax = plt.subplots(1, 2, figsize=(8, 3), dpi=80)
    st = np.array([int(r["step"]) for r in tr])
    px = np.array([float(r["nll_per_px"]) for r in tr])
    pz = np.array([float(r["nll0_zero_per_px"]) for r in tr])
    k = max(1, len(st) // 100)

    def smooth(y):
        if len(y) < k:
            return y
        return np.convolve(y, np.ones(k) / k, mode="valid")

    ax[0].plot(st, px, color="0.8", lw=0.5)
    ax[0].plot(st[k - 1:] if len(st) >= k else st, smooth(px), label="NLL/px (sampled code, 3 levels)")
    ax[0].plot(st[k - 1:] if len(st) >= k else st, smooth(pz), label="NLL/px level 0, code 0")
    ax[0].set_xlabel("step")
    ax[0].set_ylabel("Laplace NLL per valid pixel")
    ax[0].legend(fontsize=7)
    ax[0].grid(alpha=0.3)
    if va:
        ax[1].plot([int(r["step"]) for r in va], [float(r["val_mae"]) for r in va], "o-", ms=3,
                   label="network, code 0")
        ax[1].set_xlabel("step")
        ax[1].set_ylabel("validation MAE [m] (tum_fr3_cabinet)")
        ax[1].set_yscale("log")
        ax[1].grid(alpha=0.3)
        ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return True



# --------------------------------------------------------------------------------------------------
# Shipping: export the runtime weights and the parity fixture of tests/net_shipped.rs
# --------------------------------------------------------------------------------------------------
def rel_err(got: torch.Tensor, want: torch.Tensor) -> float:
    """max |got - want| / max |want|, as tests/common/mod.rs computes it."""
    return float((got.double() - want.double()).abs().max() / want.double().abs().max().clamp_min(1e-30))


def ship(args):
    """--ship CKPT: writes --ship-out (f16 when the f16-rounded weights reproduce the f32 twin within
    --f16-tol at every level on the fixture input, else f32) and --ship-fixture: one validation input
    (stored F16, exactly the shard's values), a code, and the twin's outputs computed in float64 from the
    trained float32 weights: fixture.prox0_{l}, fixture.logb{l} (code 0, every level) and
    fixture.prox_code{1,2} (at the code). So the Rust test on the f16 file checks quantisation and
    runtime together."""
    from export import export, save_safetensors
    model = load_weights_or_checkpoint(args.ship)
    val = MemoryShards(args.val, args.avg_depth, args.reproj_avg_px)
    inp16 = torch.from_numpy(val.input[args.ship_sample:args.ship_sample + 1].astype(np.float16))
    inp = inp16.double()
    g = torch.Generator().manual_seed(1234)
    code = (torch.randn(1, model.code_size, generator=g) * 0.5).float()
    m64 = CodeVAE(arch=model.arch, with_vae=False).double()
    m64.load_state_dict({k: v.double() for k, v in model.runtime_state_dict().items()})
    with torch.no_grad():
        p0, lb = m64(inp)
        pc, _ = m64(inp, code.double())
        # quantisation error alone: the twin on f16-rounded weights (computed in float64)
        m16 = CodeVAE(arch=model.arch, with_vae=False).double()
        m16.load_state_dict({k: v.half().double() for k, v in model.runtime_state_dict().items()})
        q0, qb = m16(inp)
        qc, _ = m16(inp, code.double())
    errs = {}
    for l in range(LEVELS):
        errs[f"prox0_{l}"] = rel_err(q0[l], p0[l])
        errs[f"logb{l}"] = rel_err(qb[l], lb[l])
        errs[f"prox_code{l}"] = rel_err(qc[l], pc[l])
    worst = max(errs.values())
    use_f16 = worst <= 0.9 * args.f16_tol  # the runtime itself adds ~1e-6 (measured); the test is deterministic
    print(f"f16 quantisation error (twin, float64): worst {worst:.2e} {json.dumps({k: float(f'{v:.3e}') for k, v in errs.items()})}")
    print(f"shipping {'f16' if use_f16 else 'f32'}")
    os.makedirs(os.path.dirname(os.path.abspath(args.ship_out)), exist_ok=True)
    export(model, args.ship_out, avg_depth=args.avg_depth, dtype=torch.float16 if use_f16 else torch.float32,
           reproj_avg_px=args.reproj_avg_px, input_fill=val.input_fill)
    t = {"fixture.input": inp16.contiguous(), "fixture.code": code.contiguous()}
    for l in range(LEVELS):
        t[f"fixture.prox0_{l}"] = p0[l].float()[0, 0].contiguous()
        t[f"fixture.logb{l}"] = lb[l].float()[0, 0].contiguous()
    for l in (1, 2):
        t[f"fixture.prox_code{l}"] = pc[l].float()[0, 0].contiguous()
    meta = {"weights": os.path.basename(args.ship_out), "weights_dtype": "F16" if use_f16 else "F32",
            "source": f"{val.metadata.get('sequence')} validation shard sample {args.ship_sample} (TUM RGB-D, CC BY 4.0)",
            "f16_quantisation_rel_err": json.dumps({k: float(f"{v:.3e}") for k, v in errs.items()}),
            "reference": "float64 twin (weights_tools/model.py) of the trained float32 weights"}
    save_safetensors(args.ship_fixture, t, meta)
    print(f"wrote {args.ship_out} ({os.path.getsize(args.ship_out)} bytes) and {args.ship_fixture} "
          f"({os.path.getsize(args.ship_fixture)} bytes)")

# --------------------------------------------------------------------------------------------------
# Main loop
# --------------------------------------------------------------------------------------------------
def counted_step_time(dt: float, recent: list[float]) -> float:
    """The part of a step's wall time that counts towards the budget and the schedule: the step's own
    time, or the median of the last 50 when it took more than 10x that (the process was paused, e.g.
    by SIGSTOP while a benchmark ran). `recent` is updated in place."""
    median = float(np.median(recent)) if len(recent) >= 10 else None
    counted = median if median is not None and dt > 10.0 * median else dt
    recent.append(counted)
    del recent[:-50]
    return counted


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train", action="append",
                    help="FOLDER[:WEIGHT[:MAX_SUBFOLDERS]]; FOLDER may hold shard folders (synth scenes)")
    ap.add_argument("--val", required=True, help="held-out shard folder (validation)")
    ap.add_argument("--val-extra", action="append", default=[],
                    help="a further held-out shard folder (or folder of scene folders); with any, best.pt keeps "
                         "the lowest mean over all validation sets of network MAE / interp MAE")
    ap.add_argument("--best-by", choices=["mean", "worst"], default="mean",
                    help="with --val-extra: best.pt keeps the lowest mean, or the lowest worst (largest), of the "
                         "validation sets' network MAE / interp MAE (worst: no set, e.g. few points, may get worse "
                         "for the others' gain)")
    ap.add_argument("--code0-only", action="store_true",
                    help="v2 without the VAE encoder: the loss is the NLL of the code-0 prediction at every level "
                         "(+ the L1 term); what single view uses, without a fresh encoder's random codes")
    ap.add_argument("--crop", default="",
                    help="HxW (multiples of 16, e.g. 96x128): train on a random window of each batch (offset a "
                         "multiple of 16; v2 with --code0-only), for more samples per second; validation stays on whole frames")
    ap.add_argument("--holdout", action="append", default=[],
                    help="dataset folder no training shard may come from, directly or through synth textures "
                         "(e.g. the evaluation sequence); the validation source is always held out")
    ap.add_argument("--out")
    ap.add_argument("--minutes", type=float, default=50.0, help="wall-time budget of the training loop")
    ap.add_argument("--max-steps", type=int, default=0)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--lr-min", type=float, default=2e-5)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--kl-weight", type=float, default=1.0)
    ap.add_argument("--zero-code-weight", type=float, default=1.0)
    ap.add_argument("--l1-weight", type=float, default=0.0,
                    help="weight of the scale-normalised L1 in depth at code 0 (l1_depth_term), beside the NLL")
    ap.add_argument("--edge-weight", type=float, default=0.0,
                    help="extra L1 weight within 2 px of ground-truth depth jumps > 10%% (depth_edge_weights)")
    ap.add_argument("--far-weight", type=float, default=0.0,
                    help="extra L1 weight where the (augmented) ground truth is beyond FAR_DEPTH, eval's far threshold "
                         "(the L1 term's per-pixel weight is 1 + edge + far)")
    ap.add_argument("--gain-jitter", type=float, default=0.2)
    ap.add_argument("--bias-jitter", type=float, default=0.1)
    ap.add_argument("--scale-min", type=float, default=0.5)
    ap.add_argument("--scale-max", type=float, default=2.0)
    ap.add_argument("--avg-depth", type=float, default=2.0)
    ap.add_argument("--reproj-avg-px", type=float, default=1.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="where the network trains: cpu, cuda, cuda:1, ...")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--val-every", type=float, default=240.0, help="seconds between validations")
    ap.add_argument("--ckpt-every", type=float, default=300.0, help="seconds between last.pt saves")
    ap.add_argument("--max-train-samples", type=int, default=0, help="per folder (0 = all; for smoke tests)")
    ap.add_argument("--train-from-disk", action="store_true",
                    help="read each training batch from the shard files instead of holding the training sets in memory "
                         "(for sets larger than memory; validation sets stay in memory)")
    ap.add_argument("--ema", type=float, default=0.0,
                    help="keep an exponential moving average of the weights with this decay per step (e.g. 0.999; 0 = off): "
                         "validation, best.pt and --ship then use the average")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--init", default="", help="start from this checkpoint's weights (fresh optimiser and schedule); "
                    "a .safetensors runtime file (the committed weights) gives all but the VAE encoder")
    ap.add_argument("--plot", default="", help="also write the loss plot here (e.g. weights_tools/plots/loss.png)")
    ap.add_argument("--ship", default="", help="checkpoint to export instead of training (see ship())")
    ap.add_argument("--ship-out", default="assets/weights/codemapping_v2.safetensors")
    ap.add_argument("--ship-fixture", default="tests/fixtures/shipped_expected.safetensors")
    ap.add_argument("--ship-sample", type=int, default=0, help="index of the validation sample in the fixture")
    ap.add_argument("--f16-tol", type=float, default=1e-3)
    ap.add_argument("--v4-objective", choices=["fit", "vae"], default="fit",
                    help="v4: 'fit' = v3's fitted-code objective (the code fitted to the ground truth per image), "
                         "'vae' = a conditional VAE (encoder, sampled code, KL)")
    ap.add_argument("--free-bits", type=float, default=0.0,
                    help="v4: KL per code dimension below this many nats (batch mean) is not penalised")
    ap.add_argument("--arch-version", type=int, default=2, choices=[2, 3, 4],
                    help="3: the per-pixel code basis (ARCHITECTURE.md), trained by the fitted-code objective "
                         "from a v2 checkpoint (--init); no VAE encoder")
    ap.add_argument("--freeze-trunk", action="store_true",
                    help="v4: train only the basis (and the VAE encoder): the code-0 prediction stays --init's")
    ap.add_argument("--basis-hidden", type=int, default=0,
                    help="v4: give a plain basis a hidden layer of this many channels (model.add_basis_hidden: "
                         "the network starts predicting exactly what --init does)")
    ap.add_argument("--fit-prior", type=float, default=1.0, help="v3: zero-code prior of the per-image code fit")
    ap.add_argument("--fit-huber", type=float, default=0.002, help="v3: Huber threshold of the fit (proximity)")
    ap.add_argument("--fit-weight", type=float, default=1.0, help="v3: weight of the fitted-code term")
    ap.add_argument("--basis-lr-mult", type=float, default=10.0, help="v3: learning-rate factor of the new basis convs")
    ap.add_argument("--pairs", default="", help="v3/v4: shard folders of rendered scenes (crop probability 0) whose "
                    "view pairs add the photometric objective: the code fitted by the runtime's photometric factor "
                    "(weights_tools/factors.py), and the error at it (MODEL_CARD.md, session 11)")
    ap.add_argument("--val-pairs", default="", help="held-out pair folder: validation reports the depth MAE at code 0 "
                    "and at the photometrically fitted code, and best.pt keeps the lowest of the latter")
    ap.add_argument("--pair-batch", type=int, default=4)
    ap.add_argument("--pair-weight", type=float, default=1.0)
    ap.add_argument("--pair-prior", type=float, default=1.0, help="the zero-code prior of the pair fit (the window's)")
    ap.add_argument("--pair-huber", type=float, default=0.1, help="its photometric Huber threshold (the window's "
                    "is 0.02 since session 12)")
    ap.add_argument("--pair-uncertainty", type=float, default=0.0, help="its photometric uncertainty term's image noise "
                    "(0: off; the window's default is 0.02, GaussNewtonOptions::window)")
    ap.add_argument("--pair-misregistration", type=float, default=0.0, help="the term's misregistration in level-0 "
                    "pixels (the window's default is 1)")
    ap.add_argument("--pair-brightness", action="store_true", help="fit each pair's affine brightness at code 0 "
                    "(factors.fit_brightness; the window's default since session 13)")
    ap.add_argument("--pair-step", type=int, default=2, help="its grid spacing at level 0")
    ap.add_argument("--pair-iterations", type=int, default=3)
    args = ap.parse_args(argv)
    if args.ship:
        torch.set_num_threads(args.threads)
        return ship(args)
    if not args.train or not args.out:
        ap.error("--train and --out are required for training")
    if not 0.0 <= args.ema < 1.0:
        ap.error(f"--ema {args.ema}: the decay must be in [0, 1)")

    torch.set_num_threads(args.threads)
    global DEVICE
    DEVICE = torch.device(args.device)
    os.makedirs(args.out, exist_ok=True)
    a = args.avg_depth
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)

    train_specs = [parse_train(t) for t in args.train]  # (folder, weight, max_subfolders)
    try:
        checked = [(folder, subs) for folder, _, subs in train_specs] + ([(args.pairs, 0)] if args.pairs else [])
        leak = check_provenance(checked, args.val,
                                args.holdout + extra_val_sources(args.val_extra + ([args.val_pairs] if args.val_pairs else [])))
    except LeakError as e:
        raise SystemExit(str(e))
    if leak["unchecked"]:
        print(f"provenance: {len(leak['unchecked'])} training shard folders record none (made before it was "
              f"recorded, e.g. {leak['unchecked'][0]}): not checked for overlap", flush=True)
    if not leak["validation_provenance"]:
        print(f"provenance: the validation folder {args.val} records none: training checked against "
              f"--holdout only", flush=True)

    t0 = time.time()
    sets, weights = [], []
    for folder, w, subs in train_specs:
        if args.train_from_disk:
            if args.max_train_samples:
                ap.error("--max-train-samples holds samples in memory; it does not go with --train-from-disk")
            sets.append(DiskShards(folder, a, args.reproj_avg_px, subs))
        else:
            sets.append(MemoryShards.tree(folder, a, args.reproj_avg_px, args.max_train_samples, subs))
        weights.append(w)
    probs = np.array(weights) / sum(weights)
    val = MemoryShards(args.val, a, args.reproj_avg_px)
    extra_vals = [MemoryShards.tree(f, a, args.reproj_avg_px) for f in args.val_extra]
    input_fill = check_one_input_fill(sets + [val] + extra_vals)
    print(f"loaded {[len(s) for s in sets]} training samples (weights {probs.round(3).tolist()}), "
          f"{len(val)} validation (+ {[len(v) for v in extra_vals]}), in {time.time() - t0:.1f} s", flush=True)
    base = val_sparse_baseline(val, a)
    if (args.pairs or args.val_pairs) and args.arch_version not in (3, 4):
        ap.error("--pairs and --val-pairs need a code basis (--arch-version 3 or 4)")
    pairs = ViewPairs(args.pairs, a, args.reproj_avg_px) if args.pairs else None
    val_pairs = ViewPairs(args.val_pairs, a, args.reproj_avg_px) if args.val_pairs else None
    if pairs or val_pairs:
        print(f"pairs: {len(pairs) if pairs else 0} for training, {len(val_pairs) if val_pairs else 0} held out", flush=True)

    v3 = args.arch_version == 3
    v4 = args.arch_version == 4
    fitted_objective = v3 or (v4 and args.v4_objective == "fit")
    crop = parse_crop(args.crop, args)
    if args.freeze_trunk and not v4:
        ap.error("--freeze-trunk goes with --arch-version 4")
    if args.basis_hidden and not v4:
        ap.error("--basis-hidden goes with --arch-version 4")
    if v4:
        if not args.init:
            ap.error("--arch-version 4 starts from a checkpoint (--init, v2 or v4)")
        from export import load_checkpoint
        if args.init.endswith(".safetensors"):
            # v4 runtime weights (e.g. weights_tools/candidates/) as they are; anything else must be v2
            start = load_weights_or_checkpoint(args.init)
        else:
            start = load_checkpoint(args.init, 192, 256)
        if "y1" in start.shapes:
            model = CodeVAE(arch=start.arch, with_vae=args.v4_objective == "vae")
            model.load_state_dict(start.state_dict(), strict=False)
        else:
            model = upgrade_v2_to_v4(start, basis_std=1e-3, with_vae=args.v4_objective == "vae",
                                     generator=torch.Generator().manual_seed(args.seed))
        if args.basis_hidden:
            if "bhid0" not in model.shapes:
                model = add_basis_hidden(model, args.basis_hidden, generator=torch.Generator().manual_seed(args.seed))
            elif model.shapes["bhid0"][0] != args.basis_hidden:
                ap.error(f"--basis-hidden {args.basis_hidden}: {args.init}'s basis already has a hidden layer of "
                         f"{model.shapes['bhid0'][0]} channels")
        print(f"v4 from {args.init}{' (trunk frozen)' if args.freeze_trunk else ''}"
              f"{', basis hidden layer ' + str(model.shapes['bhid0'][0]) if 'bhid0' in model.shapes else ''}", flush=True)

        def learns_as_basis(name):
            return is_basis_parameter(name) or name.startswith("vae.")
        basis = [p for n, p in model.named_parameters() if learns_as_basis(n)]
        rest = [p for n, p in model.named_parameters() if not learns_as_basis(n)]
        if args.freeze_trunk:
            # The code-0 prediction stays the --init weights' exactly; only the basis (and encoder) learn.
            for p in rest:
                p.requires_grad_(False)
            rest = []
        opt = torch.optim.Adam([{"params": rest, "lr_mult": 1.0}, {"params": basis, "lr_mult": args.basis_lr_mult}], lr=args.lr)
    elif v3:
        if not args.init:
            ap.error("--arch-version 3 starts from a checkpoint (--init, v2 or v3)")
        from export import load_checkpoint
        start = load_checkpoint(args.init, 192, 256)
        model = start if has_code_basis(start) else upgrade_v2_to_v3(start, generator=torch.Generator().manual_seed(args.seed))
        model.vae = None
        print(f"v3 from {args.init}", flush=True)
        basis = [p for n, p in model.named_parameters() if is_basis_parameter(n)]
        rest = [p for n, p in model.named_parameters() if not is_basis_parameter(n)]
        opt = torch.optim.Adam([{"params": rest, "lr_mult": 1.0}, {"params": basis, "lr_mult": args.basis_lr_mult}], lr=args.lr)
    else:
        model = CodeVAE(192, 256, with_vae=not args.code0_only)
        init_weights(model)
        residual_init(model)  # a fresh network predicts the interpolation channel
        with torch.no_grad():  # with a moderate b
            for l in range(LEVELS):
                model.get_parameter(f"logb{l}.bias").fill_(math.log(0.05))
        opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    state = {"step": 0, "elapsed": 0.0, "best_val_mae": float("inf"), "best_step": -1, "samples": 0}
    last_path, best_path = os.path.join(args.out, "last.pt"), os.path.join(args.out, "best.pt")
    if args.init and not (v3 or v4):  # v3 and v4 were built from --init above
        if args.init.endswith(".safetensors"):
            load_runtime_weights(model, args.init)
            print(f"initialised from {args.init} (runtime weights{'' if args.code0_only else '; fresh VAE encoder'})", flush=True)
        else:
            ck = torch.load(args.init, map_location="cpu", weights_only=False)
            weights = ck["model"]
            if args.code0_only:
                weights = {k: v for k, v in weights.items() if not k.startswith("vae.")}
            model.load_state_dict(weights)
            print(f"initialised from {args.init} (step {ck['state']['step']})", flush=True)
    model.to(DEVICE)  # in place: the optimiser's parameters are the moved ones
    ck = {}
    if args.resume and os.path.exists(last_path):
        ck = torch.load(last_path, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        state = ck["state"]
        torch.set_rng_state(ck["torch_rng"])
        rng = np.random.default_rng(args.seed + 1000003 * state["step"])
        print(f"resumed at step {state['step']}, {state['elapsed']:.0f} s trained", flush=True)
    # The weights' moving average, when asked for: what validation scores and best.pt keeps.
    ema = None
    if args.ema > 0:
        ema = copy.deepcopy(model).requires_grad_(False)
        if ck.get("ema") is not None:
            ema.load_state_dict(ck["ema"])
    scored = ema if ema is not None else model
    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump({"args": vars(args), "train_samples": [len(s) for s in sets], "val_samples": len(val),
                   "val_baseline": base,
                   "parameters_runtime": sum(v.numel() for v in model.runtime_state_dict().values()),
                   "parameters_total": sum(p.numel() for p in model.parameters())}, f, indent=1)

    tr_path, va_path = os.path.join(args.out, "train.csv"), os.path.join(args.out, "val.csv")
    tr_new = not (args.resume and os.path.exists(tr_path))
    trf = open(tr_path, "w" if tr_new else "a", newline="")
    trw = csv.writer(trf)
    if tr_new:
        trw.writerow(["step", "elapsed_s", "lr", "loss", "nll", "nll0", "nll1", "nll2", "kl", "nll0_zero",
                      "nll_per_px", "nll0_zero_per_px", "samples_per_s", "fit", "l1", "pair"])
    va_new = not (args.resume and os.path.exists(va_path))
    vaf = open(va_path, "w" if va_new else "a", newline="")
    vaw = csv.writer(vaf)
    if va_new:
        vaw.writerow(["step", "elapsed_s", "samples", "val_mae", "val_rmse", "val_absrel", "val_nll0_per_px",
                      "sparse_mae", "interp_mae", "oracle_mae", "edge_mae", "edge_interp_mae", "pair_zero_mae",
                      "pair_fit_mae", "pair_code_rms"])
    ve_path = os.path.join(args.out, "val_extra.csv")
    vef = open(ve_path, "w" if not (args.resume and os.path.exists(ve_path)) else "a", newline="")
    vew = csv.writer(vef)
    if vef.tell() == 0:
        vew.writerow(["step", "folder", "val_mae", "interp_mae", "edge_mae", "edge_interp_mae", "far_mae", "far_interp_mae"])

    def do_val():
        r = validate(scored, val, a, fit_prior=args.fit_prior, fit_huber=args.fit_huber)
        if val_pairs is not None:
            r.update(validate_pairs(scored, val_pairs, a, args))
        oracle = r.get("val_oracle_mae", float("nan"))
        vaw.writerow([state["step"], f"{state['elapsed']:.1f}", state["samples"], f"{r['val_mae']:.5f}",
                      f"{r['val_rmse']:.5f}", f"{r['val_absrel']:.5f}", f"{r['val_nll0_per_px']:.5f}",
                      f"{base['sparse_mae']:.5f}", f"{r['val_interp_mae']:.5f}", f"{oracle:.5f}",
                      f"{r['val_edge_mae']:.5f}", f"{r['val_edge_interp_mae']:.5f}",
                      *(f"{r.get(k, float('nan')):.5f}" for k in ("pair_zero_mae", "pair_fit_mae", "pair_code_rms"))])
        vaf.flush()
        ratios = [r["val_mae"] / r["val_interp_mae"]]
        for folder, v in zip(args.val_extra, extra_vals):
            e = validate(scored, v, a, fit_prior=args.fit_prior, fit_huber=args.fit_huber)
            ratios.append(e["val_mae"] / e["val_interp_mae"])
            vew.writerow([state["step"], folder, f"{e['val_mae']:.5f}", f"{e['val_interp_mae']:.5f}",
                          f"{e['val_edge_mae']:.5f}", f"{e['val_edge_interp_mae']:.5f}",
                          f"{e['val_far_mae']:.5f}", f"{e['val_far_interp_mae']:.5f}"])
            print(f"[val] {folder}: MAE {e['val_mae']:.4f} m / interp {e['val_interp_mae']:.4f} = "
                  f"{ratios[-1]:.4f}; edge {e['val_edge_mae'] / max(e['val_edge_interp_mae'], 1e-12):.4f}, "
                  f"far {e['val_far_mae'] / max(e['val_far_interp_mae'], 1e-12):.4f} x interp", flush=True)
        vef.flush()
        # v3 is kept by the mean of the code-0 and the oracle MAE: single view needs the first,
        # the window optimisation the second.
        if val_pairs is not None:
            # What the window does with the code: the held-out pairs' error at the fitted code.
            score = r["pair_fit_mae"]
        elif v3 or v4:
            score = 0.5 * (r["val_mae"] + oracle)
        elif extra_vals:
            score = float(np.max(ratios)) if args.best_by == "worst" else float(np.mean(ratios))
        else:
            score = r["val_mae"]
        if score < state["best_val_mae"]:
            state["best_val_mae"], state["best_step"] = score, state["step"]
            save_ckpt(best_path, scored, None, state, args)
        if val_pairs is not None:
            print(f"[val] pairs: MAE at code 0 {r['pair_zero_mae']:.4f} m, at the photometric fit {r['pair_fit_mae']:.4f} "
                  f"({r['pair_fit_mae'] / r['pair_zero_mae']:.4f}x), its codes' rms {r['pair_code_rms']:.3f}", flush=True)
        if v3 or v4:
            print(f"[val] oracle MAE {oracle:.4f} m ({oracle / r['val_mae']:.3f} of code 0), fitted codes' rms "
                  f"{r['val_code_rms']:.3f}", flush=True)
        print(f"[val] step {state['step']} elapsed {state['elapsed']:.0f}s MAE {r['val_mae']:.4f} m "
              f"(interp {r['val_interp_mae']:.4f}; edge {r['val_edge_mae'] / max(r['val_edge_interp_mae'], 1e-12):.4f}, "
              f"far {r['val_far_mae'] / max(r['val_far_interp_mae'], 1e-12):.4f} x interp's) RMSE {r['val_rmse']:.4f} AbsRel {r['val_absrel']:.4f} (best {state['best_val_mae']:.4f} "
              f"@ {state['best_step']})", flush=True)

    budget = args.minutes * 60.0
    if state["step"] == 0:
        do_val()
    last_val = last_ck = time.time()
    recent_dts: list[float] = []
    model.train()
    while state["elapsed"] < budget and (not args.max_steps or state["step"] < args.max_steps):
        ts = time.time()
        step = state["step"]
        frac = min(1.0, state["elapsed"] / budget)
        lr = args.lr_min + 0.5 * (args.lr - args.lr_min) * (1 + math.cos(math.pi * frac))
        if step < args.warmup:
            lr *= (step + 1) / args.warmup
        for g in opt.param_groups:
            g["lr"] = lr * g.get("lr_mult", 1.0)
        # batch
        which = rng.choice(len(sets), size=args.batch, p=probs)
        inps, deps = [], []
        for k in range(len(sets)):
            nk = int((which == k).sum())
            if nk:
                i, d = sets[k].batch(np.sort(rng.integers(0, len(sets[k]), nk)))
                inps.append(i)
                deps.append(d)
        inp, depth = torch.cat(inps), torch.cat(deps)
        inp, depth, mask = (t.to(DEVICE) for t in augment(inp, depth, a, rng, args))
        crop_at = None
        if crop:
            # One window per batch, at a multiple of 16 so that the code grid's cells and the U-Net's
            # strides line up with the whole frame's.
            ch, cw = crop
            crop_at = (16 * int(rng.integers(0, (inp.shape[-2] - ch) // 16 + 1)), 16 * int(rng.integers(0, (inp.shape[-1] - cw) // 16 + 1)))
            window = (..., slice(crop_at[0], crop_at[0] + ch), slice(crop_at[1], crop_at[1] + cw))
            inp, depth, mask = inp[window].contiguous(), depth[window].contiguous(), mask[window].contiguous()
        prox_gt = prox_of_depth(depth, mask, a)
        gts, masks = gt_pyramid(prox_gt, mask, LEVELS)
        env = model.features(inp, crop=crop_at)
        logb = [env[k] for k in model.logb_names]
        nz = fit_term = l1 = torch.zeros(())
        zero0 = None  # the level-0 prediction at code 0, for the L1 term (v3 has none)
        if fitted_objective or args.code0_only:
            zero = inp.new_zeros(inp.shape[0], model.code_size)
            prox = model.decode(env, zero)
            total, parts = vae_loss(prox, logb, prox_gt, mask, zero, zero)
            nz = parts["nll0"]
            if fitted_objective:
                # Fitted-code objective: NLL at code 0 (single view) + the error at the code fitted
                # to the ground truth, in the same units (|p - p_gt| / b summed per image; b not
                # trained by it), so the basis learns to span what the code-0 prediction misses.
                fitted, _ = fitted_prox(model, env, prox, prox_gt, mask, args.fit_prior, args.fit_huber)
                fit_term = fitted_code_error(fitted, logb, gts, masks)
                total = args.zero_code_weight * total + args.fit_weight * fit_term
            if not v3:
                zero0 = prox[0]
        else:
            # VAE pass: features once, decode at the sampled code and (optionally) at code 0
            mu, logvar = model.vae(prox_gt, mask, env[model.vae_feature])
            code = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
            prox = model.decode(env, code)
            total, parts = vae_loss(prox, logb, prox_gt, mask, mu, logvar, kl_weight=args.kl_weight)
            if args.free_bits > 0:
                kl_dim = (-0.5 * (1.0 + logvar - mu.pow(2) - logvar.exp())).mean(dim=0)
                total = total - args.kl_weight * parts["kl"] + args.kl_weight * kl_dim.clamp_min(args.free_bits).sum()
            if args.zero_code_weight > 0 or args.l1_weight > 0:
                prox_z = model.decode(env, torch.zeros_like(mu))
                _, pz = vae_loss(prox_z[:1], logb[:1], prox_gt, mask, mu.detach(), logvar.detach())
                nz = pz["nll0"]
                total = total + args.zero_code_weight * nz
                zero0 = prox_z[0]
        if args.l1_weight > 0 and zero0 is not None:
            weights = depth_edge_weights(depth, mask, args.edge_weight)
            if args.far_weight > 0:
                weights = weights + args.far_weight * (depth > FAR_DEPTH).to(weights.dtype)
            l1 = l1_depth_term(zero0, depth, mask, weights, a)
            total = total + args.l1_weight * l1
        pair_term = torch.zeros(())
        if pairs is not None:
            # The photometric objective: view i's error at the code its photometric factor against
            # view j chooses, in the fitted-code term's units.
            pb = pairs.batch(rng.integers(0, len(pairs), args.pair_batch))
            _, _, pmask = augment(pb["input"], pb["depth"], a, rng, args, pair=pb)  # in place
            pb = {k: v.to(DEVICE) for k, v in pb.items()}
            pmask = pmask.to(DEVICE)
            penv = model.features(pb["input"])
            pprox = model.decode(penv, pb["input"].new_zeros(args.pair_batch, model.code_size))
            pfit, _ = pair_fitted_prox(model, penv, pprox, pb, a, args)
            pgts, pmasks = gt_pyramid(prox_of_depth(pb["depth"], pmask, a), pmask, LEVELS)
            pair_term = fitted_code_error(pfit, [penv[k] for k in model.logb_names], pgts, pmasks)
            total = total + args.pair_weight * pair_term
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm=1e5)
        opt.step()
        if v4:
            v4_fix_code_path(model)
        if ema is not None:
            with torch.no_grad():
                for e, m in zip(ema.state_dict().values(), model.state_dict().values()):
                    if e.dtype.is_floating_point:
                        e.mul_(args.ema).add_(m, alpha=1.0 - args.ema)
                    else:
                        e.copy_(m)
        dt = time.time() - ts
        state["elapsed"] += counted_step_time(dt, recent_dts)
        state["step"] += 1
        state["samples"] += args.batch
        npx = sum(float(m.sum()) for m in masks) / args.batch
        npx0 = float(masks[0].sum()) / args.batch
        # Logging only: detached, so that float() does not warn about tensors that require grad.
        parts = {k: v.detach() if torch.is_tensor(v) else v for k, v in parts.items()}
        nz, fit_term, l1, pair_term = nz.detach(), fit_term.detach(), l1.detach(), pair_term.detach()
        trw.writerow([state["step"], f"{state['elapsed']:.2f}", f"{lr:.3e}", f"{float(total.detach()):.2f}",
                      f"{float(parts['nll']):.2f}", f"{float(parts['nll0']):.2f}", f"{float(parts['nll1']):.2f}",
                      f"{float(parts['nll2']):.2f}", f"{float(parts['kl']):.3f}", f"{float(nz):.2f}",
                      f"{float(parts['nll']) / max(npx, 1):.4f}", f"{float(nz) / max(npx0, 1):.4f}",
                      f"{args.batch / dt:.2f}", f"{float(fit_term):.2f}", f"{float(l1):.2f}", f"{float(pair_term):.2f}"])
        if state["step"] % 10 == 0:
            trf.flush()
            print(f"step {state['step']} {state['elapsed']:.0f}s lr {lr:.2e} nll/px "
                  f"{float(parts['nll']) / max(npx, 1):.3f} zero-code nll0/px {float(nz) / max(npx0, 1):.3f} "
                  f"kl {float(parts['kl']):.2f} fit {float(fit_term):.1f} l1 {float(l1):.1f} pair {float(pair_term):.1f} "
                  f"{args.batch / dt:.2f} samples/s", flush=True)
        now = time.time()
        if now - last_val >= args.val_every:
            do_val()
            last_val = time.time()
        if now - last_ck >= args.ckpt_every:
            save_ckpt(last_path, model, opt, state, args, ema)
            if args.plot:
                plot(args.out, args.plot)
            last_ck = time.time()
    trf.flush()
    do_val()
    save_ckpt(last_path, model, opt, state, args, ema)
    plot(args.out, os.path.join(args.out, "loss.png"))
    if args.plot:
        plot(args.out, args.plot)
    print(json.dumps({"steps": state["step"], "elapsed_s": state["elapsed"], "samples": state["samples"],
                      "samples_per_s": state["samples"] / max(state["elapsed"], 1e-9),
                      "best_val_mae": state["best_val_mae"], "best_step": state["best_step"],
                      "val_sparse_mae": base["sparse_mae"]}), flush=True)


if __name__ == "__main__":
    main()
