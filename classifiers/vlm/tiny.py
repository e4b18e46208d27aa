"""A tiny, randomly initialised Qwen2.5-VL built offline into a folder, for tests and benchmarks.

The folder is written with ``save_pretrained`` and read back through the real
``AutoProcessor.from_pretrained`` / ``AutoModelForImageTextToText.from_pretrained`` code paths, so everything that
runs on it runs on a downloaded Qwen2.5-VL folder too. Its weights are random: predictions mean nothing until a
LoRA adapter has been trained on it.

Sizes: text hidden 64 (2 layers, 4 heads of 16), vision hidden 32 (2 blocks), byte-level BPE vocabulary of about
600 tokens; every image becomes 56x56 pixels = 4 tokens after the 2x2 merge. Building takes about a second.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from classifiers.atomic import atomic_path

# Qwen2.5-VL's special tokens, in the order of the real tokenizer (their ids there are 151643...).
SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

# Qwen's pre-tokenisation: letters, single digits, punctuation runs and newlines are split apart, so a label letter
# right after "assistant\n" is its own pre-token.
_PRETOKENIZE_REGEX = (
    r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"""
)

# A ChatML template in Qwen2.5-VL's style: a default system turn, and each image part of a message becomes
# <|vision_start|><|image_pad|><|vision_end|> (the processor expands the pad to the image's token count).
CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{%- if loop.first and message['role'] != 'system' -%}"
    "{{ '<|im_start|>system\\nYou are a helpful assistant.<|im_end|>\\n' }}"
    "{%- endif -%}"
    "{{ '<|im_start|>' + message['role'] + '\\n' }}"
    "{%- if message['content'] is string -%}"
    "{{ message['content'] }}"
    "{%- else -%}"
    "{%- for part in message['content'] -%}"
    "{%- if part['type'] == 'image' or 'image' in part or 'image_url' in part -%}"
    "{{ '<|vision_start|><|image_pad|><|vision_end|>' }}"
    "{%- elif part['type'] == 'text' -%}"
    "{{ part['text'] }}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- endif -%}"
    "{{ '<|im_end|>\\n' }}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}"
    "{{ '<|im_start|>assistant\\n' }}"
    "{%- endif -%}"
)

_CORPUS = (
    "You are a helpful assistant.",
    "These are sample images of robot states, each with its label.",
    "Label I means initialize: the robot is far from the objects.",
    "Label N means near: the robot is close to an object.",
    "Label G means grab: the robot grasps an object and moves it.",
    "Label S means stochastic exploration: a precise placement that needs some exploration.",
    "Label C means continuous pushing: the robot pushes an object without grasping.",
    "Label E means end state: the task is done.",
    "simply pick the label from the sample images you see in prompt and tell me which one is closest to what "
    "you see",
    "Answer with the label letter only. Image to classify:",
    "Which difficulty category is this frame? The robot pushes the T block to the goal.",
    "The quick brown fox jumps over the lazy dog. 0 1 2 3 4 5 6 7 8 9",
)


def _train_tokenizer(vocab_size: int):
    """A byte-level BPE (every single byte is a token, so each ASCII label letter is one token)."""
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(_PRETOKENIZE_REGEX), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        special_tokens=[],
        show_progress=False,
    )
    tok.train_from_iterator(list(_CORPUS) * 4, trainer=trainer)
    model = json.loads(tok.to_str())["model"]
    return model["vocab"], model["merges"]


def build_tiny_qwen25vl(out: str | os.PathLike[str], seed: int = 0, vocab_size: int = 600,
                        pixels: int = 56 * 56) -> Path:
    """Write a tiny random Qwen2.5-VL (config, weights, tokenizer, processor) to ``out``; returns the folder.

    ``pixels`` is the image processor's fixed pixel budget: 56*56 (4 tokens an image) keeps tests fast,
    224*224 (64 tokens) is the paper's training resolution. Written to a temporary folder beside ``out`` and
    renamed, so ``out`` is complete or absent. An existing ``out`` is replaced.
    """
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tokenizer, ids = _tokenizer(vocab_size)
    processor = _processor(tokenizer, pixels)
    model = _model(_config(len(tokenizer), ids), seed, ids)

    with atomic_path(out, folder=True) as tmp:
        model.save_pretrained(tmp)
        processor.save_pretrained(tmp)
    return out


