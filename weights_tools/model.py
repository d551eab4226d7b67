#!/usr/bin/env python3
"""PyTorch twin of the codemapping conditional VAE (see ARCHITECTURE.md, the contract).

The network is *defined* by the node list that `arch_json(height, width)` returns, the same JSON that is
stored in the safetensors metadata key `codemapping.arch`. `CodeVAE.forward` interprets that node list, so
the twin and the metadata cannot disagree. Every conv2d / linear node owns a module registered under the
node's name, so the state_dict keys are exactly the node's `weight` / `bias` fields ("enc0.weight", ...).

The VAE encoder (training only) lives under the attribute `vae`, so its tensors are named "vae.*" and the
exporter drops them.

    python weights_tools/model.py --stats [--height 192 --width 256]
"""
from __future__ import annotations

import argparse
import copy
import json
import math
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

CODE_SIZE = 32
CODE_CHANNELS = 8  # code channels per pyramid level in the decoder
INPUT_CHANNELS = 5  # gray, sparse proximity, error proximity, validity, interpolation proximity
FILL_CHANNEL = 4
LEVELS = 3
ACTS = ("none", "relu", "sigmoid")
OPS = ("conv2d", "linear", "reshape", "upsample2x", "concat", "mul", "act", "code_basis", "constant")


