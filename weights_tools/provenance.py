#!/usr/bin/env python3
"""Refuses training data that shares a source with the validation set or a held-out folder.

`codemapping make-training-data` writes `"provenance": {"source": "/abs/dataset", "derived_from":
[...]}` into each shard folder's index.json (src/data/provenance.rs). `derived_from` lists what the
dataset was made from: for a `codemapping synth` scene, the folders its textures were cropped from.
A training shard folder conflicts with a forbidden folder F (the validation shards' source, and every
`--holdout`) when its source or anything it was derived from is F, lies inside F, or contains F
(texture folders are searched recursively). Shard folders made before provenance was recorded cannot
be checked: they are reported, not refused.

Standard library only, so that CI runs it without torch (tests/synth.rs):

    python3 weights_tools/provenance.py --train DIR[:w[:n]] ... --val DIR [--holdout DATASET_DIR]...

exits 0 with a JSON summary, or 1 naming each conflict. train.py runs the same check before it loads.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import List, Optional, Tuple

INDEX_FILE = "index.json"


class LeakError(ValueError):
    """Training data shares a source with the validation set or a held-out folder."""


def shard_folders(folder: str, max_subfolders: int = 0) -> List[str]:
    """`folder` if it holds shards, else its subfolders sorted by name (the first `max_subfolders`
    when > 0): how train.py reads a folder of shard folders (e.g. one per synth scene)."""
    if not os.path.isdir(folder):
        raise SystemExit(f"{folder}: not a folder")
    if any(f.startswith("shard-") for f in os.listdir(folder)):
        return [folder]
    subs = sorted(d for d in os.listdir(folder) if os.path.isdir(os.path.join(folder, d)))
    if max_subfolders:
        subs = subs[:max_subfolders]
    if not subs:
        raise SystemExit(f"{folder}: neither shards nor folders of shards")
    return [os.path.join(folder, d) for d in subs]


def read_provenance(shard_folder: str) -> Optional[dict]:
    """The index's provenance ({"source", "derived_from"}), or None for shards made without one."""
    path = os.path.join(shard_folder, INDEX_FILE)
    try:
        with open(path) as f:
            index = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"{path}: cannot read the shard index: {e}")
    prov = index.get("provenance")
    if prov is None:
        return None
    if not isinstance(prov.get("source"), str) or not isinstance(prov.get("derived_from"), list):
        raise SystemExit(f"{path}: malformed provenance {prov!r}")
    return prov


def _overlaps(a: str, b: str) -> bool:
    a, b = os.path.realpath(a), os.path.realpath(b)
    return a == b or a.startswith(b.rstrip(os.sep) + os.sep) or b.startswith(a.rstrip(os.sep) + os.sep)


def check(train: List[Tuple[str, int]], val: str, holdouts: List[str] = ()) -> dict:
    """Raises LeakError naming every conflict; else returns a summary with the unchecked folders."""
    forbidden = [os.path.realpath(h) for h in holdouts]
    val_prov = read_provenance(val)
    if val_prov is not None:
        forbidden.append(val_prov["source"])
    conflicts, unchecked, checked = [], [], 0
    for folder, max_subfolders in train:
        for shard_folder in shard_folders(folder, max_subfolders):
            prov = read_provenance(shard_folder)
            if prov is None:
                unchecked.append(shard_folder)
                continue
            checked += 1
            used = [("made from", prov["source"])] + [("derived from", d) for d in prov["derived_from"]]
            for how, path in used:
                for f in forbidden:
                    if _overlaps(path, f):
                        conflicts.append(f"training shards {shard_folder} were {how} {path}, which overlaps "
                                         f"the held-out {f}")
    if conflicts:
        raise LeakError("training data shares a source with held-out data:\n  " + "\n  ".join(conflicts))
    return {"checked": checked, "unchecked": unchecked, "forbidden": forbidden,
            "validation_provenance": val_prov is not None}


def parse_train(spec: str) -> Tuple[str, float, int]:
    """train.py's `DIR[:weight[:max_subfolders]]` as (folder, weight (default 1), max_subfolders (0: all))."""
    folder, _, rest = spec.partition(":")
    w, _, subs = rest.partition(":")
    return folder, float(w) if w else 1.0, int(subs or 0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--train", action="append", required=True, help="DIR[:weight[:max_subfolders]], as train.py")
    ap.add_argument("--val", required=True, help="the validation shard folder")
    ap.add_argument("--holdout", action="append", default=[], help="a dataset folder no training data may come from")
    args = ap.parse_args(argv)
    try:
        summary = check([(folder, subs) for folder, _, subs in map(parse_train, args.train)], args.val, args.holdout)
    except LeakError as e:
        print(e, file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
