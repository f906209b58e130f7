"""Independent references from PyPI for the Fast-WAM port's parity tests:
diffusers' WanTransformer3DModel (the Wan2.2-TI2V-5B DiT) for the video
expert, diffusers' AutoencoderKLWan (Wan2.2 configuration) for the VAE
encoder, transformers' UMT5EncoderModel for the text encoder, and a
transformers fast tokenizer for the prompt tokenization.

Each module is built at a tiny configuration, every parameter is
re-randomized so that a porting bug moves the output (weights
N(0, 1/fan_in), biases N(0, 0.1^2), norm scales 1 + N(0, 0.1^2), modulation
tables N(0, 0.3^2)), and its state dict is written under the original Wan
key names that Fast-WAM checkpoints use (`blocks.{i}.self_attn.q`, ...; the
renaming is below), with the inputs and diffusers' output.

Usage: python pypi_reference.py video_dit|vae|umt5 OUT_DIR
"""

import json
import os
import re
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


# transformers name -> Wan name, for the umT5 encoder.
T5_RENAMES = [
    ("encoder.embed_tokens.", "token_embedding."),
    ("encoder.block.", "blocks."),
    (".layer.0.SelfAttention.relative_attention_bias.", ".pos_embedding.embedding."),
    (".layer.0.SelfAttention.", ".attn."),
    (".layer.0.layer_norm.", ".norm1."),
    (".layer.1.DenseReluDense.wi_0.", ".ffn.gate.0."),
    (".layer.1.DenseReluDense.wi_1.", ".ffn.fc1."),
    (".layer.1.DenseReluDense.wo.", ".ffn.fc2."),
    (".layer.1.layer_norm.", ".norm2."),
    ("encoder.final_layer_norm.", "norm."),
]


def t5_name(name):
    for a, b in T5_RENAMES:
        name = name.replace(a, b)
    return name


def tiny_tokenizer(path):
    """A small Unigram tokenizer in umT5's form: Metaspace pre-tokenizer,
    `</s>` appended, `<pad>` = 0."""
    from tokenizers import Tokenizer, models, pre_tokenizers, processors

    words = "a video recorded from robot's point of view executing the following instruction: " \
            "put pick place open close drawer bowl in on red cube basket plate".split()
    pieces = [("<pad>", 0.0), ("</s>", 0.0), ("<unk>", 0.0)]
    pieces += [("\u2581" + w, -1.0 - 0.01 * i) for i, w in enumerate(dict.fromkeys(words))]
    pieces += [(ch, -8.0) for ch in "\u2581abcdefghijklmnopqrstuvwxyz':&<>"]
    tok = Tokenizer(models.Unigram(pieces, unk_id=2, byte_fallback=False))
    tok.pre_tokenizer = pre_tokenizers.Metaspace()
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    tok.save(path)
    return tok


PROMPTS = [
    "put the red cube in the basket",
    "open the drawer",
    "pick the bowl and place it on the plate, then close the drawer and put the cube in the basket",
]


