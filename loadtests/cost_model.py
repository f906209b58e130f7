#!/usr/bin/env python3
"""A cost model of AdaWAM at real scale, per action chunk, from the module
dimensions in shared/reference/real-scale.md.

Each module's time on a GPU is the larger of its compute time (FLOPs at 60%
of the chip's dense bf16 peak) and its weight-read time (bf16 weight bytes
at 80% of HBM bandwidth, once per forward pass, shared by the whole batch).
So at batch B a module costs max(B * F / (0.6 peak), W * passes / (0.8 bw)):
memory-bound until B is large enough, compute-bound after.

    python3 loadtests/cost_model.py            # markdown tables
    python3 loadtests/cost_model.py --json     # the numbers

Assumptions (stated, not measured: no GPU was used to make this table):
- VideoDiT = Wan2.2-TI2V-5B DiT: dim 3072, FFN 14336, 30 layers, ~4.9B
  parameters; 98 latent tokens per frame (LIBERO, two 224x224 views).
- Action-only path: one VideoDiT prefill over the current latent frame
  (98 tokens), then the ActionDiT (~1B, hidden 1024) for 10 Euler steps of
  32 action tokens, attending to the prefilled video K/V.
- Visual reasoning: 10 VideoDiT flow steps over the whole 3-frame sequence
  (1 context + 2 dreamed frames, 294 tokens, Wan-style: the full sequence
  each step), then a re-prefill of the 3 frames for the ActionDiT.
- Text reasoning: Qwen3-VL-4B (~4.4B), prefill of ~250 tokens plus ~24
  greedy decode steps, each reading all weights.
- The router is an MLP of a few million parameters: negligible.
"""

import argparse
import json

GPUS = {
    # dense bf16 TFLOP/s, HBM TB/s
    "A100": {"peak": 312e12, "bw": 2.039e12},
    "H100": {"peak": 989e12, "bw": 3.35e12},
}
EFF_COMPUTE, EFF_BW, BYTES = 0.60, 0.80, 2  # bf16


def dit_params(dim, ffn, layers, cross=True):
    per_layer = 4 * dim * dim + (4 * dim * dim if cross else 0) + 2 * dim * ffn + 6 * dim
    return per_layer * layers


def attn_flops(layers, dim, q_tokens, k_tokens):
    return 4 * layers * dim * q_tokens * k_tokens  # QK^T and AV


VIDEO_P = dit_params(3072, 14336, 30)
ACTION_P = 1.0e9
TEXT_P = 4.4e9
FRAME = 98


def modules():
    """name: (FLOPs per chunk at batch 1, weight passes, weight bytes per pass)."""
    prefill = 2 * VIDEO_P * FRAME + attn_flops(30, 3072, FRAME, FRAME)
    action = 10 * (2 * ACTION_P * 32 + attn_flops(16, 1024, 32, 32 + FRAME))
    seq = 3 * FRAME
    dream = 10 * (2 * VIDEO_P * seq + attn_flops(30, 3072, seq, seq))
    reprefill = 2 * VIDEO_P * seq + attn_flops(30, 3072, seq, seq)
    text = 2 * TEXT_P * (250 + 24)
    return {
        "video_prefill": (prefill, 1, VIDEO_P * BYTES),
        "action_dit": (action, 10, ACTION_P * BYTES),
        "visual_reasoning": (dream + reprefill, 11, VIDEO_P * BYTES),
        "text_reasoning": (text, 25, TEXT_P * BYTES),
        "router": (2 * 5e6, 1, 5e6 * BYTES),
    }


def module_time(flops, passes, wbytes, gpu, batch):
    g = GPUS[gpu]
    return max(batch * flops / (EFF_COMPUTE * g["peak"]), passes * wbytes / (EFF_BW * g["bw"]))


def chunks_per_s(gpu, batch, p_vr, p_tr=0.0):
    """A step of `batch` rows: every row runs prefill + ActionDiT + router;
    p_vr * batch rows (at least one when p_vr > 0) run visual reasoning in
    one batched call, p_tr * batch rows run text reasoning."""
    m = modules()
    t = sum(module_time(*m[k], gpu, batch) for k in ("video_prefill", "action_dit", "router"))
    for key, p in (("visual_reasoning", p_vr), ("text_reasoning", p_tr)):
        if p > 0:
            rows = p * batch
            # Rows that fire share one call; below one row per step the call
            # runs every 1/(p*batch) steps at batch 1.
            if rows >= 1:
                t += module_time(*m[key], gpu, rows)
            else:
                t += rows * module_time(*m[key], gpu, 1)
    return batch / t


def tables():
    m = modules()
    out = ["| module | GFLOP / chunk | weight GB / chunk (batch 1) | A100 ms (B=1) | H100 ms (B=1) |",
           "|---|---|---|---|---|"]
    for name, (f, passes, w) in m.items():
        out.append(f"| {name} | {f / 1e9:,.0f} | {passes * w / 1e9:,.1f} | "
                   f"{module_time(f, passes, w, 'A100', 1) * 1e3:,.1f} | "
                   f"{module_time(f, passes, w, 'H100', 1) * 1e3:,.1f} |")
    out.append("")
    out.append("| GPU | batch | p_VR = 0 | 0.1 | 0.25 | 1.0 |")
    out.append("|---|---|---|---|---|---|")
    for gpu in GPUS:
        for b in (1, 8, 32, 128):
            cells = " | ".join(f"{chunks_per_s(gpu, b, p):,.0f}" for p in (0.0, 0.1, 0.25, 1.0))
            out.append(f"| {gpu} | {b} | {cells} |")
    return "\n".join(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    if a.json:
        m = modules()
        print(json.dumps({
            "params": {"video_dit": VIDEO_P, "action_dit": ACTION_P, "text_reasoner": TEXT_P},
            "modules": {k: {"gflop": f / 1e9, "weight_gb_per_chunk": p * w / 1e9} for k, (f, p, w) in m.items()},
            "chunks_per_s": {g: {str(b): {str(p): chunks_per_s(g, b, p) for p in (0.0, 0.1, 0.25, 1.0)}
                                 for b in (1, 8, 32, 128)} for g in GPUS},
        }, indent=2))
    else:
        print(f"VideoDiT parameters: {VIDEO_P / 1e9:.2f}B\n")
        print(tables())


if __name__ == "__main__":
    main()
