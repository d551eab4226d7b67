"""The code-0 prediction's signed depth error by ground-truth depth band, against its own fill input,
on one shard folder (MODEL_CARD.md, session 19). Analysis only; needs torch.

    weights_tools/.venv/bin/python weights_tools/depth_bias.py CHECKPOINT_OR_SAFETENSORS SHARD_FOLDER

Per band (near < 1.5 m, mid 1.5-3 m, far > 3 m, eval's far threshold): the band's share of valid
pixels; the network's mean signed error (prediction - truth, m) and MAE; the same for the fill
channel; the network's MAE over the fill's; and the network's mean change of the fill in proximity
(p_net - p_fill; > 0 is nearer), so a correction of one sign at every depth shows."""
import sys

import numpy as np
import torch

from model import FILL_CHANNEL
from train import MemoryShards, depth_of_prox, load_weights_or_checkpoint

BANDS = (("near < 1.5 m", 0.0, 1.5), ("mid 1.5-3 m", 1.5, 3.0), ("far > 3 m", 3.0, float("inf")))


def main(weights: str, folder: str, avg_depth: float = 2.0):
    torch.set_num_threads(1)
    model = load_weights_or_checkpoint(weights)
    val = MemoryShards(folder, avg_depth, 1.0)
    # per band: pixels, net signed, net abs, fill signed, fill abs, proximity change
    sums = np.zeros((len(BANDS), 6))
    with torch.no_grad():
        for i in range(0, len(val), 8):
            inp, depth = val.batch(np.arange(i, min(i + 8, len(val))))
            env = model.features(inp)
            prox = model.decode(env, inp.new_zeros(inp.shape[0], model.code_size))[0]
            fill_p = inp[:, FILL_CHANNEL:FILL_CHANNEL + 1]
            net, fill = depth_of_prox(prox, avg_depth), depth_of_prox(fill_p, avg_depth)
            for b, (_, lo, hi) in enumerate(BANDS):
                sel = ((depth > lo) & (depth <= hi)).to(torch.float64)
                sums[b] += [float(sel.sum()), float(((net - depth) * sel).sum()), float(((net - depth).abs() * sel).sum()),
                            float(((fill - depth) * sel).sum()), float(((fill - depth).abs() * sel).sum()),
                            float(((prox - fill_p) * sel).sum())]
    total = sums[:, 0].sum()
    print("band          share  net_bias  net_mae  fill_bias  fill_mae  net/fill  mean_dp")
    for (name, _, _), s in zip(BANDS, sums):
        n = max(s[0], 1.0)
        print(f"{name:13s} {s[0] / total:.3f}  {s[1] / n:+.4f}   {s[2] / n:.4f}   {s[3] / n:+.4f}    {s[4] / n:.4f}    "
              f"{s[2] / max(s[4], 1e-12):.3f}   {s[5] / n:+.5f}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2])
