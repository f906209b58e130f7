"""The tiny family's perception, written from docs/model-format.md alone
("The forward pass, numerically" and the tensor tables), to check that the
specification is complete: pixels -> visual encoder -> latent tokens, the
task through the text encoder, the router's probabilities and the input
novelty. It reads no project code, only the model directory's files.

Usage: python from_docs.py MODEL_DIR CASE_JSON OUT_JSON
  CASE_JSON: {"task": str, "images": {camera: [h*w*3 ints, HWC]}}
  OUT_JSON:  {"text_prob", "visual_prob", "input_novelty"}
"""
import json
import math
import sys

import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from tokenizers import Tokenizer


def linear(w, x, name):
    return x @ w[f"{name}.weight"].T + w[f"{name}.bias"]


def layer_norm(w, x, name):
    # LayerNorm with weights: eps 1e-5.
    return F.layer_norm(x, x.shape[-1:], w[f"{name}.weight"], w[f"{name}.bias"], 1e-5)


def gelu(x):
    return F.gelu(x, approximate="tanh")


def attention(w, x, kv, name, heads, key_valid):
    q, k, v = linear(w, x, f"{name}.q"), linear(w, kv, f"{name}.k"), linear(w, kv, f"{name}.v")
    L, D = q.shape
    hd = D // heads
    split = lambda t: t.view(t.shape[0], heads, hd).transpose(0, 1)
    q, k, v = split(q), split(k), split(v)
    s = q @ k.transpose(-1, -2) / math.sqrt(hd)
    s = s.masked_fill(~key_valid.view(1, 1, -1), float("-inf"))
    y = torch.softmax(s, -1) @ v
    return linear(w, y.transpose(0, 1).reshape(L, D), f"{name}.out")


def transformer_block(w, x, name, heads, key_valid):
    x = x + attention(w, layer_norm(w, x, f"{name}.norm1"), layer_norm(w, x, f"{name}.norm1"), f"{name}.attn",
                      heads, key_valid)
    h = layer_norm(w, x, f"{name}.norm2")
    return x + linear(w, gelu(linear(w, h, f"{name}.mlp.fc1")), f"{name}.mlp.fc2")


def main(model_dir, case_path, out_path):
    cfg = json.load(open(f"{model_dir}/config.json"))
    w = {k: v.double() for k, v in load_file(f"{model_dir}/model.safetensors").items()}
    tok = Tokenizer.from_file(f"{model_dir}/tokenizer.json")
    case = json.load(open(case_path))
    obs = cfg["observation"]
    H, W = obs["image_height"], obs["image_width"]

    # Pixels: CHW, v / 127.5 - 1; the visual encoder per camera.
    tokens = []
    for cam in obs["cameras"]:
        px = torch.tensor(case["images"][cam], dtype=torch.float64).view(H, W, 3).permute(2, 0, 1)
        x = (px / 127.5 - 1.0).unsqueeze(0)
        for i in range(len(cfg["visual_encoder"]["stages"])):
            x = gelu(F.conv2d(x, w[f"visual_encoder.encoder.{i}.weight"], w[f"visual_encoder.encoder.{i}.bias"],
                              stride=2, padding=1))
        z = F.conv2d(x, w["visual_encoder.to_latent.weight"], w["visual_encoder.to_latent.bias"])
        tokens.append(z[0].flatten(1).T)  # [h*w, C], row-major cells
    z = torch.cat(tokens, 0)  # [N, C]

    # The task through the text encoder: [BOS, ids..., PAD...] of max_len.
    te = cfg["text_encoder"]
    voc = cfg["vocab"]
    bos, pad = tok.token_to_id(voc["bos_token"]), tok.token_to_id(voc["pad_token"])
    ids = tok.encode(case["task"], add_special_tokens=False).ids
    L = te["max_len"]
    row = [bos] + ids
    valid = torch.tensor([True] * len(row) + [False] * (L - len(row)))
    row = row + [pad] * (L - len(row))
    x = w["text_encoder.embed.weight"][torch.tensor(row)] + w["text_encoder.pos"][:L]
    for i in range(te["layers"]):
        x = transformer_block(w, x, f"text_encoder.blocks.{i}", te["heads"], valid)
    x = layer_norm(w, x, "text_encoder.norm")
    pooled_task = x[valid].mean(0)

    # The router on [mean of z ‖ pooled task ‖ pooled subtask (the task at step 0)].
    p = z.mean(0)
    c = torch.cat([p, pooled_task, pooled_task])
    h = gelu(linear(w, c, "router.fc1"))
    h = gelu(linear(w, h, "router.fc2"))
    probs = torch.sigmoid(linear(w, h, "router.out"))
    ref = cfg["router"]["input_reference"]
    mean = torch.tensor(ref["latent_mean"], dtype=torch.float64)
    std = torch.tensor(ref["latent_std"], dtype=torch.float64)
    novelty = torch.sqrt((((p - mean) / std) ** 2).mean()) / ref["novelty_p99"]
    json.dump({
        "text_prob": probs[0].item(),
        "visual_prob": probs[1].item(),
        "input_novelty": novelty.item(),
    }, open(out_path, "w"))


if __name__ == "__main__":
    main(*sys.argv[1:4])
