#!/usr/bin/env python3
"""CPU reference timings of the PyTorch twin, for comparison with `codemapping bench`.

    python weights_tools/bench_torch.py [tests/fixtures/net_full.safetensors] [--threads 2]

Builds the twin from the file's `codemapping.arch` metadata alone, loads its weights (ignoring
"fixture.*"), and times in float32 under torch.inference_mode():
  forward_ms   U-Net + decoder at 1x4xHxW (the file's input size), code 0: p0 and log b at all levels
  jacobian_ms  J = dp/dc at all levels from the features the forward already computed, by the faster of
               torch.func.jacfwd over the code and the 32-tangent batched JVP pass (the runtime's method);
               both are reported, and "jacobian_method" says which one jacobian_ms is
Median of 20 runs after 3 warm-ups. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from model import CodeVAE  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def load_twin(path: str):
    from safetensors import safe_open

    with safe_open(path, "pt") as f:
        md = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    arch = json.loads(md["codemapping.arch"])
    model = CodeVAE(arch=arch, with_vae=False)
    model.load_state_dict({k: v.float() for k, v in tensors.items() if not k.startswith("fixture.")},
                          strict=True)
    model.eval()
    return model, tensors, md


def timeit(fn, warmup: int = 3, runs: int = 20) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("weights", nargs="?",
                    default=os.path.join(os.path.dirname(HERE), "tests", "fixtures", "net_full.safetensors"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model, tensors, md = load_twin(a.weights)
    h, w, c = model.height, model.width, model.arch["input"]["channels"]
    inp = tensors.get("fixture.input")
    if inp is None or tuple(inp.shape) != (1, c, h, w):
        g = torch.Generator().manual_seed(0)
        inp = torch.rand(1, c, h, w, generator=g)
    inp = inp.float().contiguous()
    code = torch.zeros(1, model.code_size)

    with torch.inference_mode():
        forward_ms = timeit(lambda: model(inp, code), a.warmup, a.runs)
        env = model.features(inp)
        tangents_ms = timeit(lambda: model.jacobian_tangents(env), a.warmup, a.runs)
        j_t = model.jacobian_tangents(env)
        jacfwd_ms = timeit(lambda: model.decode_jacobian(inp, env), a.warmup, a.runs)
        j_f = model.decode_jacobian(inp, env)
    agree = max((x - y).abs().max().item() for x, y in zip(j_t, j_f))
    method = "tangents" if tangents_ms <= jacfwd_ms else "jacfwd"
    print(json.dumps({
        "forward_ms": round(forward_ms, 3),
        "jacobian_ms": round(min(tangents_ms, jacfwd_ms), 3),
        "jacobian_method": method,
        "jacobian_ms_tangents": round(tangents_ms, 3),
        "jacobian_ms_jacfwd": round(jacfwd_ms, 3),
        "jacobian_methods_max_abs_diff": agree,
        "input": f"1x{c}x{h}x{w}",
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "weights": os.path.basename(a.weights),
    }))


if __name__ == "__main__":
    main()
