#!/usr/bin/env python3
"""Reader of the training shards written by `codemapping make-training-data` (src/data/shards.rs).

A shard folder holds `index.json` and `shard-00000.safetensors`, ... Each shard has the tensors
`input` [S,5,192,256] (F16 or F32: gray, sparse proximity, sparse error proximity, validity, interpolation
proximity),
`depth` [S,1,192,256] (metres, 0 = invalid), `mask` [S,1,192,256] U8 (depth > 0), `intrinsics` [S,4]
F32 (fx, fy, cx, cy at 256x192), `frame_index`, `sample_index`, `num_points` [S] I64 and `view` [S,4]
I64 (source rectangle x0, y0, width, height), and one metadata key `codemapping.shards`: JSON with
`version`, `dataset`, `sequence`, `noise`, `points_min`, `points_max`, `avg_depth`, `reproj_avg_px`,
`seed`, `width`, `height`, ...

    from shards import load_shards
    for inp, depth, mask in load_shards("/path/to/shards", avg_depth=2.0):   # numpy float32
        ...
    ds = ShardDataset("/path/to/shards", avg_depth=2.0)                        # torch Dataset
    loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True)

`avg_depth` / `reproj_avg_px` given to the reader must equal the shards' (the input channels encode
them), else ShardError. `python weights_tools/shards.py DIR [--avg-depth 2.0]` checks a folder and
prints a JSON summary.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, Iterator, List, Optional, Tuple

import numpy as np
from safetensors import safe_open

VERSION = 2
INPUT_CHANNELS = 5  # gray, sparse proximity, error proximity, validity, interpolation proximity
METADATA_KEY = "codemapping.shards"
INDEX_FILE = "index.json"
_REQUIRED = ("input", "depth", "mask")


class ShardError(ValueError):
    """A shard folder or file is missing, malformed, or does not match what the caller expects."""


def read_index(folder: str) -> dict:
    """The folder's index.json (checked: version, shard list)."""
    path = os.path.join(folder, INDEX_FILE)
    if not os.path.isfile(path):
        raise ShardError(f"{path}: no index.json (is {folder!r} a shard folder written by make-training-data?)")
    try:
        with open(path) as f:
            index = json.load(f)
    except json.JSONDecodeError as e:
        raise ShardError(f"{path}: not valid JSON: {e}") from e
    if index.get("version") != VERSION:
        raise ShardError(f"{path}: shard format version {index.get('version')!r}, this reader reads {VERSION}")
    shards = index.get("shards")
    if not isinstance(shards, list) or not shards:
        raise ShardError(f"{path}: no shards listed")
    for s in shards:
        if not isinstance(s, dict) or not isinstance(s.get("file"), str) or not isinstance(s.get("samples"), int):
            raise ShardError(f"{path}: malformed shard entry {s!r}")
    return index


def check_metadata(meta: dict, where: str, avg_depth: Optional[float] = None,
                   reproj_avg_px: Optional[float] = None, width: Optional[int] = None,
                   height: Optional[int] = None) -> None:
    """Raises ShardError unless `meta` is a version-2 description matching the given constants."""
    if meta.get("version") != VERSION:
        raise ShardError(f"{where}: shard format version {meta.get('version')!r}, this reader reads {VERSION}")
    for key in ("avg_depth", "reproj_avg_px", "width", "height", "noise", "dataset"):
        if key not in meta:
            raise ShardError(f"{where}: metadata lacks {key!r}")
    for key, want in (("avg_depth", avg_depth), ("reproj_avg_px", reproj_avg_px)):
        if want is not None and abs(float(meta[key]) - float(want)) > 1e-6 * max(1.0, abs(float(want))):
            raise ShardError(f"{where}: shards were made with {key} = {meta[key]}, but {want} was asked for "
                             f"(the network's metadata must match; regenerate the shards or change the model)")
    for key, want in (("width", width), ("height", height)):
        if want is not None and int(meta[key]) != int(want):
            raise ShardError(f"{where}: shards are {meta['width']}x{meta['height']}, {key} {want} was asked for")


def _shard_metadata(path: str, handle) -> dict:
    raw = (handle.metadata() or {}).get(METADATA_KEY)
    if raw is None:
        raise ShardError(f"{path}: no {METADATA_KEY!r} metadata (not a training shard)")
    try:
        return json.loads(raw)
    except json.JSONDecodeError as e:
        raise ShardError(f"{path}: {METADATA_KEY!r} metadata is not valid JSON: {e}") from e


