#!/usr/bin/env python3
"""The runtime's photometric factor in PyTorch, and the code fit that uses it in training.

[code-authority] item 2: train the code basis for what the window optimiser sees. Between two views
of a rendered scene with exact poses, the code of view i is fitted by a few Gauss-Newton steps on
the runtime's own photometric factor (wgsl/optim/photometric.wgsl with wgsl/optim/warp.wgsl), and
training takes the depth loss at that code. The formulas are the kernel's, term for term:

    p = p0(x) + B(x) c,  d = a/p - a,  Y = R_ji d K^-1 (x, 1) + t_ji,  x' = pi(Y),
    e = I_i(x) - I_j(x')  (bilinear),  s = de/dp = (grad I_j(x') . dx'/dd) a / p^2,
    w = weight x Huber min(1, delta / |e|),  row = s B(x),
    with the uncertainty term (GaussNewtonOptions::photometric_uncertainty = sigma, misregistration m
    pixels at this level): w *= sigma^2 / (sigma^2 + 2 (s b)^2 + m^2 |grad I_j(x')|^2), b = exp(log b)
    of keyframe i's proximity, and with the pair's affine brightness (alpha, beta)
    (GaussNewtonOptions::photometric_brightness; wgsl/optim/brightness.wgsl fits it, fit_brightness
    here): I_j is replaced by alpha I_j + beta and its gradient by alpha grad I_j,

on the grid of spacing `step` starting at step / 2. A sample whose proximity is outside (0, 1],
whose warp lands behind the camera or outside the bilinear interior of I_j has w = 0. The image
level (I, dI/du, dI/dv) is sobel.wgsl's: clamped borders, gradients / 8.

`tests/fixtures/photometric_twin.safetensors` (`factors.py --fixture`) holds this module's residuals,
rows and weights on random inputs, and a brightness fit; tests/optim_photometric.rs holds the WGSL kernel and its Rust
reference to them.
"""
from __future__ import annotations

import glob
import os
from typing import Dict, Iterator, List, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F