def umt5(out):
    from transformers import PreTrainedTokenizerFast, UMT5Config, UMT5EncoderModel

    max_len = 16
    tok = tiny_tokenizer(os.path.join(out, "tokenizer.json"))
    hf_tok = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")
    enc = hf_tok(PROMPTS, padding="max_length", truncation=True, max_length=max_len,
                 add_special_tokens=True, return_tensors="pt")
    cfg = UMT5Config(vocab_size=tok.get_vocab_size(), d_model=32, d_kv=8, d_ff=48, num_layers=2,
                     num_heads=4, relative_attention_num_buckets=32, relative_attention_max_distance=128,
                     feed_forward_proj="gated-gelu", dropout_rate=0.0)
    m = UMT5EncoderModel(cfg).eval()
    rerandomize(m)
    with torch.no_grad():
        hidden = m(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"]).last_hidden_state
    # Fast-WAM's encode_prompt zeroes the outputs past each prompt's length.
    hidden = hidden * enc["attention_mask"].unsqueeze(-1)
    weights = {t5_name(k): v.contiguous() for k, v in m.state_dict().items() if k != "shared.weight"}
    save_file(weights, os.path.join(out, "umt5.safetensors"))
    save_file({"ids": enc["input_ids"].contiguous(), "mask": enc["attention_mask"].contiguous(),
               "hidden": hidden.contiguous()}, os.path.join(out, "umt5_case.safetensors"))
    config = {"vocab": cfg.vocab_size, "dim": cfg.d_model, "dim_attn": cfg.d_kv * cfg.num_heads,
              "dim_ffn": cfg.d_ff, "num_heads": cfg.num_heads, "num_layers": cfg.num_layers,
              "num_buckets": 32, "max_distance": 128, "max_len": max_len}
    with open(os.path.join(out, "umt5.json"), "w") as fh:
        json.dump({"text_encoder": config, "prompts": PROMPTS}, fh)


def vae_decoder_name(name, res_blocks):
    """diffusers AutoencoderKLWan decoder name -> Wan2.2_VAE name."""
    if name.startswith("post_quant_conv."):
        return name.replace("post_quant_conv.", "conv2.")
    resnet = [(".norm1.", ".residual.0."), (".conv1.", ".residual.2."), (".norm2.", ".residual.3."),
              (".conv2.", ".residual.6."), (".conv_shortcut.", ".shortcut.")]
    m = re.match(r"decoder\.up_blocks\.(\d+)\.resnets\.(\d+)\.(.*)", name)
    if m:
        rest = "." + m.group(3)
        for a, b in resnet:
            rest = rest.replace(a, b)
        return f"decoder.upsamples.{m.group(1)}.upsamples.{m.group(2)}{rest}"
    m = re.match(r"decoder\.up_blocks\.(\d+)\.upsampler\.(.*)", name)
    if m:
        return f"decoder.upsamples.{m.group(1)}.upsamples.{res_blocks + 1}.{m.group(2)}"
    m = re.match(r"decoder\.mid_block\.resnets\.(\d)\.(.*)", name)
    if m:
        rest = "." + m.group(2)
        for a, b in resnet:
            rest = rest.replace(a, b)
        return f"decoder.middle.{0 if m.group(1) == '0' else 2}{rest}"
    name = name.replace("decoder.mid_block.attentions.0.", "decoder.middle.1.")
    name = name.replace("decoder.conv_in.", "decoder.conv1.")
    name = name.replace("decoder.norm_out.", "decoder.head.0.").replace("decoder.conv_out.", "decoder.head.2.")
    return name


def vae_name(name, res_blocks):
    """diffusers AutoencoderKLWan name -> Wan2.2_VAE name."""
    if name.startswith("decoder.") or name.startswith("post_quant_conv."):
        return vae_decoder_name(name, res_blocks)
    resnet = [(".norm1.", ".residual.0."), (".conv1.", ".residual.2."), (".norm2.", ".residual.3."),
              (".conv2.", ".residual.6."), (".conv_shortcut.", ".shortcut.")]
    if name.startswith("quant_conv."):
        return name.replace("quant_conv.", "conv1.")
    if not name.startswith("encoder."):
        return None
    name = name.replace("encoder.conv_in.", "encoder.conv1.")
    name = name.replace("encoder.norm_out.", "encoder.head.0.").replace("encoder.conv_out.", "encoder.head.2.")
    name = re.sub(r"encoder\.down_blocks\.(\d+)\.resnets\.(\d+)\.", r"encoder.downsamples.\1.downsamples.\2.", name)
    name = re.sub(r"encoder\.down_blocks\.(\d+)\.downsampler\.", rf"encoder.downsamples.\1.downsamples.{res_blocks}.", name)
    name = name.replace("encoder.mid_block.resnets.0.", "encoder.middle.0.")
    name = name.replace("encoder.mid_block.attentions.0.", "encoder.middle.1.")
    name = name.replace("encoder.mid_block.resnets.1.", "encoder.middle.2.")
    if ".middle.1." not in name and ".head." not in name and "resample" not in name and "time_conv" not in name:
        for a, b in resnet:
            name = name.replace(a, b) if not name.startswith("encoder.conv1.") else name
    return name


def vae(out):
    from diffusers import AutoencoderKLWan

    z = 8
    cfg = dict(base_dim=16, decoder_base_dim=16, z_dim=z, dim_mult=[1, 2, 4, 4], num_res_blocks=2,
               temperal_downsample=[False, True, True], is_residual=True, in_channels=12, out_channels=12,
               patch_size=2, scale_factor_temporal=4, scale_factor_spatial=16,
               latents_mean=[0.0] * z, latents_std=[1.0] * z)
    m = AutoencoderKLWan(**cfg).eval()
    rerandomize(m)
    mean = (0.5 * torch.randn(z)).tolist()
    std = (0.5 + torch.rand(z)).tolist()
    pixels = torch.rand(2, 3, 1, 64, 96) * 2 - 1
    # Three latent frames to decode (the IDM dream's shape): 1 + 4 + 4 frames.
    dream = torch.randn(2, z, 3, 4, 6)
    mean_t, std_t = torch.tensor(mean).view(1, z, 1, 1, 1), torch.tensor(std).view(1, z, 1, 1, 1)
    with torch.no_grad():
        mu = m.encode(pixels).latent_dist.mean
        decoded = m.decode(dream * std_t + mean_t).sample
    scaled = (mu - mean_t) / std_t
    weights = {vae_name(k, cfg["num_res_blocks"]): v.contiguous() for k, v in m.state_dict().items()}
    save_file(weights, os.path.join(out, "vae.safetensors"))
    save_file({"pixels": pixels[:, :, 0].contiguous(), "latents": scaled.contiguous(),
               "dream": dream.contiguous(), "decoded": decoded.contiguous()},
              os.path.join(out, "vae_case.safetensors"))
    config = {"dim": cfg["base_dim"], "decoder_dim": cfg["decoder_base_dim"], "z_dim": z,
              "dim_mult": cfg["dim_mult"], "num_res_blocks": 2,
              "temporal_downsample": cfg["temperal_downsample"], "patch_size": 2,
              "latents_mean": mean, "latents_std": std}
    with open(os.path.join(out, "vae.json"), "w") as fh:
        json.dump({"vae": config}, fh)


if __name__ == "__main__":
    what, out = sys.argv[1], sys.argv[2]
    os.makedirs(out, exist_ok=True)
    {"video_dit": video_dit, "vae": vae, "umt5": umt5}[what](out)
