#!/usr/bin/env python3
"""Export the runtime part of a CodeVAE (no "vae.*" tensors) to .safetensors with the codemapping metadata.

    python weights_tools/export.py --checkpoint CKPT --out FILE.safetensors [--f16]
    python weights_tools/export.py --out dev.safetensors --seed 0        # random init, for development

The file is written by `save_safetensors` below rather than safetensors.torch.save_file, because the
latter orders the metadata keys at random (a Rust HashMap), so the same tensors gave different bytes on
every run. The format is the standard one (u64 LE header length, JSON header, raw little-endian data);
safetensors.safe_open and the Rust crate read it.
"""
from __future__ import annotations

import argparse
import json
import os
import struct
import sys
from typing import Dict, Optional

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from model import CODE_SIZE, CodeVAE, init_weights  # noqa: E402

_DTYPES = {torch.float32: ("F32", 4), torch.float16: ("F16", 2), torch.float64: ("F64", 8),
           torch.bfloat16: ("BF16", 2), torch.int32: ("I32", 4), torch.int64: ("I64", 8),
           torch.uint8: ("U8", 1)}


def save_safetensors(path: str, tensors: Dict[str, torch.Tensor], metadata: Optional[Dict[str, str]] = None):
    """Deterministic safetensors writer: metadata keys in the given order, tensors sorted by
    (element size descending, name) as the reference writer does, so every tensor is aligned."""
    for k, v in (metadata or {}).items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise TypeError(f"metadata {k!r}: keys and values must be strings")
    items = sorted(tensors.items(), key=lambda kv: (-_DTYPES[kv[1].dtype][1], kv[0]))
    header: Dict[str, object] = {}
    if metadata:
        header["__metadata__"] = dict(metadata)
    blobs, off = [], 0
    for name, t in items:
        t = t.detach().cpu().contiguous()
        if t.dtype == torch.bfloat16:
            raw = t.view(torch.int16).numpy().astype("<i2").tobytes()
        else:
            raw = t.numpy().astype(t.numpy().dtype.newbyteorder("<")).tobytes()
        header[name] = {"dtype": _DTYPES[t.dtype][0], "shape": list(t.shape),
                        "data_offsets": [off, off + len(raw)]}
        blobs.append(raw)
        off += len(raw)
    h = json.dumps(header, separators=(",", ":")).encode("utf-8")
    h += b" " * (-len(h) % 8)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)
    os.replace(tmp, path)


def metadata_for(model: CodeVAE, avg_depth: float = 2.0, reproj_avg_px: float = 1.0,
                 input_fill: str = "linear") -> Dict[str, str]:
    md = {
        "codemapping.version": "1",
        "codemapping.arch": json.dumps(model.arch),
        "avg_depth": repr(float(avg_depth)),
        "code_size": str(model.code_size),
        "input_width": str(model.width),
        "input_height": str(model.height),
        "reproj_avg_px": repr(float(reproj_avg_px)),
    }
    if input_fill not in ("linear", "edge_aware"):
        raise ValueError(f"input fill {input_fill!r} is not 'linear' or 'edge_aware'")
    if input_fill != "linear":
        # The runtime reads linear when the key is absent, so linear-fill weights keep their bytes.
        md["input_fill"] = input_fill
    return md


def export(model: CodeVAE, path: str, avg_depth: float = 2.0, height: Optional[int] = None,
           width: Optional[int] = None, extra_tensors: Optional[Dict[str, torch.Tensor]] = None,
           dtype: torch.dtype = torch.float32, reproj_avg_px: float = 1.0,
           input_fill: str = "linear") -> Dict[str, str]:
    """Writes the runtime tensors (every state_dict entry except "vae.*") in `dtype`, the extra tensors
    (e.g. "fixture.*") as given, and the metadata. height/width, when given, must match the model's
    arch (the code_fc size depends on them). Returns the metadata."""
    if height is not None and height != model.height or width is not None and width != model.width:
        raise ValueError(f"model is {model.width}x{model.height}, asked for {width}x{height}")
    if model.code_size != CODE_SIZE:
        raise ValueError(f"code size {model.code_size} != {CODE_SIZE}")
    sd = model.runtime_state_dict()
    want = {n[k] for n in model.nodes for k in ("weight", "bias") if k in n}
    if set(sd) != want:
        raise ValueError(f"state_dict keys differ from the arch's tensor names: {sorted(set(sd) ^ want)}")
    tensors = {k: v.detach().to(dtype) for k, v in sd.items()}
    for k, v in (extra_tensors or {}).items():
        if k in tensors:
            raise ValueError(f"extra tensor {k} clashes with a weight")
        tensors[k] = v.detach()
    md = metadata_for(model, avg_depth, reproj_avg_px, input_fill)
    save_safetensors(path, tensors, md)
    return md


def load_checkpoint(path: str, height: int, width: int) -> CodeVAE:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    arch = ck.get("arch") if isinstance(ck, dict) else None
    sd = ck
    if isinstance(ck, dict):
        for key in ("model", "state_dict", "model_state_dict"):
            if key in ck and isinstance(ck[key], dict):
                sd = ck[key]
                break
    model = CodeVAE(height, width, arch=arch, with_vae=any(k.startswith("vae.") for k in sd))
    missing, unexpected = model.load_state_dict(sd, strict=False)
    missing = [k for k in missing if not k.startswith("vae.")]
    if missing or unexpected:
        raise ValueError(f"checkpoint does not fit the arch: missing {missing}, unexpected {unexpected}")
    return model


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", help="torch checkpoint (state_dict, or dict with 'model'/'state_dict'"
                                         " and optionally 'arch'); omitted: random init with --seed")
    ap.add_argument("--out", required=True)
    ap.add_argument("--f16", action="store_true", help="store the weights as float16")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--avg-depth", type=float, default=2.0)
    ap.add_argument("--reproj-avg-px", type=float, default=1.0)
    ap.add_argument("--input-fill", choices=("linear", "edge_aware"), default="linear",
                    help="the interpolation channel's fill the network was trained on (its shards' input_fill)")
    a = ap.parse_args()
    if a.checkpoint:
        model = load_checkpoint(a.checkpoint, a.height, a.width)
    else:
        torch.manual_seed(a.seed)
        model = CodeVAE(a.height, a.width, with_vae=False)
        init_weights(model, bias_std=0.1)
    export(model, a.out, avg_depth=a.avg_depth, extra_tensors=None,
           dtype=torch.float16 if a.f16 else torch.float32, reproj_avg_px=a.reproj_avg_px, input_fill=a.input_fill)
    n = sum(v.numel() for v in model.runtime_state_dict().values())
    print(f"wrote {a.out}: {n} parameters, {os.path.getsize(a.out)} bytes, "
          f"{model.width}x{model.height}, {'f16' if a.f16 else 'f32'}")


if __name__ == "__main__":
    main()
