"""A tiny random Fast-WAM *release*, in the files and layouts the real one
ships, and the actions an upstream-style run computes from it, for
`models/tests/fastwam_parity.rs`.

Writes into OUT_DIR:
- `checkpoint.pt`: `torch.save({"mot", "proprio_encoder", "step", "torch_dtype"})`,
  bf16, the released checkpoint's nesting and key names;
- `dataset_stats.json`: `{"state": {"default": {global_*}}, "action": ...}`;
- `vae.pth`: a Wan2.2-VAE state dict (encoder and decoder, Wan key names);
- `t5.pth`: a umT5 encoder state dict (Wan key names);
- `tokenizer.json`: a small umT5-style tokenizer;
- `expected.safetensors`: for two LIBERO observations, the VAE latent, the
  text embedding, the normalized chunk and the robot actions, computed with
  diffusers' AutoencoderKLWan, transformers' UMT5EncoderModel and the
  spec-written mixture reference (`reference.py`) in float32 from the same
  bf16 weights, with Fast-WAM's noise convention (a CPU generator seeded 42
  at every call);
- `inputs.json`: the tasks, states and expected robot actions; the views
  are also `agentview{i}.png` and `wrist{i}.png`, and `input.*` in
  `expected.safetensors`.

Usage: python release.py OUT_DIR
"""

import json
import os
import sys

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import pypi_reference as P  # noqa: E402
import reference as R  # noqa: E402

WAN22_MEAN = [
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557, -0.1382, 0.0542, 0.2813, 0.0891,
    0.157, -0.0098, 0.0375, -0.1825, -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108, -0.2158, 0.2502,
    -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.123, -0.0313, -0.1649, 0.0117, 0.0723,
    -0.2839, -0.2083, -0.052, 0.3748, 0.0152, 0.1957, 0.1433, -0.2944, 0.3573, -0.0548, -0.1681, -0.0667,
]
WAN22_STD = [
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.499, 0.4818, 0.5013, 0.8158, 1.0344, 0.5894, 1.0901, 0.6885,
    0.6165, 0.8454, 0.4978, 0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659, 0.7069, 0.5338,
    0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093, 0.5709, 0.6065, 0.6415, 0.4944, 0.5726, 1.2042, 0.5458,
    1.6887, 0.3971, 1.06, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744,
]
TEMPLATE = "A video recorded from a robot's point of view executing the following instruction: {task}"
TASKS = ["put the red cube in the basket", "open the drawer"]
HORIZON = 32


def bf16(sd):
    return {k: v.to(torch.bfloat16) for k, v in sd.items()}