def image_level(gray: torch.Tensor) -> torch.Tensor:
    """[N, H, W] -> [N, 3, H, W] = (I, dI/du, dI/dv), sobel.wgsl's 3x3 Sobel / 8 with clamped borders."""
    g = F.pad(gray[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]
    gx = (g[:, :-2, 2:] + 2 * g[:, 1:-1, 2:] + g[:, 2:, 2:]) - (g[:, :-2, :-2] + 2 * g[:, 1:-1, :-2] + g[:, 2:, :-2])
    gy = (g[:, 2:, :-2] + 2 * g[:, 2:, 1:-1] + g[:, 2:, 2:]) - (g[:, :-2, :-2] + 2 * g[:, :-2, 1:-1] + g[:, :-2, 2:])
    return torch.stack([gray, gx / 8.0, gy / 8.0], dim=1)


def bilinear(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """img [N, C, H, W] sampled at uv [N, S, 2] (pixels) as photometric.wgsl's `bilinear`: [N, C, S].
    uv is clamped into the interior first, so that samples outside read something finite (their
    weight is 0)."""
    n, c, h, w = img.shape
    x = uv[..., 0].clamp(0.0, w - 1.001)
    y = uv[..., 1].clamp(0.0, h - 1.001)
    x0, y0 = x.floor(), y.floor()
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    i = (y0 * w + x0).long()[:, None].expand(n, c, -1)
    flat = img.reshape(n, c, h * w)
    at = lambda k: flat.gather(2, i + k)
    top = at(0) + (at(1) - at(0)) * fx
    bot = at(w) + (at(w + 1) - at(w)) * fx
    return top + (bot - top) * fy


def sample_grid(h: int, w: int, step: int, device=None) -> Tuple[torch.Tensor, torch.Tensor]:
    """sample_grid.wgsl's pixels: (u, v) = (step / 2 + k step) in raster order, as flat [S] tensors."""
    us = torch.arange(step // 2, w, step, device=device, dtype=torch.float32)
    vs = torch.arange(step // 2, h, step, device=device, dtype=torch.float32)
    v, u = torch.meshgrid(vs, us, indexing="ij")
    return u.reshape(-1), v.reshape(-1)


def warp(u: torch.Tensor, v: torch.Tensor, p: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor,
         intrinsics: torch.Tensor, a: float) -> Dict[str, torch.Tensor]:
    """warp.wgsl's `warp` for pixels (u, v) [S] at proximities p [N, S]; rot [N, 3, 3] = R_ji,
    trans [N, 3] = t_ji, intrinsics [N, 4] = (fx, fy, cx, cy). Returns uv [N, S, 2], duv_dd
    [N, S, 2] and ok [N, S]."""
    fx, fy, cx, cy = (intrinsics[:, k:k + 1] for k in range(4))
    ray = torch.stack([(u[None] - cx) / fx, (v[None] - cy) / fy, torch.ones_like(p)], dim=-1)  # [N, S, 3]
    r_ray = ray @ rot.transpose(1, 2)
    d = a / p - a
    y = d[..., None] * r_ray + trans[:, None]
    ok = (p > 0) & (p <= 1) & (y[..., 2] > 1e-6)
    iz = 1.0 / torch.where(ok, y[..., 2], torch.ones_like(p))
    uv = torch.stack([fx * y[..., 0] * iz + cx, fy * y[..., 1] * iz + cy], dim=-1)
    duv_dd = torch.stack([fx * iz * (r_ray[..., 0] - y[..., 0] * iz * r_ray[..., 2]),
                          fy * iz * (r_ray[..., 1] - y[..., 1] * iz * r_ray[..., 2])], dim=-1)
    return {"uv": uv, "duv_dd": duv_dd, "ok": ok}


def warped_samples(level_i: torch.Tensor, level_j: torch.Tensor, prox: torch.Tensor, u: torch.Tensor,
                   v: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor, intrinsics: torch.Tensor, a: float):
    """What the photometric factor and the brightness fit share at the grid pixels (u, v): the warp
    into j, its validity (in front of j, inside its bilinear interior), I_i there [N, S] and j's image
    level at the warp [N, 3, S]."""
    h, w_img = level_i.shape[2:]
    wp = warp(u, v, prox, rot, trans, intrinsics, a)
    uv = wp["uv"]
    valid = wp["ok"] & (uv[..., 0] >= 0) & (uv[..., 1] >= 0) & (uv[..., 0] < w_img - 1) & (uv[..., 1] < h - 1)
    pix = (v * w_img + u).long()
    i_i = level_i[:, 0].reshape(level_i.shape[0], -1)[:, pix]
    return wp, valid, i_i, bilinear(level_j, uv)


def photometric(level_i: torch.Tensor, level_j: torch.Tensor, prox: torch.Tensor, u: torch.Tensor,
                v: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor, intrinsics: torch.Tensor, a: float,
                huber: float, weight: float, log_b: torch.Tensor | None = None,
                sigma: float | None = None, pixels: float = 0.0,
                brightness: torch.Tensor | None = None) -> Dict[str, torch.Tensor]:
    """The photometric factor at the grid pixels (u, v) [S]: level_i, level_j [N, 3, H, W] image levels,
    prox [N, S] keyframe i's proximity at those pixels. Returns e, s = de/dp and w [N, S] (0 where not
    valid; w not differentiable, as the Gauss-Newton's Huber weights) and valid [N, S]. With sigma,
    the uncertainty term on log_b [N, S] (keyframe i's log Laplace scale at those pixels); with
    brightness [N, 2], (alpha, beta) per pair maps j's intensity."""
    wp, valid, i_i, s_j = warped_samples(level_i, level_j, prox, u, v, rot, trans, intrinsics, a)
    if brightness is not None:
        alpha, beta = brightness[:, 0, None, None], brightness[:, 1, None]
        s_j = s_j * alpha + torch.stack([beta, torch.zeros_like(beta), torch.zeros_like(beta)], dim=1)
    zero = torch.zeros_like(prox)
    e = torch.where(valid, i_i - s_j[:, 0], zero)
    grad_dot = s_j[:, 1] * wp["duv_dd"][..., 0] + s_j[:, 2] * wp["duv_dd"][..., 1]
    safe_p = torch.where(valid, prox, torch.ones_like(prox))
    s = torch.where(valid, grad_dot * a / (safe_p * safe_p), zero)
    n = e.detach().abs()
    w = torch.where(valid, torch.where(n <= huber, torch.ones_like(n), huber / n.clamp_min(1e-30)) * weight, zero)
    if sigma is not None:
        sb = s.detach() * torch.exp(log_b.detach())
        grad2 = (s_j[:, 1] ** 2 + s_j[:, 2] ** 2).detach()
        w = w * sigma * sigma / (sigma * sigma + 2 * sb * sb + pixels * pixels * grad2)
    return {"e": e, "s": s, "w": w, "valid": valid}


BRIGHTNESS_PASSES, BRIGHTNESS_PRIOR, BRIGHTNESS_MIN_WEIGHT, BRIGHTNESS_ALPHA_RANGE = 4, 1e-4, 64.0, (0.5, 2.0)
BRIGHTNESS_MAX_SAMPLES = 16384


def brightness_fit_step(step: int, h: int, w: int) -> int:
    """src/optim/brightness.rs: the fit's grid spacing, the factor's or the next coarser one with at
    most BRIGHTNESS_MAX_SAMPLES samples (pass that grid's pixels to fit_brightness)."""
    s = max(step, 1)
    while s < min(h, w) and len(sample_grid(h, w, s)[0]) > BRIGHTNESS_MAX_SAMPLES:
        s += 1
    return s


def fit_brightness(level_i: torch.Tensor, level_j: torch.Tensor, prox: torch.Tensor, u: torch.Tensor,
                   v: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor, intrinsics: torch.Tensor, a: float,
                   delta: float) -> torch.Tensor:
    """wgsl/optim/brightness.wgsl: the pair's affine brightness (alpha, beta) [N, 2] with
    I_i ~ alpha I_j(x') + beta on the valid samples (arguments as photometric's, on the grid of
    brightness_fit_step): a least-squares fit, then fits re-weighted by Cauchy weights
    1 / (1 + (r / delta)^2), each minimising sum w r^2 + PRIOR N (alpha - 1)^2; alpha clamped;
    alpha 1, beta 0 below the minimum weight."""
    _, valid, y, s_j = warped_samples(level_i, level_j, prox, u, v, rot, trans, intrinsics, a)
    x = s_j[:, 0]
    ones = torch.ones_like(prox)
    alpha, beta = ones[:, 0], torch.zeros_like(ones[:, 0])
    for p in range(BRIGHTNESS_PASSES):
        wt = ones if p == 0 else 1 / (1 + ((y - alpha[:, None] * x - beta[:, None]) / delta) ** 2)
        wt = torch.where(valid, wt, torch.zeros_like(wt))
        n = wt.sum(1)
        safe_n = n.clamp_min(1e-30)
        mx, my = (wt * x).sum(1) / safe_n, (wt * y).sum(1) / safe_n
        var_x = ((wt * x * x).sum(1) / safe_n - mx * mx).clamp_min(0)
        cov = (wt * x * y).sum(1) / safe_n - mx * my
        fit_alpha = ((cov + BRIGHTNESS_PRIOR) / (var_x + BRIGHTNESS_PRIOR)).clamp(*BRIGHTNESS_ALPHA_RANGE)
        enough = n >= BRIGHTNESS_MIN_WEIGHT
        alpha = torch.where(enough, fit_alpha, torch.ones_like(fit_alpha))
        beta = torch.where(enough, my - fit_alpha * mx, torch.zeros_like(my))
    return torch.stack([alpha, beta], dim=1)


def photometric_gauss_newton(prox0: torch.Tensor, basis: torch.Tensor, gray_i: torch.Tensor, gray_j: torch.Tensor,
                             rot: torch.Tensor, trans: torch.Tensor, intrinsics: torch.Tensor, a: float,
                             prior: float = 1.0, mu: float = 1e-3, step: int = 2, iterations: int = 3,
                             huber: float = 0.1, weight: float = 1.0, log_b: torch.Tensor | None = None,
                             sigma: float | None = None, pixels: float = 0.0,
                             brightness: bool = False) -> Iterator[torch.Tensor]:
    """Keyframe i's code after each of `iterations` Gauss-Newton steps from 0 on the photometric
    factor against j and the zero-code prior prior |c|^2 / 2, damped by mu I, as the window optimiser
    does (GaussNewtonOptions' defaults; no step control). prox0 [N, H, W], basis [N, K, H, W], gray
    [N, H, W]. As DSO's rule fixes them, the samples are those valid at code 0. Differentiable in
    prox0 and the basis (the Huber weights are not). With sigma, the uncertainty term on log_b
    [N, H, W]; with brightness, each pair's affine brightness fitted at code 0 (fit_brightness, as
    the window fits it at a level's start) and held."""
    n, k, h, w_img = basis.shape
    u, v = sample_grid(h, w_img, step, prox0.device)
    pix = (v * w_img + u).long()
    p0 = prox0.reshape(n, -1)[:, pix]
    b = basis.reshape(n, k, -1)[:, :, pix]  # [N, K, S]
    level_i, level_j = image_level(gray_i), image_level(gray_j)
    lb = None if sigma is None else log_b.reshape(n, -1)[:, pix]
    c = prox0.new_zeros(n, k)
    bright = None
    if brightness:
        fu, fv = sample_grid(h, w_img, brightness_fit_step(step, h, w_img), prox0.device)
        fp = prox0.reshape(n, -1)[:, (fv * w_img + fu).long()].detach()
        bright = fit_brightness(level_i, level_j, fp, fu, fv, rot, trans, intrinsics, a, huber).detach()
    keep = None
    eye = torch.eye(k, dtype=prox0.dtype, device=prox0.device)
    for _ in range(iterations):
        p = p0 + (b * c[:, :, None]).sum(1)
        f = photometric(level_i, level_j, p, u, v, rot, trans, intrinsics, a, huber, weight, lb, sigma, pixels, bright)
        keep = f["valid"] if keep is None else keep
        wk = f["w"] * (keep & f["valid"])
        rows = b * f["s"][:, None]  # [N, K, S]
        hess = (rows * wk[:, None]) @ rows.transpose(1, 2) + (prior + mu) * eye
        grad = (rows * (wk * f["e"])[:, None]).sum(2) + prior * c
        c = c - torch.linalg.solve(hess, grad[..., None])[..., 0]
        yield c


def fit_code_photometric(prox0: torch.Tensor, basis: torch.Tensor, *args, **kwargs) -> torch.Tensor:
    """The code after the last step of photometric_gauss_newton (same arguments; code 0 for no step)."""
    c = prox0.new_zeros(prox0.shape[0], basis.shape[1])
    for c in photometric_gauss_newton(prox0, basis, *args, **kwargs):
        pass
    return c

class ViewPairs:
    """Pairs of views of one scene for the photometric code fit: every shard folder under `folder`
    (one per `codemapping synth` scene, made with `--crop-probability 0`, so that both views have the
    scene's intrinsics, as the runtime's pair has) with the poses of its provenance source
    (7-Scenes layout, camera-to-world). Pairs are the samples whose frames are `gaps` apart, both
    ways round: `eval --multiview --stride 2` puts a window's neighbours 2-6 frames apart."""

    def __init__(self, folder: str, avg_depth: float, reproj_avg_px: float, gaps: Sequence[int] = (2, 4, 6)):
        from provenance import read_provenance, shard_folders
        from shards import ShardSet

        inputs, depths, intr, poses = [], [], [], []
        self.pairs: List[Tuple[int, int]] = []
        base = 0
        for f in shard_folders(folder):
            s = ShardSet(f, avg_depth=avg_depth, reproj_avg_px=reproj_avg_px, width=256, height=192)
            if float(s.metadata.get("crop_probability", 1.0)) != 0.0:
                raise SystemExit(f"{f}: pair shards need --crop-probability 0 (a pair shares its intrinsics)")
            prov = read_provenance(f)
            if not prov:
                raise SystemExit(f"{f}: no provenance source, so no poses for the pairs")
            files = sorted(glob.glob(os.path.join(prov["source"], "frame-*.pose.txt")))
            arrays = [s.read(i) for i in range(len(s.files))]
            frames = np.concatenate([a["frame_index"] for a in arrays]).astype(np.int64)
            inputs += [a["input"] for a in arrays]
            depths += [a["depth"] for a in arrays]
            intr += [a["intrinsics"].astype(np.float32) for a in arrays]
            for fi in frames:
                poses.append(np.loadtxt(files[fi]).reshape(4, 4))
            for x in range(len(frames)):
                for y in range(len(frames)):
                    if abs(int(frames[x]) - int(frames[y])) in gaps:
                        self.pairs.append((base + x, base + y))
            base += len(frames)
        if not self.pairs:
            raise SystemExit(f"{folder}: no pairs of frames {list(gaps)} apart")
        self.input = np.concatenate(inputs)
        d = np.concatenate(depths).astype(np.float32)
        self.depth = np.where(np.isfinite(d) & (d > 0) & (d < 60.0), d, 0).astype(np.float32)
        self.intrinsics = np.concatenate(intr)
        self.poses = np.stack(poses)
        self.folder = folder

    def __len__(self):
        return len(self.pairs)

    def batch(self, idx) -> Dict[str, torch.Tensor]:
        """Pairs `idx`: view i's input [N, 5, H, W] and depth [N, 1, H, W], view j's gray [N, H, W],
        T_ji as rot [N, 3, 3] and trans [N, 3], and the intrinsics [N, 4]."""
        i = np.array([self.pairs[k][0] for k in idx])
        j = np.array([self.pairs[k][1] for k in idx])
        t_ji = np.linalg.inv(self.poses[j]) @ self.poses[i]
        return {
            "input": torch.from_numpy(self.input[i].astype(np.float32)),
            "depth": torch.from_numpy(self.depth[i]),
            "gray_j": torch.from_numpy(self.input[j][:, 0].astype(np.float32)),
            "rot": torch.from_numpy(t_ji[:, :3, :3].astype(np.float32)),
            "trans": torch.from_numpy(t_ji[:, :3, 3].astype(np.float32)),
            "intrinsics": torch.from_numpy(self.intrinsics[i]),
        }


def write_fixture(path: str, seed: int = 11) -> None:
    """tests/fixtures/photometric_twin.safetensors: this module's image levels, residuals, rows and
    weights (float64, stored f32) on random smooth images, proximities, basis, code and pose."""
    import math

    from safetensors.torch import save_file

    g = torch.Generator().manual_seed(seed)
    rnd = lambda *shape: torch.rand(*shape, generator=g, dtype=torch.float64)
    h, w, nc, step = 24, 37, 8, 2
    y, x = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")

    def smooth():
        a, b, c, d = (0.02 + 0.18 * rnd(2)).tolist() + (6 * rnd(2)).tolist()
        return 0.5 + 0.25 * torch.sin(a * x + c) * torch.cos(b * y + d) + 0.1 * torch.sin(0.37 * x + 0.11 * y) + 0.02 * rnd(h, w)

    gray_i, gray_j = smooth(), smooth()
    p0 = 0.3 + 0.4 * rnd(h, w)
    jac = 0.02 * rnd(nc, h, w) - 0.01
    code = 2 * rnd(nc) - 1
    axis = 2 * rnd(3) - 1
    axis = axis / axis.norm()
    angle = 0.01 + 0.04 * float(rnd(1))
    kx = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=torch.float64)
    rot = torch.eye(3, dtype=torch.float64) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx
    trans = 0.1 * rnd(3) - 0.05
    intrinsics = torch.tensor([0.8 * w, 0.8 * w, w / 2 - 0.3, h / 2 + 0.2], dtype=torch.float64)
    a, huber, weight = 2.0, 0.05, 1.5
    li, lj = image_level(gray_i[None]), image_level(gray_j[None])
    u, v = sample_grid(h, w, step)
    u, v = u.double(), v.double()
    pix = (v * w + u).long()
    p = (p0.reshape(-1) + (jac.reshape(nc, -1) * code[:, None]).sum(0))[pix]
    f = photometric(li, lj, p[None], u, v, rot[None], trans[None], intrinsics[None], a, huber, weight)
    rows = (f["s"][0][:, None] * jac.reshape(nc, -1)[:, pix].T)
    # The uncertainty term's weights at sigma 0.002 and a misregistration of 0.3 pixels on a random
    # log b (drawn after the rest, so the other tensors are those of the fixture without it).
    log_b, sigma, pixels = -6 + 4 * rnd(h, w), 0.002, 0.3
    f_unc = photometric(li, lj, p[None], u, v, rot[None], trans[None], intrinsics[None], a, huber, weight,
                        log_b.reshape(-1)[pix][None], sigma, pixels)
    # The factor with an affine brightness, and the brightness fit of j against itself through an
    # exposure change (gain 0.8, offset 0.05, 5% of the pixels replaced: occlusions) over a small
    # motion, both drawn after the rest.
    brightness = torch.tensor([[1.2, -0.05]], dtype=torch.float64)
    f_bright = photometric(li, lj, p[None], u, v, rot[None], trans[None], intrinsics[None], a, huber, weight,
                           brightness=brightness)
    rows_bright = (f_bright["s"][0][:, None] * jac.reshape(nc, -1)[:, pix].T)
    spots = rnd(h, w) < 0.05
    gray_exposed = torch.where(spots, rnd(h, w), 0.8 * gray_j + 0.05)
    rt_fit = torch.cat([torch.eye(3, dtype=torch.float64), torch.tensor([[0.003], [0.002], [0.0]], dtype=torch.float64)], dim=1)
    fit = fit_brightness(lj, image_level(gray_exposed[None]), p[None], u, v, rt_fit[None, :, :3], rt_fit[None, :, 3],
                         intrinsics[None], a, huber)
    t = lambda z: z.float().contiguous()
    save_file({
        "brightness": t(brightness[0]), "res_bright": t(f_bright["e"][0]), "wts_bright": t(f_bright["w"][0]),
        "rows_bright": t(rows_bright), "gray_exposed": t(gray_exposed), "rt_fit": t(rt_fit), "fit": t(fit[0]),
        "gray_i": t(gray_i), "gray_j": t(gray_j), "p0": t(p0), "jac": t(jac), "code": t(code),
        "rt": t(torch.cat([rot, trans[:, None]], dim=1)), "intrinsics": t(intrinsics),
        "params": t(torch.tensor([a, huber, weight, step], dtype=torch.float64)),
        "level_i": t(li[0]), "level_j": t(lj[0]), "res": t(f["e"][0]), "wts": t(f["w"][0]), "rows": t(rows),
        "log_b": t(log_b), "noise": t(torch.tensor([sigma, pixels], dtype=torch.float64)), "wts_uncertain": t(f_unc["w"][0]),
    }, path, metadata={"generator": "weights_tools/factors.py --fixture", "seed": str(seed)})
    print(f"wrote {path}: {int(f['valid'].sum())} of {pix.numel()} samples valid")


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fixture", required=True, help="write the parity fixture here")
    write_fixture(ap.parse_args().fixture)
