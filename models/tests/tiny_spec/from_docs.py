"""The tiny family's action-only chunk, written from docs/model-format.md
alone ("The forward pass, numerically" and the tensor tables), to check
that the specification is complete: pixels -> visual encoder -> latent
tokens and keypoint features, the task through the text encoder, the
router's probabilities and the input novelty, then the ActionDiT (context,
keypoints, global conditioning, adaLN blocks, the flow grid) from the
drawn initial noise (times flow.noise_scale) to de-normalized actions; the <VR> chunk: the
VideoDiT's prefill of the history window and its dream, then the ActionDiT
with the foresight tokens; and, for a model trained for it, the action-only
chunk with a given real-time chunking prefix (its first d actions clean at
flow time 1). It reads no project code, only the model directory's files.

Usage: python from_docs.py MODEL_DIR CASE_JSON OUT_JSON
  CASE_JSON: {"task": str, "images": {camera: [h*w*3 ints, HWC]},
              "state": [S floats], "action_noise": [H*A floats],
              "video_noise": [K*N*C floats],
              "prefix": {"actions": [rows*A floats, robot units], "delay": d}}
  OUT_JSON:  {"text_prob", "visual_prob", "input_novelty", "actions": [H*A],
              "actions_with_foresight": [H*A] (the <VR> chunk: the dream, then
              the ActionDiT on it), "actions_with_prefix": [H*A] (the
              action-only chunk given the prefix's first d actions)}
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
    tokens, features = [], []
    ve = cfg["visual_encoder"]
    for cam in obs["cameras"]:
        px = torch.tensor(case["images"][cam], dtype=torch.float64).view(H, W, 3).permute(2, 0, 1)
        x = (px / 127.5 - 1.0).unsqueeze(0)
        for i in range(len(ve["stages"])):
            x = gelu(F.conv2d(x, w[f"visual_encoder.encoder.{i}.weight"], w[f"visual_encoder.encoder.{i}.bias"],
                              stride=2, padding=1))
            if i == ve.get("keypoint_stage", 0):
                features.append(x[0])  # [c_k, h, w]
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
    task_tokens, task_valid = x, valid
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
    actions = action_chunk(cfg, w, z, features, task_tokens, task_valid, pooled_task, case, None)
    foresight = dream(cfg, w, z, task_tokens, task_valid, pooled_task, case)
    actions_vr = action_chunk(cfg, w, z, features, task_tokens, task_valid, pooled_task, case, foresight)
    actions_pre = action_chunk(cfg, w, z, features, task_tokens, task_valid, pooled_task, case, None,
                               case["prefix"])
    json.dump({
        "text_prob": probs[0].item(),
        "visual_prob": probs[1].item(),
        "input_novelty": novelty.item(),
        "actions": actions.flatten().tolist(),
        "actions_with_foresight": actions_vr.flatten().tolist(),
        "actions_with_prefix": actions_pre.flatten().tolist(),
    }, open(out_path, "w"))


def dream(cfg, w, z, sub_tokens, sub_valid, pooled_sub, case):
    """The VideoDiT at an episode's first chunk: the history window is
    T - 1 padding frames and z_t."""
    v = cfg["video_dit"]
    T, K, heads = v["history_frames"], v["future_frames"], v["heads"]
    N, C = z.shape
    hist = torch.cat([torch.zeros(T - 1, N, C, dtype=z.dtype), z.unsqueeze(0)]).reshape(T * N, C)
    tok_valid = torch.tensor([False] * ((T - 1) * N) + [True] * N)

    def embed(lat, first, frames):
        pos = w["video_dit.temporal_pos"][first:first + frames].unsqueeze(1) + w["video_dit.spatial_pos"].unsqueeze(0)
        return linear(w, lat, "video_dit.in_proj") + pos.reshape(frames * N, -1)

    text_cond = linear(w, pooled_sub, "video_dit.text_cond")

    def block(x, name, cond, prefix, self_valid):
        m = linear(w, F.silu(cond), f"{name}.ada")
        sh1, sc1, g1, sh2, sc2, g2 = m.chunk(6)
        h = plain_norm(x) * (1 + sc1) + sh1
        keys = h if prefix is None else torch.cat([prefix, h])
        x = x + g1 * attention(w, h, keys, f"{name}.attn", heads, self_valid)
        x = x + attention(w, layer_norm(w, x, f"{name}.norm_cross"), sub_tokens, f"{name}.cross", heads, sub_valid)
        h2 = plain_norm(x) * (1 + sc2) + sh2
        return x + g2 * linear(w, gelu(linear(w, h2, f"{name}.mlp.fc1")), f"{name}.mlp.fc2"), h

    # The prefill of the clean history (tau = 1); each block's self-attention input is kept.
    x = embed(hist, 0, T)
    cond = timestep(w, 1.0, "video_dit.t_embed", v["timestep_dim"]) + text_cond
    prefixes = []
    for b in range(v["layers"]):
        x, h = block(x, f"video_dit.blocks.{b}", cond, None, tok_valid)
        prefixes.append(h)
    # The dream: K future frames from the drawn noise, times flow.noise_scale.
    xf = torch.tensor(case["video_noise"], dtype=torch.float64).view(K * N, C)
    xf = xf * v["flow"].get("noise_scale", 1.0)
    steps, shift = v["flow"]["steps"], v["flow"]["shift"]
    ts = [1 - shift * s / (1 + (shift - 1) * s) for s in [1 - i / steps for i in range(steps + 1)]]
    self_valid = torch.cat([tok_valid, torch.ones(K * N, dtype=torch.bool)])
    for i in range(steps):
        cond = timestep(w, ts[i], "video_dit.t_embed", v["timestep_dim"]) + text_cond
        h = embed(xf, T, K)
        for b in range(v["layers"]):
            h, _ = block(h, f"video_dit.blocks.{b}", cond, prefixes[b], self_valid)
        m = linear(w, F.silu(cond), "video_dit.head.ada")
        shift_h, scale_h = m.chunk(2)
        vel = linear(w, plain_norm(h) * (1 + scale_h) + shift_h, "video_dit.head.out")
        xf = xf + vel * (ts[i + 1] - ts[i])
    return xf  # [K*N, C]


def plain_norm(x):
    # The adaLN norms: no affine, eps 1e-6.
    return F.layer_norm(x, x.shape[-1:], None, None, 1e-6)


def timestep(w, tau, name, dim):
    half = dim // 2
    freqs = torch.exp(torch.arange(half, dtype=torch.float64) * (-math.log(10000.0) / half))
    a = 1000.0 * tau * freqs
    e = torch.cat([torch.cos(a), torch.sin(a)])
    return linear(w, F.silu(linear(w, e, f"{name}.fc1")), f"{name}.fc2")


def dit_block(w, x, name, heads, cond, ctx, ctx_valid):
    # cond: [D] (one flow time) or [H, D] (one per token).
    m = linear(w, F.silu(cond), f"{name}.ada")
    sh1, sc1, g1, sh2, sc2, g2 = m.chunk(6, dim=-1)
    h = plain_norm(x) * (1 + sc1) + sh1
    x = x + g1 * attention(w, h, h, f"{name}.attn", heads, torch.ones(x.shape[0], dtype=torch.bool))
    x = x + attention(w, layer_norm(w, x, f"{name}.norm_cross"), ctx, f"{name}.cross", heads, ctx_valid)
    h = plain_norm(x) * (1 + sc2) + sh2
    return x + g2 * linear(w, gelu(linear(w, h, f"{name}.mlp.fc1")), f"{name}.mlp.fc2")


def keypoints(w, cfg, features, pooled_subtask):
    a = cfg["action_dit"]
    toks, coords = [], []
    for f in features:  # per camera, in camera order
        c, h, wd = f.shape
        cells = f.view(c, h * wd).T  # [hw, c]
        keys = linear(w, cells, "action_dit.keypoints.key")
        queries = []
        if a["keypoints"] > 0:
            queries.append(w["action_dit.keypoints.queries"])
        if a["subtask_keypoints"] > 0:
            queries.append(linear(w, pooled_subtask, "action_dit.keypoints.subtask_query").view(
                a["subtask_keypoints"], -1))
        q = torch.cat(queries, 0)  # [M, c_k]
        p = torch.softmax(q @ keys.T / math.sqrt(keys.shape[1]), -1)  # [M, hw]
        grid = p.view(-1, h, wd)
        xs = (2 * torch.arange(wd, dtype=torch.float64) + 1) / wd - 1
        ys = (2 * torch.arange(h, dtype=torch.float64) + 1) / h - 1

        def moment(marginal, g):
            mean = (marginal * g).sum(-1)
            var = (marginal * g * g).sum(-1) - mean * mean
            return mean, torch.sqrt(var.clamp_min(0) + 1e-6)

        mx, sx = moment(grid.sum(1), xs)
        my, sy = moment(grid.sum(2), ys)
        kp = torch.stack([mx, my, sx, sy], -1)  # [M, 4]
        coords.append(kp)
        toks.append(linear(w, kp, "action_dit.keypoints.coords") + linear(w, p @ cells, "action_dit.keypoints.value"))
    return torch.cat(toks, 0) + w["action_dit.keypoints.pos"], torch.cat(coords, 0)


def action_chunk(cfg, w, z, features, sub_tokens, sub_valid, pooled_subtask, case, foresight, prefix=None):
    a = cfg["action_dit"]
    norm = cfg["normalization"]
    state = (torch.tensor(case["state"], dtype=torch.float64) - torch.tensor(norm["state_mean"], dtype=torch.float64)) \
        / torch.tensor(norm["state_std"], dtype=torch.float64)
    types = w["action_dit.types"]
    parts = [linear(w, z, "action_dit.ctx_latent") + w["action_dit.latent_pos"] + types[0]]
    coords = None
    if a["keypoints"] + a["subtask_keypoints"] > 0:
        kp_tokens, coords = keypoints(w, cfg, features, pooled_subtask)
        parts.append(kp_tokens)
    parts.append((linear(w, state, "action_dit.ctx_state") + types[1]).unsqueeze(0))
    parts.append(linear(w, sub_tokens, "action_dit.ctx_text") + types[2])
    fixed = sum(p.shape[0] for p in parts) - sub_tokens.shape[0]
    valid = [torch.ones(fixed, dtype=torch.bool), sub_valid]
    if foresight is not None:
        parts.append(linear(w, foresight, "action_dit.ctx_foresight") + w["action_dit.foresight_pos"] + types[3])
        valid.append(torch.ones(foresight.shape[0], dtype=torch.bool))
    ctx = torch.cat(parts, 0)
    ctx_valid = torch.cat(valid)
    for i in range(a["context_layers"]):
        ctx = transformer_block(w, ctx, f"action_dit.ctx_blocks.{i}", a["heads"], ctx_valid)
    ctx = layer_norm(w, ctx, "action_dit.ctx_norm")
    H, A = cfg["action"]["chunk_len"], cfg["action"]["action_dim"]
    # The drawn noise times flow.noise_scale (1 when absent).
    x = torch.tensor(case["action_noise"], dtype=torch.float64).view(H, A) * a["flow"].get("noise_scale", 1.0)
    a_mean = torch.tensor(norm["action_mean"], dtype=torch.float64)
    a_std = torch.tensor(norm["action_std"], dtype=torch.float64)
    # A given prefix (d <= max_prefix_delay): its first d actions, normalized,
    # replace the noise's first d rows and stay; those tokens' flow time is 1.
    d = 0
    summary = torch.zeros(2 * A + 1, dtype=torch.float64)
    if prefix is not None and 0 < prefix["delay"] <= a.get("max_prefix_delay", 0):
        d = prefix["delay"]
        given = (torch.tensor(prefix["actions"], dtype=torch.float64).view(-1, A)[:d] - a_mean) / a_std
        x = torch.cat([given, x[d:]])
        # The prefix summary: [sum of the given ‖ the last given ‖ d/H].
        summary = torch.cat([given.sum(0), given[-1], torch.tensor([d / H], dtype=torch.float64)])
    glob = 0
    if a.get("global_condition"):
        g_in = torch.cat([state] + ([coords.flatten()] if coords is not None else []))
        hidden = linear(w, g_in, "action_dit.global.fc1")
        if a.get("prefix_summary"):
            hidden = hidden + w["action_dit.global.prefix.weight"] @ summary
        glob = linear(w, gelu(hidden), "action_dit.global.fc2")
    clean = timestep(w, 1.0, "action_dit.t_embed", a["timestep_dim"]) + glob
    steps, shift = a["flow"]["steps"], a["flow"]["shift"]
    sig = [1 - i / steps for i in range(steps + 1)]
    ts = [1 - shift * s / (1 + (shift - 1) * s) for s in sig]
    for i in range(steps):
        cond = timestep(w, ts[i], "action_dit.t_embed", a["timestep_dim"]) + glob
        if d > 0:
            cond = torch.stack([clean] * d + [cond] * (H - d))  # [H, D]
        h = linear(w, x, "action_dit.action_in") + w["action_dit.action_pos"]
        for b in range(a["layers"]):
            h = dit_block(w, h, f"action_dit.blocks.{b}", a["heads"], cond, ctx, ctx_valid)
        m = linear(w, F.silu(cond), "action_dit.head.ada")
        shift_h, scale_h = m.chunk(2, dim=-1)
        v = linear(w, plain_norm(h) * (1 + scale_h) + shift_h, "action_dit.head.out")
        v[:d] = 0  # the given actions stay
        x = x + v * (ts[i + 1] - ts[i])
    return x * a_std + a_mean


if __name__ == "__main__":
    main(*sys.argv[1:4])
