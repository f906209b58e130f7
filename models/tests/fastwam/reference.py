"""A PyTorch reference of Fast-WAM's mixture-of-transformers core, for the
parity test `models/tests/fastwam_parity.rs`.

Written from the documented behaviour (`shared/reference/fastwam.md`,
sections 1.2-1.4, 1.8 and 3.1-3.3), not from upstream code, and on purpose
in a different shape from the Rust port: the action expert here runs the
*joint* attention of the mixture at every flow step (video and action tokens
in one attention with the joint mask, the video part recomputed each time),
where the port prefills the video once per chunk, caches each layer's K/V,
and caches the context's cross-attention K/V. Equal outputs therefore check
the caching as well as the math.

The weights are random in the real key layout (`mot.mixtures.video.*`,
`mot.mixtures.action.*`, `proprio_encoder.*`), scaled so that a porting bug
moves the output: weights N(0, 1/fan_in), biases N(0, 0.1^2), norm scales
1 + N(0, 0.1^2), modulation tables N(0, 0.3^2). Nothing is zero.

Usage: python reference.py OUT_DIR  (writes config.json, model.safetensors
and case.safetensors; deterministic for a given torch version).
"""

import json
import math
import os
import sys

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

torch.manual_seed(20261215)
torch.set_num_threads(1)

CONFIG = {
    "family": "fastwam",
    "video_dit": {
        "in_dim": 16,
        "out_dim": 16,
        "hidden_dim": 48,
        "ffn_dim": 96,
        "freq_dim": 16,
        "num_heads": 2,
        "attn_head_dim": 24,
        "num_layers": 2,
        "patch_size": [1, 2, 2],
        "eps": 1e-6,
    },
    "action_dit": {
        "action_dim": 7,
        "hidden_dim": 32,
        "ffn_dim": 64,
        "freq_dim": 16,
        "num_heads": 2,
        "attn_head_dim": 24,
        "num_layers": 2,
        "eps": 1e-6,
    },
    "text_dim": 40,
    "proprio_dim": 8,
    "action_horizon": 8,
    "flow": {"steps": 10, "shift": 5.0},
}
V, A = CONFIG["video_dit"], CONFIG["action_dit"]
HEADS, HEAD_DIM = V["num_heads"], V["attn_head_dim"]
ATTN = HEADS * HEAD_DIM
B = 2  # two sessions in one batch
RTC_ROWS, RTC_DELAY = 6, 2  # a real-time chunking prefix of 6 actions, 2 of them delay
TEXT_LEN = 6  # text tokens (the real model pads to 128)
LAT_H, LAT_W = 4, 6  # latent grid of one frame -> 2 x 3 = 6 tokens per frame
FUTURE = 2  # IDM dreams two future latent frames


# ---------------------------------------------------------------- weights
def _w(shape, fan_in):
    return torch.randn(shape) / math.sqrt(fan_in)


def _linear(sd, name, fan_in, fan_out):
    sd[f"{name}.weight"] = _w((fan_out, fan_in), fan_in)
    sd[f"{name}.bias"] = 0.1 * torch.randn(fan_out)


def _scale(n):
    return 1.0 + 0.1 * torch.randn(n)


def _block(sd, p, hidden, ffn):
    sd[f"{p}.modulation"] = 0.3 * torch.randn(1, 6, hidden)
    for kind in ("self_attn", "cross_attn"):
        for proj in ("q", "k", "v"):
            _linear(sd, f"{p}.{kind}.{proj}", hidden, ATTN)
        _linear(sd, f"{p}.{kind}.o", ATTN, hidden)
        sd[f"{p}.{kind}.norm_q.weight"] = _scale(ATTN)
        sd[f"{p}.{kind}.norm_k.weight"] = _scale(ATTN)
    sd[f"{p}.norm3.weight"] = _scale(hidden)
    sd[f"{p}.norm3.bias"] = 0.1 * torch.randn(hidden)
    _linear(sd, f"{p}.ffn.0", hidden, ffn)
    _linear(sd, f"{p}.ffn.2", ffn, hidden)


