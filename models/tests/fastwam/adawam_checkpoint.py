"""An AdaWAM checkpoint in the layout `adawam convert-fastwam
--text-reasoner` reads: the Fast-WAM release's `checkpoint.pt` with a
`router` entry (the Dynamic Router's state dict: `fc1`, `fc2`, `out`, each
`weight` and `bias`), for `models/tests/adawam_backbone.rs`.

The router's input is `z_dim + 2 * text_dim` wide (the pooled VAE latent,
then the pooled task and subtask embeddings). Its weights are drawn
N(0, 1/fan_in) with biases N(0, 0.5), so both probabilities move with the
inputs.

Usage: python adawam_checkpoint.py RELEASE_DIR HIDDEN
(writes RELEASE_DIR/adawam.pt)
"""
import math
import os
import sys

import torch


def main(rel, hidden):
    ck = torch.load(os.path.join(rel, "checkpoint.pt"), map_location="cpu", weights_only=True)
    text_dim = ck["mot"]["mixtures.action.text_embedding.0.weight"].shape[1]
    z_dim = 48
    g = torch.Generator().manual_seed(5)
    width = z_dim + 2 * text_dim
    router = {}
    for name, (fan_in, fan_out) in {"fc1": (width, hidden), "fc2": (hidden, hidden), "out": (hidden, 2)}.items():
        router[f"{name}.weight"] = (torch.randn(fan_out, fan_in, generator=g) / math.sqrt(fan_in)).to(torch.bfloat16)
        router[f"{name}.bias"] = (0.5 * torch.randn(fan_out, generator=g)).to(torch.bfloat16)
    ck["router"] = router
    torch.save(ck, os.path.join(rel, "adawam.pt"))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
