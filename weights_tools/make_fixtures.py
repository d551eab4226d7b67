#!/usr/bin/env python3
"""Writes the parity fixtures of ARCHITECTURE.md into tests/fixtures/:

  net_small.safetensors  v1 arch at 64x48, random weights (torch.manual_seed(0), biases N(0, 0.1^2),
                         fan-in init, code path rescaled by model.calibrate_code_path on fixture.input),
                         plus fixture.input/code/prox_code{l}/prox0_{l}/jac{l}/logb{l}
  net_full.safetensors   the same at 256x192 without fixture.jac*
  net_small_v3.safetensors  the same as net_small for architecture v3 (per-pixel code basis)
  net_small_v4.safetensors  the same for architecture v4 (one per-pixel basis, pooled to the coarser levels)
  net_small_v4h.safetensors v4 whose basis has a hidden layer (8 channels; model.add_basis_hidden's graph)
  ops.safetensors        per-op cases op.<case>.{x,x2,w,b,y}; case descriptions in metadata key "ops"

All references are computed in float64 from the float32 values that are stored, then stored as float32.
Fixed seeds; a rerun reproduces the same bytes. Ends with self-checks (p(c) = p0 + J c, ...) that raise.

    python weights_tools/make_fixtures.py [--out tests/fixtures] [--report]
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import sys

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from export import export, save_safetensors  # noqa: E402
from model import CodeVAE, calibrate_code_path, init_weights, v4_fix_code_path  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_OUT = os.path.join(os.path.dirname(HERE), "tests", "fixtures")
AVG_DEPTH = 2.0
REPROJ_AVG_PX = 1.0


def fixture_input(height: int, width: int, density: float = 0.05) -> torch.Tensor:
    """[1,5,H,W] float32 from the global generator: gray U(0,1); ~5% sparse points with proximity of a
    depth U(0.5, 5) m, reprojection error ~ exponnorm(K=4.31, loc=0.44, scale=0.2) px (10 px for ~10%,
    the 'matched nowhere' value), normalised a_r/(r + a_r); validity mask 0/1; a smooth stand-in for
    the interpolation channel (proximity of a depth field bilinear from a coarse U(0.5, 5) m grid)."""
    gray = torch.rand(1, 1, height, width)
    mask = (torch.rand(1, 1, height, width) < density).float()
    depth = 0.5 + 4.5 * torch.rand(1, 1, height, width)
    prox = AVG_DEPTH / (depth + AVG_DEPTH)
    r = (0.44 + 0.2 * torch.randn(1, 1, height, width)
         - 4.31 * 0.2 * torch.log(torch.rand(1, 1, height, width).clamp_min(1e-12))).clamp_min(0.0)
    r = torch.where(torch.rand(1, 1, height, width) < 0.1, torch.full_like(r, 10.0), r)
    err = REPROJ_AVG_PX / (r + REPROJ_AVG_PX)
    coarse = 0.5 + 4.5 * torch.rand(1, 1, max(height // 8, 2), max(width // 8, 2))
    smooth = F.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=False)
    fill = AVG_DEPTH / (smooth + AVG_DEPTH)
    return torch.cat([gray, prox * mask, err * mask, mask, fill], dim=1).contiguous()


def make_net(height: int, width: int, with_jac: bool, report: bool, version: int = 2, basis_hidden: int = 0):
    torch.manual_seed(0)
    model = CodeVAE(height, width, with_vae=False, version=version, basis_hidden=basis_hidden)
    init_weights(model, bias_std=0.1)
    inp = fixture_input(height, width)
    code = torch.randn(1, model.code_size)
    scales = calibrate_code_path(model, inp)
    if version == 4:
        v4_fix_code_path(model)  # the pooling and unit weights are fixed, not calibrated

    m64 = copy.deepcopy(model).double()
    x64, c64 = inp.double(), code.double()
    with torch.no_grad():
        env = m64.features(x64)
        prox_c = m64.decode(env, c64)
        prox_0 = m64.decode(env, torch.zeros_like(c64))
        logb = [env[k] for k in m64.logb_names]
        jac_t = m64.jacobian_tangents(env)
    jac = m64.decode_jacobian(x64, env) if with_jac else None

    # ---- self-checks (float64) ----
    for l in range(len(prox_c)):
        jl = jac_t[l]
        if jac is not None:
            d = (jac[l] - jl).abs().max().item()
            if d > 1e-10:
                raise AssertionError(f"{width}x{height} level {l}: jacfwd vs tangent pass differ by {d}")
            jl = jac[l]
        lin = prox_0[l][0, 0] + torch.einsum("k,khw->hw", c64[0], jl)
        d = (prox_c[l][0, 0] - lin).abs().max().item()
        if d > 1e-10:
            raise AssertionError(f"{width}x{height} level {l}: p(c) != p0 + J c (max diff {d})")
    with torch.no_grad():
        p32, lb32 = model(inp, code)
    d32 = max((a.double() - b).abs().max().item() for a, b in zip(p32 + lb32, prox_c + logb))

    if report:
        print(f"--- {width}x{height}: code-path scales " + ", ".join(f"{k} {v:.3f}" for k, v in scales.items()))
        print(f"--- activations at {width}x{height} (float64, fixture input and code): node  mean  std  max|.|")
        with torch.no_grad():
            full = dict(env)
            full[m64.code_name] = c64
            for n in m64.decoder_nodes:
                full[n["name"]] = m64._node(n, full)
        for n in m64.nodes:
            t = full[n["name"]]
            print(f"  {n['name']:10s} {t.mean().item():8.4f} {t.std().item():8.4f} {t.abs().max().item():8.4f}")
        for l in range(len(jac_t)):
            print(f"  J{l}: rms {jac_t[l].pow(2).mean().sqrt().item():.4f}  max {jac_t[l].abs().max().item():.4f}")

    extra = {"fixture.input": inp, "fixture.code": code}
    for l in range(len(prox_c)):
        extra[f"fixture.prox_code{l}"] = prox_c[l].float()
        extra[f"fixture.prox0_{l}"] = prox_0[l].float()
        extra[f"fixture.logb{l}"] = logb[l].float()
        if jac is not None:
            extra[f"fixture.jac{l}"] = jac[l].float()
    return model, extra, d32


# ------------------------------------------------------------------------------------------------------
# per-op cases
# ------------------------------------------------------------------------------------------------------
def _conv_case(g, n, cin, cout, h, w, k, s, act):
    x = torch.randn(n, cin, h, w, generator=g)
    wt = torch.randn(cout, cin, k, k, generator=g) / (cin * k * k) ** 0.5
    b = 0.5 * torch.randn(cout, generator=g)
    y = F.conv2d(x.double(), wt.double(), b.double(), stride=s, padding=k // 2)
    y = {"relu": F.relu, "sigmoid": torch.sigmoid, "none": lambda t: t}[act](y)
    return ({"x": x, "w": wt, "b": b, "y": y.float()},
            {"op": "conv2d", "kernel": k, "stride": s, "act": act, "out_channels": cout})


def _up_case(g, n, c, h, w, mode):
    x = torch.randn(n, c, h, w, generator=g)
    if mode == "bilinear":
        y = F.interpolate(x.double(), scale_factor=2, mode="bilinear", align_corners=False)
    else:
        y = F.interpolate(x.double(), scale_factor=2, mode="nearest")
    return {"x": x, "y": y.float()}, {"op": "upsample2x", "mode": mode}


def _linear_case(g, n, fin, fout):
    x = torch.randn(n, fin, generator=g)
    wt = torch.randn(fout, fin, generator=g) / fin ** 0.5
    b = 0.5 * torch.randn(fout, generator=g)
    y = F.linear(x.double(), wt.double(), b.double())
    return {"x": x, "w": wt, "b": b, "y": y.float()}, {"op": "linear", "out_features": fout}


def _concat_case(g, n, c1, c2, h, w):
    x = torch.randn(n, c1, h, w, generator=g)
    x2 = torch.randn(n, c2, h, w, generator=g)
    return {"x": x, "x2": x2, "y": torch.cat([x, x2], 1)}, {"op": "concat"}


def _mul_case(g, n, c, h, w):
    x = torch.randn(n, c, h, w, generator=g)
    x2 = torch.randn(n, c, h, w, generator=g)
    return {"x": x, "x2": x2, "y": (x.double() * x2.double()).float()}, {"op": "mul"}


def _code_basis_case(g, n, k, h, w):
    x = torch.randn(n, k, h, w, generator=g)
    x2 = torch.randn(n, k, generator=g)
    y = (x.double() * x2.double()[:, :, None, None]).sum(1, keepdim=True)
    return {"x": x, "x2": x2, "y": y.float()}, {"op": "code_basis"}


def _act_case(g, n, c, h, w, act):
    x = torch.randn(n, c, h, w, generator=g)
    y = {"relu": F.relu, "sigmoid": torch.sigmoid, "none": lambda t: t}[act](x.double())
    return {"x": x, "y": y.float()}, {"op": "act", "act": act}


# (name, builder, args): N, C..., H, W. Spatial sizes are H x W.
OP_CASES = [
    ("conv3x3_s1_relu_c5to3_13x7", _conv_case, (1, 5, 3, 13, 7, 3, 1, "relu")),
    ("conv3x3_s1_none_c5to3_9x11", _conv_case, (1, 5, 3, 9, 11, 3, 1, "none")),
    ("conv3x3_s1_sigmoid_c5to3_9x11_n3", _conv_case, (3, 5, 3, 9, 11, 3, 1, "sigmoid")),
    ("conv3x3_s1_relu_c16to24_8x10", _conv_case, (1, 16, 24, 8, 10, 3, 1, "relu")),
    ("conv3x3_s1_none_c40to8_6x8", _conv_case, (1, 40, 8, 6, 8, 3, 1, "none")),
    ("conv3x3_s2_relu_c5to3_13x7", _conv_case, (1, 5, 3, 13, 7, 3, 2, "relu")),
    ("conv3x3_s2_relu_c16to24_12x16", _conv_case, (1, 16, 24, 12, 16, 3, 2, "relu")),
    ("conv3x3_s2_none_c4to16_9x11_n3", _conv_case, (3, 4, 16, 9, 11, 3, 2, "none")),
    ("conv1x1_s1_none_c16to24_9x11", _conv_case, (1, 16, 24, 9, 11, 1, 1, "none")),
    ("conv1x1_s1_sigmoid_c5to3_13x7", _conv_case, (1, 5, 3, 13, 7, 1, 1, "sigmoid")),
    ("conv1x1_s1_relu_c8to8_6x8_n3", _conv_case, (3, 8, 8, 6, 8, 1, 1, "relu")),
    ("conv1x1_s1_none_c8to1_12x16", _conv_case, (1, 8, 1, 12, 16, 1, 1, "none")),
    ("conv1x1_s2_none_c5to3_13x7", _conv_case, (1, 5, 3, 13, 7, 1, 2, "none")),
    ("upsample_nearest_c3_4x6", _up_case, (1, 3, 4, 6, "nearest")),
    ("upsample_nearest_c5_7x5", _up_case, (1, 5, 7, 5, "nearest")),
    ("upsample_bilinear_c3_4x6", _up_case, (1, 3, 4, 6, "bilinear")),
    ("upsample_bilinear_c5_7x5", _up_case, (1, 5, 7, 5, "bilinear")),
    ("upsample_bilinear_c8_3x4_n3", _up_case, (3, 8, 3, 4, "bilinear")),
    ("upsample_bilinear_c2_1x5", _up_case, (1, 2, 1, 5, "bilinear")),
    ("linear_32to96", _linear_case, (1, 32, 96)),
    ("linear_32to96_n4", _linear_case, (4, 32, 96)),
    ("concat_c3_c5_7x5", _concat_case, (1, 3, 5, 7, 5)),
    ("concat_c8_c16_4x6_n3", _concat_case, (3, 8, 16, 4, 6)),
    ("mul_c8_7x5", _mul_case, (1, 8, 7, 5)),
    ("act_relu_c3_7x5", _act_case, (1, 3, 7, 5, "relu")),
    ("act_sigmoid_c3_7x5", _act_case, (1, 3, 7, 5, "sigmoid")),
    # v2 residual heads and bases
    ("conv3x3_s2_none_c5to1_12x16", _conv_case, (1, 5, 1, 12, 16, 3, 2, "none")),
    ("conv1x1_s1_none_c13to1_12x16", _conv_case, (1, 13, 1, 12, 16, 1, 1, "none")),
    # v3 per-pixel code basis and its heads
    ("code_basis_k32_7x5", _code_basis_case, (1, 32, 7, 5)),
    ("code_basis_k32_12x16_n2", _code_basis_case, (2, 32, 12, 16)),
    ("conv3x3_s1_none_c21to32_12x16", _conv_case, (1, 21, 32, 12, 16, 3, 1, "none")),
    ("conv1x1_s1_none_c14to1_12x16", _conv_case, (1, 14, 1, 12, 16, 1, 1, "none")),
]


def make_ops():
    tensors, desc = {}, {}
    for i, (name, fn, args) in enumerate(OP_CASES):
        g = torch.Generator().manual_seed(1000 + i)
        ts, d = fn(g, *args)
        desc[name] = d
        for k, v in ts.items():
            tensors[f"op.{name}.{k}"] = v.float().contiguous()
    return tensors, {"ops": json.dumps(desc)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--report", action="store_true", help="print activation statistics per node")
    a = ap.parse_args()
    torch.set_num_threads(1)  # fixed reduction order, so reruns give the same bytes
    os.makedirs(a.out, exist_ok=True)

    for fname, (h, w), with_jac, version, hidden in (("net_small.safetensors", (48, 64), True, 2, 0),
                                                      ("net_full.safetensors", (192, 256), False, 2, 0),
                                                      ("net_small_v3.safetensors", (48, 64), True, 3, 0),
                                                      ("net_small_v4.safetensors", (48, 64), True, 4, 0),
                                                      ("net_small_v4h.safetensors", (48, 64), True, 4, 8)):
        model, extra, d32 = make_net(h, w, with_jac, a.report, version, hidden)
        path = os.path.join(a.out, fname)
        export(model, path, avg_depth=AVG_DEPTH, height=h, width=w, extra_tensors=extra,
               dtype=torch.float32, reproj_avg_px=REPROJ_AVG_PX)
        print(f"{path}: {os.path.getsize(path)} bytes; f32 twin vs f64 reference max |diff| {d32:.2e}")

    tensors, md = make_ops()
    path = os.path.join(a.out, "ops.safetensors")
    save_safetensors(path, tensors, md)
    print(f"{path}: {os.path.getsize(path)} bytes, {len(OP_CASES)} cases")

    for name in ("net_small.safetensors", "net_small_v3.safetensors", "net_small_v4.safetensors",
                 "net_small_v4h.safetensors"):
        self_check_net(os.path.join(a.out, name))
    self_check_ops(a.out)
    total = sum(os.path.getsize(os.path.join(a.out, f)) for f in os.listdir(a.out))
    print(f"self-checks passed; total {total} bytes in {a.out}")


def self_check_net(path: str):
    """Re-reads a network fixture through the reference safetensors reader and checks it."""
    from safetensors import safe_open

    with safe_open(path, "pt") as f:
        md = f.metadata()
        t = {k: f.get_tensor(k) for k in f.keys()}
    arch = json.loads(md["codemapping.arch"])
    for k, v in {"codemapping.version": "1", "code_size": "32", "input_width": "64",
                 "input_height": "48", "avg_depth": "2.0", "reproj_avg_px": "1.0"}.items():
        if md.get(k) != v:
            raise AssertionError(f"metadata {k} = {md.get(k)!r}, want {v!r}")
    # p(c) = p0 + J c from the stored float32 tensors (float64 arithmetic), to ~1e-6
    c = t["fixture.code"].double()[0]
    for l in range(3):
        p0, pc, j = (t[f"fixture.prox0_{l}"].double()[0, 0], t[f"fixture.prox_code{l}"].double()[0, 0],
                     t[f"fixture.jac{l}"].double())
        if j.shape != (32, *p0.shape):
            raise AssertionError(f"jac{l} shape {tuple(j.shape)}")
        d = (pc - (p0 + torch.einsum("k,khw->hw", c, j))).abs().max().item()
        if d > 1e-6:
            raise AssertionError(f"stored level {l}: p(c) - (p0 + J c) = {d:.3e} > 1e-6")
    # the twin rebuilt from the metadata alone reproduces the stored outputs
    m = CodeVAE(arch=arch, with_vae=False).double()
    m.load_state_dict({k: v.double() for k, v in t.items() if not k.startswith("fixture.")}, strict=True)
    with torch.no_grad():
        prox, logb = m(t["fixture.input"].double(), t["fixture.code"].double())
    for l in range(3):
        for name, ref in ((f"fixture.prox_code{l}", prox[l]), (f"fixture.logb{l}", logb[l])):
            d = (t[name].double() - ref).abs().max().item()
            if d > 1e-6:
                raise AssertionError(f"{name}: twin from metadata differs by {d:.3e}")


def self_check_ops(out: str):
    """Re-evaluates every op case from the stored inputs."""
    from safetensors import safe_open

    with safe_open(os.path.join(out, "ops.safetensors"), "pt") as f:
        desc = json.loads(f.metadata()["ops"])
        ot = {k: f.get_tensor(k).double() for k in f.keys()}
    for name, d in desc.items():
        p = lambda s: ot.get(f"op.{name}.{s}")  # noqa: E731
        if d["op"] == "conv2d":
            y = F.conv2d(p("x"), p("w"), p("b"), stride=d["stride"], padding=d["kernel"] // 2)
            y = {"relu": F.relu, "sigmoid": torch.sigmoid, "none": lambda t: t}[d["act"]](y)
        elif d["op"] == "upsample2x":
            y = F.interpolate(p("x"), scale_factor=2, mode=d["mode"],
                              **({"align_corners": False} if d["mode"] == "bilinear" else {}))
        elif d["op"] == "linear":
            y = F.linear(p("x"), p("w"), p("b"))
        elif d["op"] == "concat":
            y = torch.cat([p("x"), p("x2")], 1)
        elif d["op"] == "mul":
            y = p("x") * p("x2")
        elif d["op"] == "code_basis":
            y = (p("x") * p("x2")[:, :, None, None]).sum(1, keepdim=True)
        else:
            y = {"relu": F.relu, "sigmoid": torch.sigmoid, "none": lambda t: t}[d["act"]](p("x"))
        if y.shape != p("y").shape or (y - p("y")).abs().max().item() > 1e-6:
            raise AssertionError(f"op case {name} does not reproduce")


if __name__ == "__main__":
    main()