def _embeddings(sd, p, hidden, freq):
    text = CONFIG["text_dim"]
    _linear(sd, f"{p}.text_embedding.0", text, hidden)
    _linear(sd, f"{p}.text_embedding.2", hidden, hidden)
    _linear(sd, f"{p}.time_embedding.0", freq, hidden)
    _linear(sd, f"{p}.time_embedding.2", hidden, hidden)
    _linear(sd, f"{p}.time_projection.1", hidden, 6 * hidden)


def make_weights():
    sd = {}
    pv, d = "mot.mixtures.video", V["hidden_dim"]
    pt, ph, pw = V["patch_size"]
    fan = V["in_dim"] * pt * ph * pw
    sd[f"{pv}.patch_embedding.weight"] = _w((d, V["in_dim"], pt, ph, pw), fan)
    sd[f"{pv}.patch_embedding.bias"] = 0.1 * torch.randn(d)
    _embeddings(sd, pv, d, V["freq_dim"])
    for i in range(V["num_layers"]):
        _block(sd, f"{pv}.blocks.{i}", d, V["ffn_dim"])
    sd[f"{pv}.head.modulation"] = 0.3 * torch.randn(1, 2, d)
    _linear(sd, f"{pv}.head.head", d, pt * ph * pw * V["out_dim"])
    pa, d = "mot.mixtures.action", A["hidden_dim"]
    _linear(sd, f"{pa}.action_encoder", A["action_dim"], d)
    _embeddings(sd, pa, d, A["freq_dim"])
    for i in range(A["num_layers"]):
        _block(sd, f"{pa}.blocks.{i}", d, A["ffn_dim"])
    _linear(sd, f"{pa}.head", d, A["action_dim"])
    _linear(sd, "proprio_encoder", CONFIG["proprio_dim"], CONFIG["text_dim"])
    return sd


# ---------------------------------------------------------------- math
def lin(sd, name, x):
    return F.linear(x, sd[f"{name}.weight"], sd[f"{name}.bias"])


def rms(x, w, eps):
    xf = x.float()
    return (xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + eps)).to(x.dtype) * w


def sinusoid(dim, pos):
    """cos first; computed in float64, returned in pos's dtype."""
    half = dim // 2
    freqs = torch.pow(10000.0, -torch.arange(half, dtype=torch.float64) / half)
    s = torch.outer(pos.to(torch.float64), freqs)
    return torch.cat([torch.cos(s), torch.sin(s)], dim=1).to(pos.dtype)


