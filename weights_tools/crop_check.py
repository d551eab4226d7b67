"""Checks train.py --crop's forward: the twin on a window of a frame (CodeVAE.features(crop=...)) equals
the whole frame's forward cut to that window, away from the window's border (where the U-Net's zero
padding differs), and a wrong offset is caught. Run: weights_tools/.venv/bin/python weights_tools/crop_check.py"""
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from model import CodeVAE  # noqa: E402
from train import load_runtime_weights, safe_metadata  # noqa: E402

WEIGHTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "assets", "weights", "codemapping_v2.safetensors")
MARGIN = 24  # level-0 pixels left out at the window's border


def interior_error(model, inp, code, y0, x0, h, w, offset):
    whole = model.decode(model.features(inp), code)
    cut = model.decode(model.features(inp[..., y0:y0 + h, x0:x0 + w], crop=offset), code)
    worst = 0.0
    for level, (c, f) in enumerate(zip(cut, whole)):
        s, m = 2 ** level, MARGIN // 2 ** level
        ref = f[..., y0 // s:(y0 + h) // s, x0 // s:(x0 + w) // s]
        worst = max(worst, float((c - ref).abs()[..., m:-m, m:-m].max()))
    return worst


def main():
    torch.set_num_threads(1)
    model = CodeVAE(arch=json.loads(safe_metadata(WEIGHTS)["codemapping.arch"]), with_vae=False)
    load_runtime_weights(model, WEIGHTS)
    model.eval()
    g = torch.Generator().manual_seed(0)
    inp = torch.rand(1, 5, 192, 256, generator=g)
    code = torch.randn(1, 32, generator=g) * 3  # a large code, so that the code grid's placement shows
    with torch.no_grad():
        full = model.decode(model.features(inp, crop=(0, 0)), code)
        assert all(torch.equal(a, b) for a, b in zip(full, model.decode(model.features(inp), code))), "a whole-frame crop differs"
        right = interior_error(model, inp, code, 48, 64, 96, 128, (48, 64))
        wrong = interior_error(model, inp, code, 48, 64, 96, 128, (64, 80))
    print(f"interior max |difference| in proximity: right offset {right:.2e}, wrong offset {wrong:.2e}")
    assert right < 1e-3 and wrong > 3 * right, "the crop's forward does not match the whole frame's"
    print("ok")


if __name__ == "__main__":
    main()
