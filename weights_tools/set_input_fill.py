"""Writes a copy of a runtime weights file whose metadata names the interpolation channel's fill
(`input_fill`: linear, the runtime's reading when absent, or edge_aware), tensors byte for byte the same.

    weights_tools/.venv/bin/python weights_tools/set_input_fill.py IN.safetensors OUT.safetensors edge_aware

Use it for weights whose input fill was chosen by evaluation rather than by their training shards
(weights_tools/MODEL_CARD.md, "Session 17"); train.py --ship writes the shards' fill itself."""
import json
import os
import struct
import sys


def main():
    if len(sys.argv) != 4 or sys.argv[3] not in ("linear", "edge_aware"):
        raise SystemExit(__doc__)
    src, dst, fill = sys.argv[1:]
    with open(src, "rb") as f:
        raw = f.read()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n])
    meta = header.setdefault("__metadata__", {})
    if fill == "linear":
        meta.pop("input_fill", None)
    else:
        meta["input_fill"] = fill
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the data stays 8-byte aligned
    tmp = dst + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(text)) + text + raw[8 + n:])
    os.replace(tmp, dst)
    print(f"{dst}: input_fill = {fill}")


if __name__ == "__main__":
    main()