def rope_table(dim, end=1024, theta=10000.0):
    inv = 1.0 / theta ** (torch.arange(0, dim, 2, dtype=torch.float64)[: dim // 2] / dim)
    ang = torch.outer(torch.arange(end, dtype=torch.float64), inv)
    return torch.polar(torch.ones_like(ang), ang)


def rope_video(f, h, w):
    dh = HEAD_DIM // 3
    df = HEAD_DIM - 2 * dh
    tf, th, tw = rope_table(df), rope_table(dh), rope_table(dh)
    parts = [
        tf[:f].view(f, 1, 1, -1).expand(f, h, w, -1),
        th[:h].view(1, h, 1, -1).expand(f, h, w, -1),
        tw[:w].view(1, 1, w, -1).expand(f, h, w, -1),
    ]
    return torch.cat(parts, dim=-1).reshape(f * h * w, -1)


def rope_action(n):
    return rope_table(HEAD_DIM)[:n]


def rope_apply(x, table):
    """Adjacent pairs (2i, 2i+1) of each head rotate by the complex factor."""
    b, s, _ = x.shape
    xc = torch.view_as_complex(x.to(torch.float64).reshape(b, s, HEADS, -1, 2))
    out = torch.view_as_real(xc * table.view(1, s, 1, -1))
    return out.reshape(b, s, -1).to(x.dtype)


def heads(x):
    b, s, _ = x.shape
    return x.view(b, s, HEADS, HEAD_DIM).transpose(1, 2)


def merge(x):
    b, _, s, _ = x.shape
    return x.transpose(1, 2).reshape(b, s, ATTN)


def attention(q, k, v, mask=None):
    return merge(F.scaled_dot_product_attention(heads(q), heads(k), heads(v), attn_mask=mask))


def modulation(sd, p, t_mod):
    m = sd[f"{p}.modulation"]
    if t_mod.dim() == 4:  # per token (B, L, 6, D)
        return [c.squeeze(2) for c in (m.unsqueeze(0) + t_mod).chunk(6, dim=2)]
    return list((m + t_mod).chunk(6, dim=1))  # per sample (B, 6, D) -> (B, 1, D)


def qkv(sd, p, x, mods, eps, table):
    shift, scale = mods[0], mods[1]
    h = F.layer_norm(x, (x.shape[-1],), eps=eps) * (1 + scale) + shift
    q = rope_apply(rms(lin(sd, f"{p}.self_attn.q", h), sd[f"{p}.self_attn.norm_q.weight"], eps), table)
    k = rope_apply(rms(lin(sd, f"{p}.self_attn.k", h), sd[f"{p}.self_attn.norm_k.weight"], eps), table)
    return q, k, lin(sd, f"{p}.self_attn.v", h)


def post(sd, p, x, attn_out, mods, ctx, eps):
    _, _, gate, shift2, scale2, gate2 = mods
    x = x + gate * lin(sd, f"{p}.self_attn.o", attn_out)
    d = x.shape[-1]
    h = F.layer_norm(x, (d,), sd[f"{p}.norm3.weight"], sd[f"{p}.norm3.bias"], eps)
    q = rms(lin(sd, f"{p}.cross_attn.q", h), sd[f"{p}.cross_attn.norm_q.weight"], eps)
    k = rms(lin(sd, f"{p}.cross_attn.k", ctx), sd[f"{p}.cross_attn.norm_k.weight"], eps)
    x = x + lin(sd, f"{p}.cross_attn.o", attention(q, k, lin(sd, f"{p}.cross_attn.v", ctx)))
    h = F.layer_norm(x, (d,), eps=eps) * (1 + scale2) + shift2
    return x + gate2 * lin(sd, f"{p}.ffn.2", F.gelu(lin(sd, f"{p}.ffn.0", h), approximate="tanh"))


def embed_context(sd, p, ctx):
    return lin(sd, f"{p}.text_embedding.2", F.gelu(lin(sd, f"{p}.text_embedding.0", ctx), approximate="tanh"))


def time_embed(sd, p, freq, t):
    """t (N,) -> (t_emb (N, D), t_mod (N, 6, D))."""
    e = lin(sd, f"{p}.time_embedding.2", F.silu(lin(sd, f"{p}.time_embedding.0", sinusoid(freq, t))))
    m = lin(sd, f"{p}.time_projection.1", F.silu(e))
    return e, m.unflatten(1, (6, -1))


class Video:
    """The video expert's inputs for one call: tokens, per-token time, RoPE."""

    def __init__(self, sd, latents, timestep, ctx):
        pv = "mot.mixtures.video"
        x = F.conv3d(latents, sd[f"{pv}.patch_embedding.weight"], sd[f"{pv}.patch_embedding.bias"],
                     stride=tuple(V["patch_size"]))
        b, _, f, h, w = x.shape
        self.grid = (f, h, w)
        self.tpf = h * w
        self.x = x.flatten(2).transpose(1, 2)
        tok_t = torch.full((b, f * h * w), float(timestep), dtype=latents.dtype)
        tok_t[:, : self.tpf] = 0.0  # the first latent frame is the clean condition
        t, t_mod = time_embed(sd, pv, V["freq_dim"], tok_t.flatten())
        self.t = t.view(b, f * h * w, -1)
        self.t_mod = t_mod.view(b, f * h * w, 6, -1)
        self.ctx = embed_context(sd, pv, ctx)
        self.rope = rope_video(f, h, w)


def first_frame_causal(s, tpf):
    m = torch.ones(s, s, dtype=torch.bool)
    m[:tpf, tpf:] = False
    return m


def video_forward(sd, latents, timestep, ctx):
    """The video expert alone (IDM stage 1): velocity of all latent frames."""
    pv = "mot.mixtures.video"
    vid = Video(sd, latents, timestep, ctx)
    mask = first_frame_causal(vid.x.shape[1], vid.tpf)
    x = vid.x
    for i in range(V["num_layers"]):
        p = f"{pv}.blocks.{i}"
        mods = modulation(sd, p, vid.t_mod)
        q, k, v = qkv(sd, p, x, mods, V["eps"], vid.rope)
        x = post(sd, p, x, attention(q, k, v, mask), mods, vid.ctx, V["eps"])
    shift, scale = (sd[f"{pv}.head.modulation"].unsqueeze(0) + vid.t.unsqueeze(2)).chunk(2, dim=2)
    h = F.layer_norm(x, (x.shape[-1],), eps=V["eps"]) * (1 + scale.squeeze(2)) + shift.squeeze(2)
    out = lin(sd, f"{pv}.head.head", h)
    f, gh, gw = vid.grid
    pt, ph, pw = V["patch_size"]
    c = V["out_dim"]
    out = out.view(latents.shape[0], f, gh, gw, pt, ph, pw, c)
    return out.permute(0, 7, 1, 4, 2, 5, 3, 6).reshape(latents.shape[0], c, f * pt, gh * ph, gw * pw)


def joint_action_velocity(sd, clean_video, actions, timestep, ctx, action_sees_all_video):
    """One flow step of the action expert through the JOINT attention of the
    mixture: [video tokens (clean, t = 0) ; action tokens] in one attention."""
    pv, pa = "mot.mixtures.video", "mot.mixtures.action"
    vid = Video(sd, clean_video, 0.0, ctx)
    sv, sa = vid.x.shape[1], actions.shape[1]
    mask = torch.zeros(sv + sa, sv + sa, dtype=torch.bool)
    mask[:sv, :sv] = first_frame_causal(sv, vid.tpf)
    mask[sv:, sv:] = True
    if action_sees_all_video:
        mask[sv:, :sv] = True
    else:
        mask[sv:, : vid.tpf] = True
    xa = lin(sd, f"{pa}.action_encoder", actions)
    _, ta_mod = time_embed(sd, pa, A["freq_dim"], torch.full((actions.shape[0],), float(timestep)))
    ctx_a = embed_context(sd, pa, ctx)
    rope_a = rope_action(sa)
    xv = vid.x
    for i in range(V["num_layers"]):
        p_v, p_a = f"{pv}.blocks.{i}", f"{pa}.blocks.{i}"
        mv, ma = modulation(sd, p_v, vid.t_mod), modulation(sd, p_a, ta_mod)
        qv, kv_, vv = qkv(sd, p_v, xv, mv, V["eps"], vid.rope)
        qa, ka, va = qkv(sd, p_a, xa, ma, A["eps"], rope_a)
        out = attention(torch.cat([qv, qa], 1), torch.cat([kv_, ka], 1), torch.cat([vv, va], 1), mask)
        xv = post(sd, p_v, xv, out[:, :sv], mv, vid.ctx, V["eps"])
        xa = post(sd, p_a, xa, out[:, sv:], ma, ctx_a, A["eps"])
    return lin(sd, f"{pa}.head", xa)


def schedule():
    n, shift = CONFIG["flow"]["steps"], CONFIG["flow"]["shift"]
    u = torch.linspace(1.0, 0.0, n + 1)
    sigma = shift * u / (1 + (shift - 1) * u)
    return sigma[:-1] * 1000.0, sigma[1:] - sigma[:-1]


def sample_actions(sd, clean_video, noise, ctx, sees_all):
    timesteps, deltas = schedule()
    x = noise.clone()
    first_velocity = None
    for t, dt in zip(timesteps, deltas):
        v = joint_action_velocity(sd, clean_video, x, t, ctx, sees_all)
        first_velocity = v if first_velocity is None else first_velocity
        x = x + v * dt
    return x, first_velocity


def soft_mask(h, d, k):
    """Real-time chunking's soft mask (Black et al. 2025, eq. 5): 1 for the
    first d actions, c (e^c - 1) / (e - 1) with c = (k - i) / (k - d + 1)
    over the rest of the k-action overlap, 0 after it."""
    i = torch.arange(h, dtype=torch.float32)
    c = (k - i) / (k - d + 1)
    w = c * (torch.exp(c) - 1) / (math.e - 1)
    w = torch.where(i < d, torch.ones_like(w), w)
    return torch.where(i >= k, torch.zeros_like(w), w)


def sample_actions_rtc(sd, clean_video, noise, ctx, sees_all, prefix, d, beta=5.0):
    """The action sampler with real-time chunking's PiGDM guidance (eq. 2-4)
    towards `prefix` [B, k, A]: at tau = 1 - sigma, the predicted clean chunk
    is x - sigma * v (the network predicts noise - x0), the correction is the
    vector-Jacobian product of the masked error through it, weighted by
    min(beta, (1 - tau) / (tau * r2)), r2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2)."""
    timesteps, deltas = schedule()
    h, k = noise.shape[1], prefix.shape[1]
    target = torch.zeros_like(noise)
    target[:, :k] = prefix
    mask = soft_mask(h, d, k)[None, :, None]
    x = noise.clone()
    for t, dt in zip(timesteps, deltas):
        sigma = float(t) / 1000.0
        tau = 1.0 - sigma
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = joint_action_velocity(sd, clean_video, xg, t, ctx, sees_all)
            clean = xg - sigma * v
            err = ((target - clean) * mask).detach()
            (g,) = torch.autograd.grad(clean, xg, grad_outputs=err)
        r2 = (1 - tau) ** 2 / (tau ** 2 + (1 - tau) ** 2)
        w = beta if tau <= 0 or tau >= 1 else min(beta, (1 - tau) / (tau * r2))
        # Guided data-direction velocity, back to the network's sign.
        v_data = -v.detach() + w * g
        x = x - v_data * dt
    return x


def dream(sd, first_frame, video_noise, ctx):
    """IDM stage 1: denoise the future latent frames, frame 0 re-imposed."""
    timesteps, deltas = schedule()
    x = video_noise.clone()
    x[:, :, :1] = first_frame
    for t, dt in zip(timesteps, deltas):
        x = x + video_forward(sd, x, t, ctx) * dt
        x[:, :, :1] = first_frame
    return x


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    sd = make_weights()
    c, t_len = V["in_dim"], TEXT_LEN
    first = torch.randn(B, c, 1, LAT_H, LAT_W)
    text = torch.randn(B, t_len, CONFIG["text_dim"])
    text[1, t_len - 2:] = 0.0  # the second prompt is shorter: its padding is zeroed, as Fast-WAM does
    state = torch.rand(B, CONFIG["proprio_dim"]) * 2 - 1
    action_noise = torch.randn(B, CONFIG["action_horizon"], A["action_dim"])
    video_noise = torch.randn(B, c, 1 + FUTURE, LAT_H, LAT_W)
    ctx = torch.cat([text, lin(sd, "proprio_encoder", state).unsqueeze(1)], dim=1)
    rtc_prefix = torch.randn(B, RTC_ROWS, A["action_dim"]) * 0.5
    with torch.no_grad():
        ff_actions, ff_v0 = sample_actions(sd, first, action_noise, ctx, sees_all=False)
        video = dream(sd, first, video_noise, ctx)
        idm_actions, idm_v0 = sample_actions(sd, video, action_noise, ctx, sees_all=True)
        rtc_actions = sample_actions_rtc(sd, first, action_noise, ctx, False, rtc_prefix, RTC_DELAY)
        probe_t = 700.0
        probe = video_forward(sd, video_noise, probe_t, ctx)
    case = {
        "input.first_frame_latents": first,
        "input.text_context": text,
        "input.state": state,
        "input.action_noise": action_noise,
        "input.video_noise": video_noise,
        "input.probe_timestep": torch.tensor([probe_t]),
        "output.context": ctx,
        "output.video_velocity": probe,
        "output.first_frame.velocity0": ff_v0,
        "output.first_frame.actions": ff_actions,
        "output.idm.video": video,
        "output.idm.velocity0": idm_v0,
        "output.idm.actions": idm_actions,
        "input.rtc_prefix": rtc_prefix,
        "output.first_frame.rtc_actions": rtc_actions,
    }
    save_file({k: v.contiguous() for k, v in sd.items()}, os.path.join(out, "model.safetensors"))
    save_file({k: v.contiguous() for k, v in case.items()}, os.path.join(out, "case.safetensors"))
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(CONFIG, f, indent=2)


if __name__ == "__main__":
    main()
