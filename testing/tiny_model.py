"""A tiny randomly initialised Qwen3-VL (~0.2M parameters) with a locally built byte-level
tokenizer, saved as a model directory: for tests and benchmarks of the ``transformers`` backend
where no model can be downloaded. Its answers are random text (so: "no label").

    python -m testing.tiny_model /tmp/tiny-qwen3-vl     # then labeler.model=/tmp/tiny-qwen3-vl
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
            "<|image_pad|>", "<|video_pad|>"]
# Qwen's chat-template layout, in short: system/user turns, image parts as vision tokens in place.
CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}{% endfor %}{% endif %}"
    "<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}")


def build_tiny_qwen3_vl(path) -> tuple[Path, dict[str, int]]:
    """Build and save the tiny model in ``path``; returns (path, special-token ids)."""
    path = Path(path)
    import torch
    import transformers
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen3VLConfig, Qwen3VLForConditionalGeneration
    try:   # transformers 5: the PIL backend by name; 4.x: the "slow" (PIL/numpy) processor
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil as ImageProc
    except ImportError:
        from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor as ImageProc

    vocab = {ch: i for i, ch in enumerate(pre_tokenizers.ByteLevel.alphabet())}
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    v5 = int(transformers.__version__.split(".")[0]) >= 5
    # 4.x processors insist on the model's tokenizer class; 5.x takes any tokenizers-backed one
    tok_cls = PreTrainedTokenizerFast if v5 else transformers.Qwen2TokenizerFast
    hf = tok_cls(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    hf.add_special_tokens({"additional_special_tokens": SPECIALS[1:]})
    hf.chat_template = CHAT_TEMPLATE
    ids = dict(zip(SPECIALS, hf.convert_tokens_to_ids(SPECIALS)))
    images = ImageProc(patch_size=16, merge_size=2, temporal_patch_size=2,
                                      min_pixels=32 * 32, max_pixels=64 * 64)
    rope = {"rope_type": "default", "mrope_section": [8, 4, 4], "mrope_interleaved": True}
    if v5:
        rope = {"rope_parameters": {**rope, "rope_theta": 5e5}}
    else:                                    # transformers 4.x names
        rope = {"rope_scaling": rope, "rope_theta": 5e5}
    cfg = Qwen3VLConfig(
        text_config=dict(vocab_size=len(hf), hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=2, num_key_value_heads=1, head_dim=32, pad_token_id=ids["<|endoftext|>"],
                         **rope),
        vision_config=dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=16,
                           spatial_merge_size=2, temporal_patch_size=2, out_hidden_size=64,
                           num_position_embeddings=64, deepstack_visual_indexes=[0]),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"])
    torch.manual_seed(0)
    Qwen3VLForConditionalGeneration(cfg).save_pretrained(path)
    hf.save_pretrained(path)
    images.save_pretrained(path)
    (path / "processor_config.json").write_text(json.dumps({"processor_class": "Qwen3VLProcessor"}))
    return path, ids



if __name__ == "__main__":
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "tiny-qwen3-vl")
    out.mkdir(parents=True, exist_ok=True)
    print(build_tiny_qwen3_vl(out)[0])