def read_shard(path: str, **expect) -> Tuple[Dict[str, np.ndarray], dict]:
    """All tensors of one shard as numpy arrays (stored dtypes) and its metadata, checked against
    `expect` (avg_depth, reproj_avg_px, width, height)."""
    if not os.path.isfile(path):
        raise ShardError(f"{path}: shard file not found")
    try:
        with safe_open(path, "np") as f:
            meta = _shard_metadata(path, f)
            check_metadata(meta, path, **expect)
            names = set(f.keys())
            missing = [n for n in _REQUIRED if n not in names]
            if missing:
                raise ShardError(f"{path}: missing tensors {missing}")
            arrays = {n: f.get_tensor(n) for n in sorted(names)}
    except ShardError:
        raise
    except Exception as e:  # safetensors raises its own error types for truncated/corrupt files
        raise ShardError(f"{path}: cannot read: {e}") from e
    h, w = int(meta["height"]), int(meta["width"])
    s = arrays["input"].shape[0]
    for name, c in (("input", INPUT_CHANNELS), ("depth", 1), ("mask", 1)):
        if arrays[name].shape != (s, c, h, w):
            raise ShardError(f"{path}: {name} has shape {arrays[name].shape}, expected {(s, c, h, w)}")
    return arrays, meta


class ShardSet:
    """A checked shard folder: metadata, per-shard sample counts, total length."""

    def __init__(self, folder: str, avg_depth: Optional[float] = None, reproj_avg_px: Optional[float] = None,
                 width: Optional[int] = None, height: Optional[int] = None):
        self.folder = folder
        self.index = read_index(folder)
        self.expect = dict(avg_depth=avg_depth, reproj_avg_px=reproj_avg_px, width=width, height=height)
        self.metadata = self.index.get("metadata") or {}
        check_metadata(self.metadata, os.path.join(folder, INDEX_FILE), **self.expect)
        self.files: List[str] = [os.path.join(folder, s["file"]) for s in self.index["shards"]]
        self.counts: List[int] = [int(s["samples"]) for s in self.index["shards"]]
        for p in self.files:
            if not os.path.isfile(p):
                raise ShardError(f"{p}: listed in {INDEX_FILE} but missing")
        self.offsets = np.cumsum([0] + self.counts)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def read(self, i: int) -> Dict[str, np.ndarray]:
        arrays, meta = read_shard(self.files[i], **self.expect)
        if meta != self.metadata:
            raise ShardError(f"{self.files[i]}: metadata differs from {INDEX_FILE}'s (shards of different runs mixed?)")
        if arrays["input"].shape[0] != self.counts[i]:
            raise ShardError(f"{self.files[i]}: {arrays['input'].shape[0]} samples, {INDEX_FILE} says {self.counts[i]}")
        return arrays