def _tokenizer(vocab_size: int) -> tuple[Any, dict[str, int]]:
    """The byte-level BPE tokenizer with Qwen's special tokens, and their ids."""
    from transformers import Qwen2Tokenizer

    vocab, merges = _train_tokenizer(vocab_size)
    tokenizer = Qwen2Tokenizer(vocab=vocab, merges=[tuple(m) if isinstance(m, list) else m for m in merges])
    tokenizer.add_special_tokens({"additional_special_tokens": list(SPECIAL_TOKENS[1:])})
    tokenizer.pad_token = "<|endoftext|>"
    tokenizer.eos_token = "<|im_end|>"
    tokenizer.padding_side = "right"
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    if None in ids.values() or len(set(ids.values())) != len(SPECIAL_TOKENS):
        raise RuntimeError(f"tiny tokenizer lost special tokens: {ids}")
    return tokenizer, ids


def _processor(tokenizer: Any, pixels: int) -> Any:
    from transformers import Qwen2_5_VLProcessor, Qwen2VLImageProcessor, Qwen2VLVideoProcessor

    # 56x56 pixels -> a 4x4 grid of 14-pixel patches -> 4 tokens after the 2x2 merge.
    image_processor = Qwen2VLImageProcessor(min_pixels=pixels, max_pixels=pixels)
    video_processor = Qwen2VLVideoProcessor(min_pixels=pixels, max_pixels=pixels)
    return Qwen2_5_VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        chat_template=CHAT_TEMPLATE,
    )


def _config(vocab: int, ids: dict[str, int]) -> Any:
    """Two text layers of width 64, a two-block vision tower whose output is the text width, the token ids of
    this tokenizer."""
    from transformers import Qwen2_5_VLConfig

    text_hidden, heads = 64, 4
    head_dim = text_hidden // heads
    config = Qwen2_5_VLConfig(
        text_config={
            "vocab_size": vocab,
            "hidden_size": text_hidden,
            "intermediate_size": 128,
            "num_hidden_layers": 2,
            "num_attention_heads": heads,
            "num_key_value_heads": 2,
            "max_position_embeddings": 1024,
            "max_window_layers": 2,
            # mrope splits head_dim/2 rotary frequencies over (time, height, width)
            "rope_parameters": {"rope_type": "default", "rope_theta": 1_000_000.0, "mrope_section": [2, 3, 3]},
            "bos_token_id": ids["<|endoftext|>"],
            "eos_token_id": ids["<|im_end|>"],
            "pad_token_id": ids["<|endoftext|>"],
        },
        vision_config={
            "depth": 2,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "patch_size": 14,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "window_size": 56,
            "fullatt_block_indexes": [1],
            "out_hidden_size": text_hidden,
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )
    if head_dim // 2 != sum(config.text_config.rope_parameters["mrope_section"]):
        raise RuntimeError("mrope_section must sum to head_dim / 2")
    return config


def _model(config: Any, seed: int, ids: dict[str, int]) -> Any:
    import torch
    from transformers import AutoModelForImageTextToText

    torch.manual_seed(seed)
    model = AutoModelForImageTextToText.from_config(config)
    # After the final RMSNorm the hidden state has a fixed size, so with the default init (std 0.02) no logit can
    # move more than about 1 from the rest and nothing trains in a few dozen steps. A larger LM head gives the
    # tiny model the logit range of a real one.
    with torch.no_grad():
        model.lm_head.weight.normal_(0.0, 0.25)
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    return model
