"""The reference of the Qwen3-VL port: transformers' own implementation
(`Qwen3VLForConditionalGeneration`, `Qwen3VLProcessor` with the torchvision
image processor), on a tiny random configuration in the hub's layout.

Writes into DIR:
  * a model directory in the hub's layout: config.json, generation_config.json,
    preprocessor_config.json, tokenizer.json, chat_template.jinja, and the weights as several
    safetensors shards with model.safetensors.index.json (written by
    `save_pretrained`, so the names and the sharding are transformers' own);
  * case.safetensors: per prompt row, the processor's input ids, pixel
    values, image grids and multimodal positions, the logits of every prompt
    position, and the greedy tokens of `generate`;
  * case.json: the prompts (task, subtask, images) as the Rust side rebuilds them,
    each with the text transformers' apply_chat_template rendered for it.

Weights are redrawn N(0, 1/fan_in) (norm scales 1 + N(0, 0.1), biases and
position tables N(0, 0.5)), so that a wrong layer moves the output.

Usage: python reference.py DIR
"""
import json
import math
import os
import sys

import numpy as np
import torch
from safetensors.torch import save_file

SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
            "<|image_pad|>", "<|video_pad|>"]


def tiny_tokenizer(path):
    """A byte-level BPE in Qwen's shape: byte alphabet, a few merges, the
    ChatML and vision special tokens appended after the base vocabulary."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tok.decoder = decoders.ByteLevel()
    corpus = ["task: put the red cube in the basket, then pick up the green ball.",
              "subtask: pick the red cube. place the red cube in the basket. next subtask:",
              "put both the blue cylinder and the yellow cube in the bowl", "user assistant"] * 4
    trainer = trainers.BpeTrainer(vocab_size=330, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  special_tokens=[], show_progress=False)
    tok.train_from_iterator(corpus, trainer)
    tok.add_special_tokens(SPECIALS)
    tok.save(path)
    return tok


def rerandomize(model):
    g = torch.Generator().manual_seed(11)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() == 1 and ("norm" in name or name.endswith("q_norm.weight") or name.endswith("k_norm.weight")) \
                    and name.endswith("weight"):
                p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=g))
            elif p.dim() == 1:
                p.copy_(0.5 * torch.randn(p.shape, generator=g))
            elif "pos_embed" in name or "embed_tokens" in name:
                p.copy_(0.5 * torch.randn(p.shape, generator=g))
            else:
                fan_in = int(np.prod(p.shape[1:]))
                p.copy_(torch.randn(p.shape, generator=g) / math.sqrt(fan_in))


def image(h, w, seed):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([(xx * 255 // max(w - 1, 1)), (yy * 255 // max(h - 1, 1)), ((xx + yy) * 7) % 256], -1)
    noise = rng.integers(0, 60, size=(h, w, 3))
    return np.clip(base + noise, 0, 255).astype(np.uint8)


# The reasoner's prompt, as docs/models/qwen3-vl.md specifies it (the Rust
# side builds the same text from its own code).
# A chat template in the style Qwen's checkpoints ship (written for this
# test, not copied): a system turn only when given, string or list content,
# image and video items with optional ids, namespaces, Python string
# methods, raise_exception. Saved as chat_template.jinja, which the port
# renders at load with its own Jinja engine and checks against its prompt.
CHAT_TEMPLATE = """{%- set image_count = namespace(value=0) %}
{%- set video_count = namespace(value=0) %}
{%- if messages[0].role == 'system' %}
    {{- '<|im_start|>system\n' }}
    {%- if messages[0].content is string %}{{- messages[0].content }}{%- else %}{%- for c in messages[0].content %}{{- c.text }}{%- endfor %}{%- endif %}
    {{- '<|im_end|>\n' }}
{%- endif %}
{%- for message in messages %}
    {%- if message.role == 'user' or (message.role == 'system' and not loop.first) %}
        {{- '<|im_start|>' + message.role + '\n' }}
        {%- if message.content is string %}
            {{- message.content }}
        {%- else %}
            {%- for content in message.content %}
                {%- if content.type == 'image' or 'image' in content %}
                    {%- set image_count.value = image_count.value + 1 %}
                    {%- if add_vision_id %}Picture {{ image_count.value }}: {% endif -%}
                    <|vision_start|><|image_pad|><|vision_end|>
                {%- elif content.type == 'video' or 'video' in content %}
                    {%- set video_count.value = video_count.value + 1 %}
                    <|vision_start|><|video_pad|><|vision_end|>
                {%- elif 'text' in content %}
                    {{- content.text.strip(' ') if content.text.startswith(' ') else content.text }}
                {%- endif %}
            {%- endfor %}
        {%- endif %}
        {{- '<|im_end|>\n' }}
    {%- elif message.role == 'assistant' %}
        {{- '<|im_start|>assistant\n' + message.content.split('</think>')[-1].lstrip('\n') + '<|im_end|>\n' }}
    {%- else %}
        {{- raise_exception('unknown role ' + message.role) }}
    {%- endif %}
{%- endfor %}
{%- if add_generation_prompt %}
    {{- '<|im_start|>assistant\n' }}
{%- endif %}
"""

ROWS = [
    {"text": "task: put the red cube in the basket, then pick up the green ball. subtask: pick the red cube. next subtask:",
     "images": [[30, 26, 1], [70, 50, 2]]},
    {"text": "task: put both the blue cylinder and the yellow cube in the bowl. next subtask:",
     "images": [[40, 48, 3]]},
]


def build(cfg_kwargs, tie):
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    cfg_kwargs["text_config"]["tie_word_embeddings"] = tie
    cfg = Qwen3VLConfig(tie_word_embeddings=tie, **cfg_kwargs)
    torch.manual_seed(0)
    model = Qwen3VLForConditionalGeneration(cfg).eval()
    rerandomize(model)
    return model


def main(out):
    from transformers import (PreTrainedTokenizerFast, Qwen2VLImageProcessor, Qwen3VLProcessor,
                              Qwen3VLVideoProcessor)

    os.makedirs(out, exist_ok=True)
    tok = tiny_tokenizer(os.path.join(out, "tokenizer.json"))
    ids = {s: tok.token_to_id(s) for s in SPECIALS}
    hf_tok = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    hf_tok.chat_template = CHAT_TEMPLATE
    improc = Qwen2VLImageProcessor(patch_size=4, merge_size=2, temporal_patch_size=2,
                                   size={"shortest_edge": 1024, "longest_edge": 4096},
                                   image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5])
    vidproc = Qwen3VLVideoProcessor(patch_size=4, merge_size=2, temporal_patch_size=2)
    proc = Qwen3VLProcessor(image_processor=improc, tokenizer=hf_tok, video_processor=vidproc,
                            chat_template=CHAT_TEMPLATE)

    cfg = dict(
        text_config=dict(vocab_size=tok.get_vocab_size(), hidden_size=64, intermediate_size=96,
                         num_hidden_layers=4, num_attention_heads=4, num_key_value_heads=2, head_dim=16,
                         rms_norm_eps=1e-6, max_position_embeddings=4096,
                         rope_parameters={"rope_type": "default", "rope_theta": 5000000.0,
                                          "mrope_section": [4, 2, 2], "mrope_interleaved": True}),
        vision_config=dict(depth=4, hidden_size=32, intermediate_size=64, num_heads=4, in_channels=3,
                           patch_size=4, spatial_merge_size=2, temporal_patch_size=2, out_hidden_size=64,
                           num_position_embeddings=64, deepstack_visual_indexes=[0, 2, 3]),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
    )
    # Untied, so that greedy decodes do not just repeat their last token (a
    # tied random model's residual stream favours its own input token); the
    # tied layout of Qwen3-VL-4B is checked on a second directory below.
    model = build(cfg, tie=False)
    tied = build(cfg, tie=True)
    tied.save_pretrained(os.path.join(out, "tied"), safe_serialization=True)
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.save_pretrained(out, max_shard_size="60KB", safe_serialization=True)
    improc.save_pretrained(out)
    with open(os.path.join(out, "chat_template.jinja"), "w") as fh:
        fh.write(CHAT_TEMPLATE)

    case = {}
    encs = []
    for r, row in enumerate(ROWS):
        imgs = [image(h, w, s) for h, w, s in row["images"]]
        messages = [{"role": "user", "content": [{"type": "image"} for _ in imgs] + [{"type": "text", "text": row["text"]}]}]
        text = proc.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
        enc = proc(text=[text], images=imgs, return_tensors="pt")
        with torch.no_grad():
            logits = model(**enc).logits[0]
            gen = model.generate(**enc, max_new_tokens=10, do_sample=False)[0, enc["input_ids"].shape[1]:]
        for i, im in enumerate(imgs):
            case[f"row{r}.image{i}"] = torch.from_numpy(im).contiguous()
        case[f"row{r}.input_ids"] = enc["input_ids"][0].contiguous()
        case[f"row{r}.mm_token_type_ids"] = enc["mm_token_type_ids"][0].contiguous()
        case[f"row{r}.pixel_values"] = enc["pixel_values"].contiguous()
        case[f"row{r}.image_grid_thw"] = enc["image_grid_thw"].contiguous()
        pos, delta = model.model.get_rope_index(enc["input_ids"], enc["mm_token_type_ids"], enc["image_grid_thw"])
        case[f"row{r}.position_ids"] = pos[:, 0].contiguous()
        case[f"row{r}.rope_delta"] = delta[0].contiguous()
        case[f"row{r}.logits"] = logits.contiguous()
        case[f"row{r}.generated"] = gen.contiguous()
        with torch.no_grad():
            case[f"row{r}.tied_logits"] = tied(**enc).logits[0].contiguous()
        row["prompt"] = text
        encs.append(enc)
    # A second end-of-sequence token, one that both rows' greedy decodes
    # reach: generate must stop there (it keeps the token; the port drops it).
    stop = int(case["row1.generated"][2])
    for r, enc in enumerate(encs):
        with torch.no_grad():
            gen = model.generate(**enc, max_new_tokens=10, do_sample=False,
                                 eos_token_id=[ids["<|im_end|>"], stop])[0, enc["input_ids"].shape[1]:]
        case[f"row{r}.generated_eos"] = gen.contiguous()
    save_file(case, os.path.join(out, "case.safetensors"))
    with open(os.path.join(out, "case.json"), "w") as fh:
        json.dump({"rows": ROWS, "specials": ids, "second_eos": stop}, fh, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
