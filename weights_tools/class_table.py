#!/usr/bin/env python3
"""Markdown table of the error anatomy in `codemapping eval --json` output files (standard library only).

For each file: per method, the overall MAE and the MAE of each pixel class (eval::classes), with its
ratio to `interp`'s MAE in the same class, and the classes' shares of pixels.
Usage: class_table.py EVAL.json [EVAL.json ...]
"""
import json
import sys

CLASSES = ["edge", "outside_hull", "far", "smooth"]
ORDER = ["sparse", "interp", "nearest", "linear_depth", "single_view", "no_rep_error", "single_view_keyframes", "full"]


def table(report):
    methods = report["methods"]
    interp = methods["interp"]
    names = [m for m in ORDER if m in methods and m not in ("sparse", "linear_inverse_depth")]
    lines = [
        f"{report['sequence']}: {report['frames']} frames, {report['points_source']}, {report['mean_points']:.0f} points per frame ({report['noise']})",
        "",
        "| method | MAE [m] | " + " | ".join(f"`{c}` [m] (x interp)" for c in CLASSES) + " |",
        "|---|---|" + "---|" * len(CLASSES),
    ]
    for name in names:
        m = methods[name]
        cells = []
        for c in CLASSES:
            mae, ref = m["classes"][c]["mae"], interp["classes"][c]["mae"]
            cells.append("-" if mae is None or not ref else f"{mae:.4f} ({mae / ref:.3f})")
        lines.append(f"| `{name}` | {m['mae']:.4f} ({m['mae'] / interp['mae']:.3f}) | " + " | ".join(cells) + " |")
    classes = interp["classes"]
    total = sum(classes[c]["pixels"] for c in CLASSES)
    error = {c: (classes[c]["mae"] or 0.0) * classes[c]["covered_pixels"] for c in CLASSES}
    share = " | ".join(f"{100 * classes[c]['pixels'] / total:.1f}% / {100 * error[c] / sum(error.values()):.1f}%" for c in CLASSES)
    lines.append(f"| pixels / `interp`'s error | | {share} |")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for path in sys.argv[1:]:
        with open(path) as f:
            print(table(json.load(f)))
            print()