def f32(sd):
    return {k: v.float() for k, v in sd.items()}


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(99)
    # The experts: the spec reference's tiny config, at the VAE's 48 channels.
    R.V["in_dim"] = R.V["out_dim"] = 48
    R.CONFIG["action_horizon"] = HORIZON
    mot = R.make_weights()
    mot = bf16(mot)
    nested = {
        "mot": {k[len("mot."):]: v for k, v in mot.items() if k.startswith("mot.")},
        "proprio_encoder": {k[len("proprio_encoder."):]: v for k, v in mot.items() if k.startswith("proprio_encoder.")},
        "step": 12345,
        "torch_dtype": "torch.bfloat16",
    }
    torch.save(nested, os.path.join(out, "checkpoint.pt"))

    stats = {}
    for q, n in (("state", R.CONFIG["proprio_dim"]), ("action", R.A["action_dim"])):
        lo = -1.0 - torch.rand(n)
        hi = 1.0 + torch.rand(n)
        stats[q] = {"default": {"global_min": lo.tolist(), "global_max": hi.tolist(),
                                "global_mean": torch.zeros(n).tolist(), "global_std": torch.ones(n).tolist(),
                                "global_q01": lo.tolist(), "global_q99": hi.tolist()}}
    stats["num_episodes"], stats["num_transition"] = 10, 1000
    with open(os.path.join(out, "dataset_stats.json"), "w") as fh:
        json.dump(stats, fh)

    from diffusers import AutoencoderKLWan
    from transformers import PreTrainedTokenizerFast, UMT5Config, UMT5EncoderModel

    vae = AutoencoderKLWan(base_dim=16, decoder_base_dim=16, z_dim=48, dim_mult=[1, 2, 4, 4], num_res_blocks=2,
                           temperal_downsample=[False, True, True], is_residual=True, in_channels=12,
                           out_channels=12, patch_size=2, scale_factor_temporal=4, scale_factor_spatial=16).eval()
    P.rerandomize(vae)
    vae.to(torch.bfloat16).float()  # the weights the release holds, seen in float32
    # The encoder and the decoder, under the Wan file's names.
    vae_sd = {P.vae_name(k, 2): v.to(torch.bfloat16) for k, v in vae.state_dict().items()}
    torch.save(vae_sd, os.path.join(out, "vae.pth"))

    tok = P.tiny_tokenizer(os.path.join(out, "tokenizer.json"))
    hf_tok = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")
    t5 = UMT5EncoderModel(UMT5Config(vocab_size=tok.get_vocab_size(), d_model=R.CONFIG["text_dim"], d_kv=10,
                                     d_ff=48, num_layers=2, num_heads=4, feed_forward_proj="gated-gelu",
                                     dropout_rate=0.0)).eval()
    P.rerandomize(t5)
    with torch.no_grad():
        t5.load_state_dict({k: v.to(torch.bfloat16).float() for k, v in t5.state_dict().items()})
    torch.save({P.t5_name(k): v.to(torch.bfloat16) for k, v in t5.state_dict().items() if k != "shared.weight"},
               os.path.join(out, "t5.pth"))

    # Two LIBERO observations: 224x224 views (no resize) as LIBERO renders
    # them (upside down), turned 180 degrees as Fast-WAM's evaluation and
    # openpi's LIBERO client do, side by side. The saved inputs are the
    # upright views, as a client sends them.
    g = torch.Generator().manual_seed(5)
    renders = torch.randint(0, 256, (2, 2, 224, 224, 3), generator=g, dtype=torch.uint8)
    views = renders.flip(2, 3)
    states = (torch.rand(2, R.CONFIG["proprio_dim"], generator=g) * 4 - 2)
    from PIL import Image

    for i in range(2):
        for v, name in enumerate(("agentview", "wrist")):
            Image.fromarray(views[i, v].numpy()).save(os.path.join(out, f"{name}{i}.png"))

    sd = f32(mot)
    with torch.no_grad():
        canvas = torch.cat([views[:, 0], views[:, 1]], dim=2)  # B, 224, 448, 3
        pixels = canvas.permute(0, 3, 1, 2).float() * (2 / 255) - 1
        mu = vae.encode(pixels.unsqueeze(2)).latent_dist.mean
        latent = (mu - torch.tensor(WAN22_MEAN).view(1, 48, 1, 1, 1)) / torch.tensor(WAN22_STD).view(1, 48, 1, 1, 1)
        prompts = [" ".join(TEMPLATE.format(task=t).split()) for t in TASKS]
        enc = hf_tok(prompts, padding="max_length", truncation=True, max_length=128, return_tensors="pt")
        text = t5(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"]).last_hidden_state
        text = text * enc["attention_mask"].unsqueeze(-1)
        st = stats["state"]["default"]
        lo, hi = torch.tensor(st["global_min"]), torch.tensor(st["global_max"])
        scale = 2 / (hi - lo)
        norm_state = (states * scale + (-1 - scale * lo)).clamp(-5, 5)
        ctx = torch.cat([text, R.lin(sd, "proprio_encoder", norm_state).unsqueeze(1)], dim=1)
        noise = torch.randn((1, HORIZON, R.A["action_dim"]), generator=torch.Generator().manual_seed(42))
        chunk, _ = R.sample_actions(sd, latent, noise.repeat(2, 1, 1), ctx, sees_all=False)
        ac = stats["action"]["default"]
        lo, hi = torch.tensor(ac["global_min"]), torch.tensor(ac["global_max"])
        scale = 2 / (hi - lo)
        actions = (chunk - (-1 - scale * lo)) / scale
        actions[..., -1] = torch.sign(-(actions[..., -1] * 2 - 1))
    with open(os.path.join(out, "inputs.json"), "w") as fh:
        json.dump({"tasks": TASKS, "states": states.tolist(), "actions": actions.tolist()}, fh)
    save_file({"input.agentview": views[:, 0].contiguous(), "input.wrist": views[:, 1].contiguous(),
               "input.state": states.contiguous(),
               "latent": latent.contiguous(), "text": text.contiguous(), "chunk": chunk.contiguous(),
               "actions": actions.contiguous(), "state_normalized": norm_state.contiguous()},
              os.path.join(out, "expected.safetensors"))


if __name__ == "__main__":
    main()