def sample_of(arrays: Dict[str, np.ndarray], j: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(input [5,H,W], depth [1,H,W], mask [1,H,W]) of row j, all float32."""
    return (arrays["input"][j].astype(np.float32), arrays["depth"][j].astype(np.float32),
            arrays["mask"][j].astype(np.float32))


def load_shards(folder: str, avg_depth: Optional[float] = None, reproj_avg_px: Optional[float] = None,
                width: Optional[int] = None, height: Optional[int] = None
                ) -> Iterator[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Iterates over all samples in order: (input float32 [5,H,W], depth float32 [1,H,W] in metres,
    mask float32 [1,H,W] in {0, 1}). Reads one shard at a time. Checks are done before the first
    sample is produced (folder, index) and per shard (metadata, shapes)."""
    shards = ShardSet(folder, avg_depth, reproj_avg_px, width, height)

    def gen():
        for i in range(len(shards.files)):
            arrays = shards.read(i)
            for j in range(arrays["input"].shape[0]):
                yield sample_of(arrays, j)

    return gen()


def depth_to_proximity(depth: np.ndarray, mask: np.ndarray, avg_depth: float) -> np.ndarray:
    """Ground-truth proximity a / (d + a), 0 where mask is 0 (what model.loss takes as prox_gt)."""
    return np.where(mask > 0, avg_depth / (depth + avg_depth), 0.0).astype(np.float32)


try:
    import torch
    from torch.utils.data import Dataset as _TorchDataset
except ImportError:  # torch is optional for reading
    torch = None
    _TorchDataset = object


class ShardDataset(_TorchDataset):
    """torch Dataset over a shard folder: item i -> (input [5,H,W], depth [1,H,W], mask [1,H,W]) float32
    tensors. Keeps the last-read shard in memory (shuffled access reads shards repeatedly; for large
    folders shuffle shard order and rows within a shard instead, e.g. with `shard_order_sampler`)."""

    def __init__(self, folder: str, avg_depth: Optional[float] = None, reproj_avg_px: Optional[float] = None,
                 width: Optional[int] = None, height: Optional[int] = None):
        if torch is None:
            raise ImportError("ShardDataset needs torch; use load_shards for numpy")
        self.shards = ShardSet(folder, avg_depth, reproj_avg_px, width, height)
        self.metadata = self.shards.metadata
        self._cached: Tuple[int, Optional[Dict[str, np.ndarray]]] = (-1, None)

    def __len__(self) -> int:
        return len(self.shards)

    def locate(self, i: int) -> Tuple[int, int]:
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} out of range (0..{len(self)})")
        s = int(np.searchsorted(self.shards.offsets, i, side="right") - 1)
        return s, i - int(self.shards.offsets[s])

    def __getitem__(self, i: int):
        s, j = self.locate(int(i))
        if self._cached[0] != s:
            self._cached = (s, self.shards.read(s))
        return tuple(torch.from_numpy(a) for a in sample_of(self._cached[1], j))


def shard_order_sampler(dataset: "ShardDataset", seed: int = 0):
    """Indices shuffled shard by shard (random shard order, random rows within each): each shard is
    read once per epoch. Pass as `sampler=` to a DataLoader (num_workers=0 or 1)."""
    rng = np.random.default_rng(seed)
    order = []
    for s in rng.permutation(len(dataset.shards.counts)):
        base = int(dataset.shards.offsets[s])
        order.extend((base + rng.permutation(dataset.shards.counts[s])).tolist())
    return order


def summarise(folder: str, **expect) -> dict:
    """Reads every shard and returns counts and value statistics (the command-line check)."""
    shards = ShardSet(folder, **expect)
    n = 0
    valid = 0
    pixels = 0
    points = []
    dmin, dmax = np.inf, 0.0
    gray_sum = 0.0
    for i in range(len(shards.files)):
        a = shards.read(i)
        inp, depth, mask = a["input"].astype(np.float32), a["depth"].astype(np.float32), a["mask"]
        if not np.all(np.isfinite(inp)) or not np.all(np.isfinite(depth)):
            raise ShardError(f"{shards.files[i]}: non-finite values")
        if not np.array_equal(mask.astype(bool), depth > 0):
            raise ShardError(f"{shards.files[i]}: mask differs from depth > 0")
        n += inp.shape[0]
        valid += int(mask.sum())
        pixels += mask.size
        points.extend((inp[:, 3] > 0).reshape(inp.shape[0], -1).sum(axis=1).tolist())
        if (depth > 0).any():
            dmin = min(dmin, float(depth[depth > 0].min()))
            dmax = max(dmax, float(depth.max()))
        gray_sum += float(inp[:, 0].mean()) * inp.shape[0]
    if n != len(shards):
        raise ShardError(f"{folder}: {n} samples read, index says {len(shards)}")
    return {
        "folder": folder, "shards": len(shards.files), "samples": n,
        "bytes": sum(os.path.getsize(p) for p in shards.files),
        "metadata": shards.metadata,
        "valid_depth_fraction": valid / max(pixels, 1),
        "depth_range_m": [dmin, dmax],
        "pixels_with_points": {"mean": float(np.mean(points)), "min": int(np.min(points)), "max": int(np.max(points))},
        "gray_mean": gray_sum / max(n, 1),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder")
    ap.add_argument("--avg-depth", type=float, default=None)
    ap.add_argument("--reproj-avg-px", type=float, default=None)
    args = ap.parse_args(argv)
    try:
        print(json.dumps(summarise(args.folder, avg_depth=args.avg_depth, reproj_avg_px=args.reproj_avg_px), indent=2))
    except ShardError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
