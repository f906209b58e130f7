"""Independent references from PyPI for the Fast-WAM port's parity tests:
diffusers' WanTransformer3DModel (the Wan2.2-TI2V-5B DiT) for the video
expert.

The module is built at a tiny configuration, every parameter is
re-randomized so that a porting bug moves the output (weights
N(0, 1/fan_in), biases N(0, 0.1^2), norm scales 1 + N(0, 0.1^2), modulation
tables N(0, 0.3^2)), and its state dict is written under the original Wan
key names that Fast-WAM checkpoints use (`blocks.{i}.self_attn.q`, ...; the
renaming is below), with the inputs and diffusers' output.

Usage: python diffusers_reference.py video_dit OUT_DIR
"""

import json
import os
import sys

import torch
from safetensors.torch import save_file

torch.manual_seed(7)
torch.set_num_threads(1)


def rerandomize(module):
    for name, p in module.named_parameters():
        leaf = name.rsplit(".", 1)[-1]
        with torch.no_grad():
            if "scale_shift_table" in name:
                p.copy_(0.3 * torch.randn_like(p))
            elif p.dim() == 1 and ("norm" in name or leaf == "gamma"):
                p.copy_(1.0 + 0.1 * torch.randn_like(p))
            elif leaf == "gamma":
                p.copy_(1.0 + 0.1 * torch.randn_like(p))
            elif leaf == "bias":
                p.copy_(0.1 * torch.randn_like(p))
            else:
                fan_in = p[0].numel() if p.dim() > 1 else p.numel()
                p.copy_(torch.randn_like(p) / fan_in**0.5)


# diffusers name -> Wan (Fast-WAM checkpoint) name, for the video DiT.
DIT_RENAMES = [
    ("condition_embedder.text_embedder.linear_1.", "text_embedding.0."),
    ("condition_embedder.text_embedder.linear_2.", "text_embedding.2."),
    ("condition_embedder.time_embedder.linear_1.", "time_embedding.0."),
    ("condition_embedder.time_embedder.linear_2.", "time_embedding.2."),
    ("condition_embedder.time_proj.", "time_projection.1."),
    (".attn1.to_out.0.", ".self_attn.o."),
    (".attn2.to_out.0.", ".cross_attn.o."),
    (".attn1.to_", ".self_attn."),
    (".attn2.to_", ".cross_attn."),
    (".attn1.norm_", ".self_attn.norm_"),
    (".attn2.norm_", ".cross_attn.norm_"),
    (".norm2.", ".norm3."),
    (".ffn.net.0.proj.", ".ffn.0."),
    (".ffn.net.2.", ".ffn.2."),
    (".scale_shift_table", ".modulation"),
    ("proj_out.", "head.head."),
]


def wan_name(name):
    if name == "scale_shift_table":
        return "head.modulation"
    for a, b in DIT_RENAMES:
        name = name.replace(a, b)
    return name


def video_dit(out):
    from diffusers import WanTransformer3DModel

    cfg = dict(
        patch_size=(1, 2, 2),
        num_attention_heads=2,
        attention_head_dim=24,
        in_channels=16,
        out_channels=16,
        text_dim=40,
        freq_dim=16,
        ffn_dim=96,
        num_layers=2,
        cross_attn_norm=True,
        qk_norm="rms_norm_across_heads",
        eps=1e-6,
    )
    m = WanTransformer3DModel(**cfg).eval()
    rerandomize(m)
    b, f, h, w = 2, 3, 4, 6
    latents = torch.randn(b, cfg["in_channels"], f, h, w)
    seq = f * (h // 2) * (w // 2)
    # Per-token timesteps (the Wan2.2 TI2V convention): frame 0 clean, the
    # rest at a different step per sample.
    token_t = torch.empty(b, seq)
    token_t[0], token_t[1] = 880.0, 360.0
    token_t[:, : (h // 2) * (w // 2)] = 0.0
    ctx = torch.randn(b, 7, cfg["text_dim"])
    with torch.no_grad():
        velocity = m(latents, token_t, ctx, return_dict=False)[0]
    weights = {wan_name(k): v.contiguous() for k, v in m.state_dict().items()}
    save_file(weights, os.path.join(out, "video_dit.safetensors"))
    save_file(
        {"latents": latents, "token_timesteps": token_t, "context": ctx, "velocity": velocity.contiguous()},
        os.path.join(out, "video_dit_case.safetensors"),
    )
    config = {
        "in_dim": cfg["in_channels"],
        "out_dim": cfg["out_channels"],
        "hidden_dim": cfg["num_attention_heads"] * cfg["attention_head_dim"],
        "ffn_dim": cfg["ffn_dim"],
        "freq_dim": cfg["freq_dim"],
        "num_heads": cfg["num_attention_heads"],
        "attn_head_dim": cfg["attention_head_dim"],
        "num_layers": cfg["num_layers"],
        "patch_size": list(cfg["patch_size"]),
        "eps": cfg["eps"],
    }
    with open(os.path.join(out, "video_dit.json"), "w") as fh:
        json.dump({"video_dit": config, "text_dim": cfg["text_dim"]}, fh)


if __name__ == "__main__":
    what, out = sys.argv[1], sys.argv[2]
    os.makedirs(out, exist_ok=True)
    {"video_dit": video_dit}[what](out)
