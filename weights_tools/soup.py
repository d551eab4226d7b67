"""Writes the weighted mean of networks of one architecture (a "weight soup") as a new weights file.

    weights_tools/.venv/bin/python weights_tools/soup.py OUT A.safetensors[:w] B.safetensors[:w] ...

Every input must hold the same tensors with the same shapes and the same metadata (architecture,
input fill, scales): averaging is only meaningful for networks fine-tuned from one start point, and a
file whose metadata differs would be run with the wrong input. Weights default to equal shares and are
normalised to sum to 1. The output is float32 with the first input's metadata, written by
export.py's deterministic writer, metadata keys sorted (the same inputs give the same bytes).
"""
import sys

import numpy as np
import torch
from safetensors import safe_open

from export import save_safetensors


def parse(arg: str):
    path, sep, share = arg.rpartition(":")
    if not sep or not path.endswith(".safetensors"):
        return arg, 1.0
    try:
        return path, float(share)
    except ValueError:
        raise SystemExit(f"soup: the share in '{arg}' is not a number")


def main(argv):
    if len(argv) < 3:
        raise SystemExit(__doc__)
    out, inputs = argv[0], [parse(a) for a in argv[1:]]
    shares = np.array([w for _, w in inputs], dtype=np.float64)
    if (shares <= 0).any():
        raise SystemExit(f"soup: every share must be positive, got {shares.tolist()}")
    shares /= shares.sum()
    total, metadata, names = {}, None, None
    for (path, _), share in zip(inputs, shares):
        with safe_open(path, "np") as f:
            meta, keys = f.metadata(), sorted(f.keys())
            if metadata is None:
                metadata, names = meta, keys
            elif meta != metadata:
                differ = sorted(k for k in set(meta) | set(metadata) if meta.get(k) != metadata.get(k))
                raise SystemExit(f"soup: {path}'s metadata differs from {inputs[0][0]}'s in {differ}")
            elif keys != names:
                raise SystemExit(f"soup: {path} holds other tensors than {inputs[0][0]}")
            for k in keys:
                t = f.get_tensor(k).astype(np.float64)
                if k in total and total[k].shape != t.shape:
                    raise SystemExit(f"soup: {path}'s {k} has shape {t.shape}, not {total[k].shape}")
                total[k] = total.get(k, 0.0) + share * t
    # safetensors reads metadata back in no fixed order: sorted, the bytes do not depend on it.
    save_safetensors(out, {k: torch.from_numpy(v.astype(np.float32)) for k, v in total.items()}, dict(sorted(metadata.items())))
    print(f"soup: {out} = " + " + ".join(f"{s:.3f} x {p}" for (p, _), s in zip(inputs, shares)))


if __name__ == "__main__":
    main(sys.argv[1:])