# --------------------------------------------------------------------------------------------------
# The architecture (v2) as metadata
# --------------------------------------------------------------------------------------------------
def arch_json(height: int = 192, width: int = 256, version: int = 2, basis_hidden: int = 0) -> dict:
    """The exact `codemapping.arch` dict of architecture `version` (2, 3 or 4) for an input of
    `height` x `width` (v3, v4: see ARCHITECTURE.md and the comment below). `basis_hidden` > 0 (v4
    only) gives the basis a hidden layer of that many channels.
    The v2 architecture:
    v2 = v1 (U-Net + gated code decoder) with the interpolation channel in the input and residual
    heads: prox_l = conv1x1([h_l, base_l]) where base_0 is the input itself and base_1, base_2 are
    learned stride-2 downsamplings of it (initialised by residual_init to the 2x2 mean of the
    interpolation channel), so that a fresh network predicts the interpolation exactly."""
    if height % 16 or width % 16 or height <= 0 or width <= 0:
        raise ValueError(f"input size {width}x{height} must be divisible by 16")
    if version not in (2, 3, 4):
        raise ValueError(f"architecture version {version} (2, 3 or 4)")
    if basis_hidden < 0 or (basis_hidden and version != 4):
        raise ValueError(f"basis_hidden {basis_hidden}: a count >= 0, and only for architecture v4")
    nodes: List[dict] = []

    def conv(name, inp, cout, k, s=1, act="relu"):
        nodes.append({"name": name, "op": "conv2d", "inputs": [inp], "out_channels": cout,
                      "kernel": k, "stride": s, "act": act,
                      "weight": f"{name}.weight", "bias": f"{name}.bias"})

    def up(name, inp, mode):
        nodes.append({"name": name, "op": "upsample2x", "inputs": [inp], "mode": mode})

    def cat(name, inputs):
        nodes.append({"name": name, "op": "concat", "inputs": list(inputs)})

    def mul(name, a, b):
        nodes.append({"name": name, "op": "mul", "inputs": [a, b]})

    def constant(name, shape):
        nodes.append({"name": name, "op": "constant", "inputs": [], "shape": list(shape), "weight": f"{name}.weight"})

    # U-Net features (code-independent)
    conv("enc0", "input", 16, 3)
    conv("enc1a", "enc0", 24, 3, 2)
    conv("enc1b", "enc1a", 24, 3)
    conv("enc2a", "enc1b", 32, 3, 2)
    conv("enc2b", "enc2a", 32, 3)
    conv("enc3a", "enc2b", 48, 3, 2)
    conv("enc3b", "enc3a", 48, 3)
    up("up3", "enc3b", "nearest")
    cat("cat2", ["up3", "enc2b"])
    conv("feat2", "cat2", 32, 3)
    up("up2", "feat2", "nearest")
    cat("cat1", ["up2", "enc1b"])
    conv("feat1", "cat1", 24, 3)
    up("up1", "feat1", "nearest")
    cat("cat0", ["up1", "enc0"])
    conv("feat0", "cat0", 16, 3)
    for l in range(LEVELS):
        conv(f"logb{l}", f"feat{l}", 1, 1, 1, "none")
    # The interpolation at levels 1 and 2 (residual bases)
    conv("base1", "input", 1, 3, 2, "none")
    conv("base2", "base1", 1, 3, 2, "none")

    def gated_head(l, lin_input, kernel):
        # h_l = lin_l(...) * sigmoid gate of the level's features
        conv(f"lin{l}", lin_input, CODE_CHANNELS, kernel, 1, "none")
        conv(f"gate{l}", f"feat{l}", CODE_CHANNELS, 1, 1, "sigmoid")
        mul(f"h{l}", f"lin{l}", f"gate{l}")

    def from_coarser(l):
        # the coarser level's h, upsampled, next to this level's features
        up(f"hup{l}", f"h{l + 1}", "bilinear")
        cat(f"ccat{l}", [f"hup{l}", f"feat{l}"])

    def prox_head(l, inputs):
        cat(f"res{l}", inputs)
        conv(f"prox{l}", f"res{l}", 1, 1, 1, "none")

    if version == 2:
        # Code decoder, affine in the code
        h16, w16 = height // 16, width // 16
        nodes.append({"name": "code_fc", "op": "linear", "inputs": ["code"],
                      "out_features": CODE_CHANNELS * h16 * w16,
                      "weight": "code_fc.weight", "bias": "code_fc.bias"})
        nodes.append({"name": "code_grid", "op": "reshape", "inputs": ["code_fc"],
                      "shape": [CODE_CHANNELS, h16, w16]})
        up("code_up16", "code_grid", "bilinear")
        up("code_up8", "code_up16", "bilinear")
        cat("ccat2", ["code_up8", "feat2"])
        gated_head(2, "ccat2", 3)
        prox_head(2, ["h2", "base2"])
        from_coarser(1)
        gated_head(1, "ccat1", 3)
        prox_head(1, ["h1", "base1"])
        from_coarser(0)
        gated_head(0, "ccat0", 1)
        prox_head(0, ["h0", "input"])
    else:
        # v3 and v4: the gated heads are v2's without the code grid, so h_l is code-independent, and
        # the code enters through a per-pixel basis, y(x) = sum_k c_k B_k(x) (op code_basis), B =
        # conv3x3 of the features (at level 0 also of the input), 32 maps; prox_l = conv1x1
        # [h_l, base_l, y_l]. Why: v2's code reached the depth only through a 12x16 grid, and the
        # code fitted to the ground truth improved it by 0.0003% (MODEL_CARD.md).
        if version == 3:
            gated_head(2, "feat2", 3)
        else:
            # v4 keeps v2's level-2 head input: what v2's code grid is at code 0 (its bias, upsampled
            # to level 2) is a constant here, so a v4 built from v2 weights (upgrade_v2_to_v4)
            # predicts exactly what they do at code 0.
            constant("code0", (CODE_CHANNELS, height // 4, width // 4))
            cat("ccat2", ["code0", "feat2"])
            gated_head(2, "ccat2", 3)
        from_coarser(1)
        gated_head(1, "ccat1", 3)
        from_coarser(0)
        gated_head(0, "ccat0", 1)
        cat("bcat0", ["feat0", "input"])
        if version == 3:
            # One basis per level: J_l = w_l B_l comes out of the forward pass, and the Jacobian
            # pass is one 1x1 conv per level.
            for l, src in enumerate(("bcat0", "feat1", "feat2")):
                conv(f"basis{l}", src, CODE_SIZE, 3, 1, "none")
                nodes.append({"name": f"y{l}", "op": "code_basis", "inputs": [f"basis{l}", "code"]})
        else:
            # v4: one basis B_0, whose code term y_0 is pooled 2x2 to the coarser levels (y_l = mean
            # of y_{l-1}, a fixed stride-2 conv; weight 1 on y_l in the heads). So J_1, J_2 are the
            # 2x2 means of J_0: one code means one depth change at every level of the
            # coarse-to-fine schedule (v3's levels each had their own).
            if basis_hidden:
                # The basis with a hidden layer of its own: a frozen trunk's features reach it through
                # a nonlinearity. basis0 = conv1x1 [bpre0, bhid0], so [I | 0] there is bpre0 alone
                # (add_basis_hidden starts from a trained plain basis that way).
                conv("bpre0", "bcat0", CODE_SIZE, 3, 1, "none")
                conv("bhid0", "bcat0", basis_hidden, 3, 1, "relu")
                cat("bmix0", ["bpre0", "bhid0"])
                conv("basis0", "bmix0", CODE_SIZE, 1, 1, "none")
            else:
                conv("basis0", "bcat0", CODE_SIZE, 3, 1, "none")
            nodes.append({"name": "y0", "op": "code_basis", "inputs": ["basis0", "code"]})
            conv("y1", "y0", 1, 3, 2, "none")
            conv("y2", "y1", 1, 3, 2, "none")
        for l, base in ((2, "base2"), (1, "base1"), (0, "input")):
            prox_head(l, [f"h{l}", base, f"y{l}"])

    return {
        "input": {"name": "input", "channels": INPUT_CHANNELS, "height": height, "width": width},
        "code": {"name": "code", "size": CODE_SIZE},
        "nodes": nodes,
        "outputs": {"prox": [f"prox{l}" for l in range(LEVELS)],
                    "log_b": [f"logb{l}" for l in range(LEVELS)]},
    }


def infer_shapes(arch: dict) -> Dict[str, tuple]:
    """Per-sample shape of every named tensor: (C, H, W) for images, (F,) for flat vectors.
    Validates the graph (known ops, inputs defined before use, matching shapes)."""
    inp, code = arch["input"], arch["code"]
    shapes: Dict[str, tuple] = {inp["name"]: (inp["channels"], inp["height"], inp["width"]),
                                code["name"]: (code["size"],)}
    for n in arch["nodes"]:
        name, op = n["name"], n["op"]
        if name in shapes:
            raise ValueError(f"node {name}: name defined twice")
        if op not in OPS:
            raise ValueError(f"node {name}: unknown op {op!r}")
        for i in n["inputs"]:
            if i not in shapes:
                raise ValueError(f"node {name}: input {i!r} not defined before use")
        xs = [shapes[i] for i in n["inputs"]]
        if op == "constant":
            if xs or len(n["shape"]) != 3 or min(n["shape"]) <= 0:
                raise ValueError(f"node {name}: constant takes no inputs and a [C, H, W] shape")
            out = tuple(n["shape"])
        elif op == "conv2d":
            (c, h, w), k, s = xs[0], n["kernel"], n["stride"]
            if k not in (1, 3) or s not in (1, 2) or n["act"] not in ACTS:
                raise ValueError(f"node {name}: bad conv2d fields")
            p = k // 2
            out = (n["out_channels"], (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1)
        elif op == "linear":
            out = (n["out_features"],)
        elif op == "reshape":
            if math.prod(xs[0]) != math.prod(n["shape"]):
                raise ValueError(f"node {name}: reshape {xs[0]} -> {n['shape']}")
            out = tuple(n["shape"])
        elif op == "upsample2x":
            if n["mode"] not in ("nearest", "bilinear"):
                raise ValueError(f"node {name}: bad mode")
            c, h, w = xs[0]
            out = (c, 2 * h, 2 * w)
        elif op == "concat":
            if len({x[1:] for x in xs}) != 1:
                raise ValueError(f"node {name}: concat inputs differ in H, W: {xs}")
            out = (sum(x[0] for x in xs), *xs[0][1:])
        elif op == "mul":
            if len(xs) != 2 or xs[0] != xs[1]:
                raise ValueError(f"node {name}: mul needs two same-shape inputs: {xs}")
            out = xs[0]
        elif op == "code_basis":
            if len(xs) != 2 or n["inputs"][1] != code["name"] or len(xs[0]) != 3 or xs[0][0] != code["size"]:
                raise ValueError(f"node {name}: code_basis takes [basis with {code['size']} channels, the code]: {xs}")
            out = (1, *xs[0][1:])
        else:  # act
            if n["act"] not in ACTS:
                raise ValueError(f"node {name}: bad act")
            out = xs[0]
        shapes[name] = out
    return shapes


def code_dependent(arch: dict) -> set:
    dep = {arch["code"]["name"]}
    for n in arch["nodes"]:
        if any(i in dep for i in n["inputs"]):
            dep.add(n["name"])
    return dep


def check_affinity(arch: dict) -> None:
    """The runtime's load-time rule: every code-dependent node is affine in the code."""
    dep = code_dependent(arch)
    for n in arch["nodes"]:
        if n["name"] not in dep:
            continue
        op = n["op"]
        ok = (op in ("conv2d", "linear") and n.get("act", "none") == "none") or \
             op in ("upsample2x", "reshape", "concat") or \
             (op == "mul" and sum(i in dep for i in n["inputs"]) == 1) or \
             (op == "code_basis" and n["inputs"][0] not in dep)
        if not ok:
            raise ValueError(f"node {n['name']} ({op}) depends on the code but is not affine in it")


def _act(x: torch.Tensor, act: str) -> torch.Tensor:
    if act == "relu":
        return F.relu(x)
    if act == "sigmoid":
        return torch.sigmoid(x)
    return x


# --------------------------------------------------------------------------------------------------
# VAE encoder (training only; tensors "vae.*", never exported)
# --------------------------------------------------------------------------------------------------
class VAEEncoder(nn.Module):
    """(ground-truth proximity at level 0 [N,1,H,W] (0 where invalid), its validity mask [N,1,H,W],
    level-0 features [N,Cf,H,W]) -> (mu [N,32], logvar [N,32]).
    Four 3x3 stride-2 ReLU convs (32, 48, 64, 64 channels), global average pool, linear to 2*code_size."""

    def __init__(self, feat_channels: int = 16, code_size: int = CODE_SIZE,
                 widths: Sequence[int] = (32, 48, 64, 64)):
        super().__init__()
        cin = 2 + feat_channels
        self.convs = nn.ModuleList()
        for w in widths:
            self.convs.append(nn.Conv2d(cin, w, 3, stride=2, padding=1))
            cin = w
        self.fc = nn.Linear(cin, 2 * code_size)
        self.code_size = code_size

    def forward(self, prox_gt, mask, feat0):
        x = torch.cat([prox_gt * mask, mask, feat0], dim=1)
        for c in self.convs:
            x = F.relu(c(x))
        x = x.mean(dim=(2, 3))
        mu, logvar = self.fc(x).chunk(2, dim=1)
        return mu, logvar.clamp(-10.0, 10.0)


# --------------------------------------------------------------------------------------------------
# The twin
# --------------------------------------------------------------------------------------------------
# The environment's key for the crop window's offset (CodeVAE.features(crop=...)).
CROP_KEY = "__crop__"


class CodeVAE(nn.Module):
    """CodeVAE(height=192, width=256) builds v2; CodeVAE(arch=dict) builds any arch (e.g. from metadata).
    forward(inp [N,5,H,W], code [N,32]) -> (prox list fine-to-coarse, logb list), each [N,1,H_l,W_l]."""

    def __init__(self, height: int = 192, width: int = 256, arch: Optional[dict] = None,
                 with_vae: bool = True, vae_feature: str = "feat0", version: int = 2, basis_hidden: int = 0):
        super().__init__()
        self.arch = copy.deepcopy(arch) if arch is not None else arch_json(height, width, version, basis_hidden)
        self.shapes = infer_shapes(self.arch)
        check_affinity(self.arch)
        self.height = self.arch["input"]["height"]
        self.width = self.arch["input"]["width"]
        self.code_size = self.arch["code"]["size"]
        self.input_name = self.arch["input"]["name"]
        self.code_name = self.arch["code"]["name"]
        self.nodes = self.arch["nodes"]
        self.code_dep = code_dependent(self.arch)
        self.feature_nodes = [n for n in self.nodes if n["name"] not in self.code_dep]
        self.decoder_nodes = [n for n in self.nodes if n["name"] in self.code_dep]
        self.prox_names = list(self.arch["outputs"]["prox"])
        self.logb_names = list(self.arch["outputs"]["log_b"])
        for n in self.nodes:
            if n["op"] == "conv2d":
                cin = self.shapes[n["inputs"][0]][0]
                m = nn.Conv2d(cin, n["out_channels"], n["kernel"], stride=n["stride"],
                              padding=n["kernel"] // 2)
            elif n["op"] == "linear":
                fin = math.prod(self.shapes[n["inputs"][0]])
                m = nn.Linear(fin, n["out_features"])
            elif n["op"] == "constant":
                if n["weight"] != f"{n['name']}.weight":
                    raise ValueError(f"node {n['name']}: its tensor's name must be <node>.weight")
                m = nn.Module()
                m.weight = nn.Parameter(torch.zeros(n["shape"]))
                self.add_module(n["name"], m)
                continue
            else:
                continue
            if n["weight"] != f"{n['name']}.weight" or n["bias"] != f"{n['name']}.bias":
                raise ValueError(f"node {n['name']}: tensor names must be <node>.weight/<node>.bias")
            self.add_module(n["name"], m)
        self.vae_feature = vae_feature
        self.vae = VAEEncoder(self.shapes[vae_feature][0], self.code_size) if with_vae else None

    # ---- interpreter ----------------------------------------------------------------------------
    def _node(self, n: dict, env: Dict[str, torch.Tensor]) -> torch.Tensor:
        op = n["op"]
        xs = [env[i] for i in n["inputs"]]
        if op == "conv2d":
            return _act(F.conv2d(xs[0], self.get_parameter(n["weight"]), self.get_parameter(n["bias"]),
                                 stride=n["stride"], padding=n["kernel"] // 2), n["act"])
        if op == "linear":
            x = xs[0].reshape(xs[0].shape[0], -1)
            return F.linear(x, self.get_parameter(n["weight"]), self.get_parameter(n["bias"]))
        if op == "reshape":
            return xs[0].reshape(xs[0].shape[0], *n["shape"])
        if op == "upsample2x":
            if n["mode"] == "bilinear":
                return F.interpolate(xs[0], scale_factor=2, mode="bilinear", align_corners=False)
            return F.interpolate(xs[0], scale_factor=2, mode="nearest")
        if op == "concat":
            if len({tuple(x.shape[-2:]) for x in xs}) > 1:
                xs = self._cut_to_crop(xs, env)
            return torch.cat(xs, dim=1)
        if op == "mul":
            return xs[0] * xs[1]
        if op == "act":
            return _act(xs[0], n["act"])
        if op == "code_basis":
            return (xs[0] * xs[1][:, :, None, None]).sum(1, keepdim=True)
        if op == "constant":
            return self.get_parameter(n["weight"]).unsqueeze(0).expand(env[self.input_name].shape[0], -1, -1, -1)
        raise ValueError(f"unknown op {op}")

    def _cut_to_crop(self, xs: List[torch.Tensor], env: Dict[str, torch.Tensor]) -> List[torch.Tensor]:
        """Training on crops (train.py --crop): the image's tensors are the crop's, while tensors made
        from the code alone (v2's code grid) are the whole frame's; those are cut to the crop window.
        Its offset, env[CROP_KEY], is in full-resolution pixels, a multiple of 16."""
        if CROP_KEY not in env:
            raise ValueError(f"concat of sizes {[tuple(x.shape[-2:]) for x in xs]} outside crop training")
        y0, x0 = env[CROP_KEY]
        h, w = min(x.shape[-2] for x in xs), min(x.shape[-1] for x in xs)
        out = []
        for x in xs:
            if tuple(x.shape[-2:]) != (h, w):
                scale = x.shape[-2] / self.height  # a whole-frame tensor at this level
                if x.shape[-1] != round(scale * self.width):
                    raise ValueError(f"concat: a {tuple(x.shape[-2:])} tensor is not a level of the {self.height}x{self.width} frame")
                oy, ox = round(y0 * scale), round(x0 * scale)
                x = x[..., oy:oy + h, ox:ox + w]
            out.append(x)
        return out

    def features(self, inp: torch.Tensor, crop: Optional[tuple] = None) -> Dict[str, torch.Tensor]:
        """Runs the code-independent nodes (U-Net, log b heads, gates). Returns the environment.
        `crop` = (y0, x0): `inp` is the window of the frame at that offset (train.py --crop)."""
        env = {self.input_name: inp}
        if crop is not None:
            env[CROP_KEY] = crop
        for n in self.feature_nodes:
            env[n["name"]] = self._node(n, env)
        return env

    def decode(self, env: Dict[str, torch.Tensor], code: torch.Tensor) -> List[torch.Tensor]:
        """Runs the code-dependent nodes on top of `features(...)`; returns the prox list."""
        env = dict(env)
        env[self.code_name] = code
        for n in self.decoder_nodes:
            env[n["name"]] = self._node(n, env)
        return [env[k] for k in self.prox_names]

    def forward(self, inp: torch.Tensor, code: Optional[torch.Tensor] = None):
        if code is None:
            code = inp.new_zeros(inp.shape[0], self.code_size)
        env = self.features(inp)
        prox = self.decode(env, code)
        return prox, [env[k] for k in self.logb_names]

    # ---- Jacobian ---------------------------------------------------------------------------------
    def decode_jacobian(self, inp: torch.Tensor, env: Optional[Dict[str, torch.Tensor]] = None):
        """J = dp/dc per level, [code_size, H_l, W_l], by torch.func.jacfwd over the code (N = 1)."""
        if env is None:
            if inp.shape[0] != 1:
                raise ValueError("decode_jacobian needs N = 1")
            env = self.features(inp)
        c0 = env[self.input_name].new_zeros(1, self.code_size)
        jac = torch.func.jacfwd(lambda c: tuple(self.decode(env, c)))(c0)
        # each: [1, 1, H, W, 1, code] -> [code, H, W]
        return [j.reshape(j.shape[2], j.shape[3], self.code_size).permute(2, 0, 1).contiguous()
                for j in jac]

    def jacobian_tangents(self, env: Dict[str, torch.Tensor]) -> List[torch.Tensor]:
        """The runtime's Jacobian pass: the 32 code tangents as a batch (N = 32), each code-dependent node
        replaced by its JVP (same op without bias, restricted to the code-dependent input channels for
        concat, times the constant factor for mul, the basis itself for code_basis). Returns J per
        level, [code_size, H_l, W_l]; for a batch of N samples, [N * code_size, H_l, W_l]."""
        t = self.tangents(env)
        return [t[k][0][:, 0].contiguous() for k in self.prox_names]

    def pooled_basis(self) -> bool:
        """v4 with its fixed weights in place: J_0 = basis0 and J_l = its 2x2 means (v4_fix_code_path)."""
        if "basis0" not in self.shapes or "y1" not in self.shapes:
            return False
        pool = torch.zeros(1, 1, 3, 3)
        pool[0, 0, 1:3, 1:3] = 0.25
        with torch.no_grad():
            return all(torch.equal(self.get_parameter(f"y{l}.weight").detach().cpu().float(), pool)
                       and float(self.get_parameter(f"y{l}.bias").detach().abs().max()) == 0.0 for l in (1, 2)) and \
                all(float(self.get_parameter(f"prox{l}.weight")[0, -1]) == 1.0 for l in range(LEVELS))

    def batch_jacobian(self, env: Dict[str, torch.Tensor]) -> List[torch.Tensor]:
        """J per level for every sample of the batch, [N, code_size, H_l, W_l] (differentiable). For v4
        it is the basis and its 2x2 means, without the tangent pass (the same values, much cheaper to
        differentiate in training)."""
        if self.pooled_basis():
            jac = [env["basis0"]]
            for _ in range(1, LEVELS):
                jac.append(F.avg_pool2d(jac[-1], 2))
            return jac
        n = env[self.input_name].shape[0]
        return [j.reshape(n, self.code_size, *j.shape[1:]) for j in self.jacobian_tangents(env)]

    def tangents(self, env: Dict[str, torch.Tensor]) -> Dict[str, tuple]:
        """Tangents of every code-dependent node: name -> (tensor [N * 32, C', ...], channel index list
        into the primal tensor's channels, None = all channels). Row n * 32 + k is sample n's
        tangent along code dimension k."""
        ref = env[self.input_name]
        nb, kc = ref.shape[0], self.code_size
        t = {self.code_name: (torch.eye(kc, dtype=ref.dtype, device=ref.device).repeat(nb, 1), None)}
        for n in self.decoder_nodes:
            op = n["op"]
            if op == "code_basis":
                # y = sum_k c_k B_k: along code dimension k the tangent is B_k itself.
                basis = env[n["inputs"][0]]
                t[n["name"]] = (basis.reshape(nb * kc, 1, *basis.shape[2:]), None)
                continue
            dins = [i for i in n["inputs"] if i in t]
            x, idx = t[dins[0]]
            if op == "conv2d":
                w = self.get_parameter(n["weight"])
                if idx is not None:
                    w = w[:, idx]
                y = F.conv2d(x, w, None, stride=n["stride"], padding=n["kernel"] // 2)
                t[n["name"]] = (y, None)
            elif op == "linear":
                assert idx is None
                t[n["name"]] = (F.linear(x.reshape(x.shape[0], -1), self.get_parameter(n["weight"])), None)
            elif op == "reshape":
                assert idx is None
                t[n["name"]] = (x.reshape(x.shape[0], *n["shape"]), None)
            elif op == "upsample2x":
                if n["mode"] == "bilinear":
                    y = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
                else:
                    y = F.interpolate(x, scale_factor=2, mode="nearest")
                t[n["name"]] = (y, idx)
            elif op == "concat":
                parts, cidx, off = [], [], 0
                for i in n["inputs"]:
                    c = self.shapes[i][0]
                    if i in t:
                        xi, ii = t[i]
                        parts.append(xi)
                        cidx += [off + k for k in (range(c) if ii is None else ii)]
                    off += c
                full = cidx == list(range(off))
                t[n["name"]] = (torch.cat(parts, dim=1), None if full else cidx)
            elif op == "mul":
                other = [i for i in n["inputs"] if i not in t][0]
                f = env[other].repeat_interleave(kc, 0)
                if idx is not None:
                    f = f[:, idx]
                t[n["name"]] = (x * f, idx)
            else:
                raise ValueError(f"node {n['name']}: {op} is not affine")
        return t

    # ---- training -------------------------------------------------------------------------------
    def vae_forward(self, inp, prox_gt, mask, sample: bool = True):
        """Training pass: encode the ground truth to (mu, logvar), sample the code, decode.
        Returns (prox list, logb list, mu, logvar)."""
        env = self.features(inp)
        mu, logvar = self.vae(prox_gt, mask, env[self.vae_feature])
        code = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
        prox = self.decode(env, code)
        return prox, [env[k] for k in self.logb_names], mu, logvar

    def runtime_state_dict(self) -> Dict[str, torch.Tensor]:
        return {k: v for k, v in self.state_dict().items() if not k.startswith("vae.")}


def init_weights(model: CodeVAE, bias_std: float = 0.0, generator: Optional[torch.Generator] = None):
    """He-normal init for ReLU convs (std sqrt(2/fan_in)), LeCun-normal (std sqrt(1/fan_in)) for act "none"
    convs and linear layers, 4x LeCun for sigmoid gates (so the gates spread over ~(0.2, 0.8) instead of
    sitting at 0.5), biases and constants N(0, bias_std^2) (0 = zeros). Keeps activations O(1) through the U-Net
    and the decoder; for random-weight fixtures see also calibrate_code_path."""
    with torch.no_grad():
        for n in model.nodes:
            if n["op"] == "constant":
                c = model.get_parameter(n["weight"])
                c.copy_(torch.randn(c.shape, generator=generator) * bias_std)
            if n["op"] not in ("conv2d", "linear"):
                continue
            w = model.get_parameter(n["weight"])
            b = model.get_parameter(n["bias"])
            fan_in = w[0].numel()
            gain = {"relu": 2.0, "sigmoid": 16.0}.get(n.get("act", "none"), 1.0)
            w.copy_(torch.randn(w.shape, generator=generator) * math.sqrt(gain / fan_in))
            b.copy_(torch.randn(b.shape, generator=generator) * bias_std)


def residual_init(model: CodeVAE):
    """v2 training init on top of init_weights. base1/base2 = exact 2x2 means of the interpolation
    channel (taps (1,1), (1,2), (2,1), (2,2) of a stride-2 3x3 conv cover pixels 2i, 2i+1); each prox
    head passes its base through with weight 1 (other input channels 0, bias 0); each lin{l} starts
    with zero weights on the image features and zero bias, so that h_l is purely code-dependent and
    vanishes at code 0. A fresh network then predicts the interpolation at code 0, exactly, while
    the code keeps full authority over the depth (J != 0) from the first step, so the VAE encoder
    gets a gradient at once. Training learns the residual."""
    with torch.no_grad():
        for name, channel in (("base1", FILL_CHANNEL), ("base2", 0)):
            w, b = model.get_parameter(f"{name}.weight"), model.get_parameter(f"{name}.bias")
            w.zero_()
            w[0, channel, 1:3, 1:3] = 0.25
            b.zero_()
        for l in range(LEVELS):
            w, b = model.get_parameter(f"prox{l}.weight"), model.get_parameter(f"prox{l}.bias")
            w[:, CODE_CHANNELS:] = 0.0
            w[0, CODE_CHANNELS + (FILL_CHANNEL if l == 0 else 0)] = 1.0
            b.zero_()
            lw, lb = model.get_parameter(f"lin{l}.weight"), model.get_parameter(f"lin{l}.bias")
            lw[:, CODE_CHANNELS:] = 0.0
            lb.zero_()


def upgrade_v2_to_v3(v2: CodeVAE, basis_std: float = 0.01, generator: Optional[torch.Generator] = None) -> CodeVAE:
    """A v3 network (with_vae=False) initialised from trained v2 weights: the U-Net, bases, gates and
    lin_l are copied (lin2 without its code-grid columns), each prox_l keeps its weights and gets
    weight 1 on y_l, and the new basis convs start at N(0, basis_std^2) with zero bias. At code 0
    the v3 head then equals v2's up to the code grid's bias, which v3 no longer has."""
    v3 = CodeVAE(v2.height, v2.width, with_vae=False, version=3)
    sd2 = v2.runtime_state_dict()
    with torch.no_grad():
        for name, p in v3.named_parameters():
            if name.startswith("basis"):
                p.copy_(torch.randn(p.shape, generator=generator) * basis_std if name.endswith("weight") else torch.zeros_like(p))
            elif name == "lin2.weight":
                p.copy_(sd2[name][:, CODE_CHANNELS:])
            elif name.startswith("prox") and name.endswith("weight"):
                p.zero_()
                p[:, :-1] = sd2[name]
                p[:, -1] = 1.0
            else:
                p.copy_(sd2[name])
    return v3


V4_FIXED = ("y1.weight", "y1.bias", "y2.weight", "y2.bias")


def v4_fix_code_path(model: CodeVAE) -> None:
    """v4's fixed weights (re-applied after every optimiser step): y1, y2 are exact 2x2 means (taps
    (1,1), (1,2), (2,1), (2,2) of the stride-2 3x3 conv), and each prox_l sees y_l with weight 1."""
    with torch.no_grad():
        for name in ("y1", "y2"):
            w, b = model.get_parameter(f"{name}.weight"), model.get_parameter(f"{name}.bias")
            w.zero_()
            w[0, 0, 1:3, 1:3] = 0.25
            b.zero_()
        for l in range(LEVELS):
            model.get_parameter(f"prox{l}.weight")[:, -1] = 1.0


def upgrade_v2_to_v4(v2: CodeVAE, basis_std: float = 0.01, with_vae: bool = True,
                     generator: Optional[torch.Generator] = None) -> CodeVAE:
    """A v4 network initialised from trained v2 weights that predicts what they do at code 0: the U-Net,
    bases, gates and lin_l copied, v2's code grid at code 0 as the constant code0, prox_l's weights
    kept, the basis N(0, basis_std^2) with zero bias, the pooling and the unit weights on y_l set
    (v4_fix_code_path); a fresh VAE encoder when with_vae."""
    v4 = CodeVAE(v2.height, v2.width, with_vae=with_vae, version=4)
    sd2 = v2.runtime_state_dict()
    with torch.no_grad():
        for name, p in v4.named_parameters():
            if name.startswith("vae."):
                continue
            if name.startswith("basis"):
                p.copy_(torch.randn(p.shape, generator=generator) * basis_std if name.endswith("weight") else torch.zeros_like(p))
            elif name in V4_FIXED:
                continue
            elif name == "code0.weight":
                grid = sd2["code_fc.bias"].reshape(1, CODE_CHANNELS, v2.height // 16, v2.width // 16)
                for _ in range(2):
                    grid = F.interpolate(grid, scale_factor=2, mode="bilinear", align_corners=False)
                p.copy_(grid[0])
            elif name.startswith("prox") and name.endswith("weight"):
                p.zero_()
                p[:, :-1] = sd2[name]
            else:
                p.copy_(sd2[name])
    v4_fix_code_path(v4)
    return v4


BASIS_PREFIXES = ("basis", "bpre", "bhid")


def is_basis_parameter(name: str) -> bool:
    """The parameters of v3/v4's code basis (what --freeze-trunk trains)."""
    return name.startswith(BASIS_PREFIXES)


def add_basis_hidden(v4: CodeVAE, hidden: int, generator: Optional[torch.Generator] = None) -> CodeVAE:
    """The v4 network with a hidden basis layer of `hidden` channels that predicts exactly what `v4`
    does at every code: its basis0 becomes bpre0, the new 1x1 basis0 is [I | 0], and bhid0 is drawn
    He-normal (it starts unused, and learns once basis0's zero columns move)."""
    if "bhid0" in v4.shapes:
        raise ValueError("the network's basis already has a hidden layer")
    new = CodeVAE(v4.height, v4.width, with_vae=v4.vae is not None, version=4, basis_hidden=hidden)
    old = dict(v4.named_parameters())
    with torch.no_grad():
        for name, p in new.named_parameters():
            if name.startswith("bpre0."):
                p.copy_(old["basis0." + name.split(".", 1)[1]])
            elif name == "basis0.weight":
                p.zero_()
                p[:, :CODE_SIZE, 0, 0] = torch.eye(CODE_SIZE)
            elif name == "basis0.bias":
                p.zero_()
            elif name == "bhid0.weight":
                fan_in = p.shape[1] * p.shape[2] * p.shape[3]
                p.copy_(torch.randn(p.shape, generator=generator) * math.sqrt(2.0 / fan_in))
            elif name == "bhid0.bias":
                p.zero_()
            else:
                p.copy_(old[name])
    return new


def fit_code(basis: torch.Tensor, target: torch.Tensor, weight: torch.Tensor, prior: float,
             robust: float = 0.0, rounds: int = 3) -> torch.Tensor:
    """Per image: c = argmin sum_x weight rho(B(x) c - target) + prior |c|^2, basis [N, K, H, W],
    target and weight [N, H, W]. `robust` 0: least squares; > 0: Huber with that threshold
    (proximity units) by iteratively reweighted least squares (`rounds` reweightings, the weights
    not differentiated), as the Gauss-Newton's Huber weights do; the ground truth's outliers (holes,
    unregistered edges) would otherwise pull a least-squares code. Differentiable in the basis."""
    n, k = basis.shape[:2]
    b = basis.reshape(n, k, -1)
    t = target.reshape(n, -1, 1)
    w = weight.reshape(n, 1, -1)
    c = None
    for _ in range(1 + (rounds if robust > 0 else 0)):
        if c is not None:
            r = ((b.transpose(1, 2) @ c[..., None]) - t).abs().detach()[..., 0]
            w = (weight.reshape(n, -1) * torch.clamp(robust / r.clamp_min(1e-12), max=1.0)).reshape(n, 1, -1)
        h = (b * w) @ b.transpose(1, 2) + prior * torch.eye(k, dtype=b.dtype)
        c = torch.linalg.solve(h, (b * w) @ t)[..., 0]
    return c


def calibrate_code_path(model: CodeVAE, inp: torch.Tensor, target: Optional[float] = None) -> Dict[str, float]:
    """Data-dependent rescaling of the code path (used for the random-weight fixtures). With plain fan-in
    init the code's share shrinks at every level (8 of 40/32/24 concat channels, gates ~0.5), so J at
    level 0 came out ~1e-3, too small for a meaningful parity test. For each code-dependent conv2d/linear
    node in execution order, the weight columns that see code-dependent channels are scaled so that the
    node's Jacobian has RMS `target` (default 1/sqrt(code_size)) per code dimension on `inp` (N = 1).
    Biases and code-independent weights are untouched. Returns the scale factors."""
    target = target if target is not None else 1.0 / math.sqrt(model.code_size)
    scales = {}
    with torch.no_grad():
        m64 = copy.deepcopy(model).double()
        env = m64.features(inp.double())
        for n in model.decoder_nodes:
            if n["op"] not in ("conv2d", "linear"):
                continue
            t = m64.tangents(env)
            _, idx = t[n["inputs"][0]]
            rms = t[n["name"]][0].pow(2).mean().sqrt().item()
            s = target / rms
            for m in (model, m64):
                w = m.get_parameter(n["weight"])
                if idx is None:
                    w.mul_(s)
                else:
                    w[:, idx] = w[:, idx] * s
            scales[n["name"]] = s
    return scales


# --------------------------------------------------------------------------------------------------
# Loss (DESIGN.md): Laplace NLL |p - p_gt| / b + log b over valid pixels at every level, plus KL
# --------------------------------------------------------------------------------------------------
def gt_pyramid(prox_gt: torch.Tensor, mask: torch.Tensor, levels: int = LEVELS):
    """Ground truth per level: 2x2 average of the *valid* pixels; a coarse pixel is valid when any of its
    four children is. prox_gt, mask: [N,1,H,W]. Returns lists (fine to coarse)."""
    gts, masks = [prox_gt * mask], [mask]
    for _ in range(1, levels):
        g, m = gts[-1], masks[-1]
        num = F.avg_pool2d(g * m, 2)
        den = F.avg_pool2d(m, 2)
        valid = (den > 0).to(g.dtype)
        gts.append(torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num)))
        masks.append(valid)
    return gts, masks


def loss(prox: List[torch.Tensor], logb: List[torch.Tensor], prox_gt: torch.Tensor, mask: torch.Tensor,
         mu: torch.Tensor, logvar: torch.Tensor, kl_weight: float = 1.0, reduction: str = "sum"):
    """Total loss and its parts. NLL per level = sum over valid pixels of |p - p_gt| * exp(-log b) + log b
    (proximity units); reduction "sum": per-image sum over pixels and levels, mean over the batch (as in
    DESIGN.md); "mean": per-level mean over valid pixels, summed over levels. KL of N(mu, exp(logvar))
    against N(0, I), summed over the code, mean over the batch."""
    gts, masks = gt_pyramid(prox_gt, mask, len(prox))
    nb = prox[0].shape[0]
    parts = {}
    nll_total = prox[0].new_zeros(())
    for l, (p, lb, g, m) in enumerate(zip(prox, logb, gts, masks)):
        nll = (torch.abs(p - g) * torch.exp(-lb) + lb) * m
        if reduction == "sum":
            v = nll.sum() / nb
        elif reduction == "mean":
            v = nll.sum() / m.sum().clamp_min(1.0)
        else:
            raise ValueError(reduction)
        parts[f"nll{l}"] = v
        nll_total = nll_total + v
    kl = (-0.5 * (1.0 + logvar - mu.pow(2) - logvar.exp())).sum(dim=1).mean()
    parts["nll"] = nll_total
    parts["kl"] = kl
    total = nll_total + kl_weight * kl
    parts["total"] = total
    return total, parts


# --------------------------------------------------------------------------------------------------
# Stats
# --------------------------------------------------------------------------------------------------
def count_macs(arch: dict) -> Dict[str, int]:
    """Multiply-adds per conv2d / linear node for one N = 1 forward."""
    shapes = infer_shapes(arch)
    macs = {}
    for n in arch["nodes"]:
        if n["op"] == "conv2d":
            cin = shapes[n["inputs"][0]][0]
            cout, ho, wo = shapes[n["name"]]
            macs[n["name"]] = cout * cin * n["kernel"] ** 2 * ho * wo
        elif n["op"] == "linear":
            macs[n["name"]] = math.prod(shapes[n["inputs"][0]]) * n["out_features"]
    return macs


def stats(height: int = 192, width: int = 256, version: int = 2) -> dict:
    model = CodeVAE(height, width, version=version)
    arch = model.arch
    dep = code_dependent(arch)
    shapes = infer_shapes(arch)
    macs = count_macs(arch)
    runtime_params = sum(v.numel() for v in model.runtime_state_dict().values())
    vae_params = sum(p.numel() for p in model.vae.parameters())
    unet = sum(v for k, v in macs.items() if k not in dep)
    dec = sum(v for k, v in macs.items() if k in dep)
    # Jacobian pass: 32 tangents through the code-dependent nodes, weights restricted to code channels
    jac = 0
    cdep_ch: Dict[str, int] = {arch["code"]["name"]: arch["code"]["size"]}
    for n in arch["nodes"]:
        if n["name"] not in dep:
            continue
        if n["op"] == "concat":
            cdep_ch[n["name"]] = sum(cdep_ch[i] for i in n["inputs"] if i in dep)
        elif n["op"] in ("conv2d", "linear"):
            cin_full = shapes[n["inputs"][0]][0] if n["op"] == "conv2d" else math.prod(shapes[n["inputs"][0]])
            cin_dep = cdep_ch[n["inputs"][0]] if n["op"] == "conv2d" else cin_full
            jac += macs[n["name"]] * cin_dep // cin_full * arch["code"]["size"]
            cdep_ch[n["name"]] = shapes[n["name"]][0]
        else:
            di = [i for i in n["inputs"] if i in dep][0]
            cdep_ch[n["name"]] = cdep_ch[di] if n["op"] not in ("reshape", "code_basis") else shapes[n["name"]][0]
    return {
        "input": f"1x{INPUT_CHANNELS}x{height}x{width}",
        "params_runtime": runtime_params,
        "params_vae_encoder": vae_params,
        "macs_unet_and_heads": unet,
        "macs_code_decoder": dec,
        "flops_forward": 2 * (unet + dec),
        "gflops_forward": round(2 * (unet + dec) / 1e9, 4),
        "flops_jacobian_32_tangents": 2 * jac,
        "macs_per_node": macs,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stats", action="store_true", help="print parameter count and FLOPs")
    ap.add_argument("--arch", action="store_true", help="print the codemapping.arch JSON")
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--version", type=int, default=2, choices=[2, 3])
    a = ap.parse_args()
    if a.arch:
        print(json.dumps(arch_json(a.height, a.width, a.version), indent=1))
    if a.stats or not a.arch:
        s = stats(a.height, a.width, a.version)
        per = s.pop("macs_per_node")
        print(json.dumps(s, indent=1))
        print("multiply-adds per node:", ", ".join(f"{k} {v/1e6:.2f}M" for k, v in per.items()))


if __name__ == "__main__":
    main()
