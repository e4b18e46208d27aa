"""Exemplar choice and the paper's multi-image prompt; constrained scoring over the label tokens."""

from __future__ import annotations

import base64
import io

import numpy as np
import pytest

from classifiers.vlm.errors import VLMError
from classifiers.vlm.prompt import (
    PAPER_INSTRUCTION,
    PAPER_MEANINGS,
    PromptSpec,
    fewshot_prompt,
    select_exemplars,
    single_image_prompt,
)
from classifiers.vlm.scoring import LabelScorer, encode
from tests.support.vlm import CLASSES, frames


def test_exemplars_highest_agreement_first_from_different_episodes() -> None:
    targets = np.array([0, 0, 0, 0, 1, 1, 2])
    agreement = np.array([0.6, 1.0, 0.9, 0.8, 0.5, 0.7, 1.0])
    episodes = ["a", "a", "a", "b", "c", "c", "d"]
    picked = select_exemplars(targets, ["I", "N", "G", "E"], 2, agreement=agreement, episodes=episodes)
    # I: best is frame 1 (ep a, 1.0); frame 2 (0.9) is also ep a, so ep b's frame 3 (0.8) comes second
    assert [e.index for e in picked["I"]] == [1, 3]
    # N: both frames are from episode c: the second place is filled from a used episode
    assert [e.index for e in picked["N"]] == [5, 4]
    assert [e.index for e in picked["G"]] == [6]
    assert picked["E"] == []
    # only the training split is eligible
    eligible = np.array([True, False, True, True, True, True, True])
    picked = select_exemplars(targets, ["I", "N", "G", "E"], 3, agreement=agreement, episodes=episodes,
                              eligible=eligible)
    assert [e.index for e in picked["I"]] == [2, 3, 0]  # frame 1 is not eligible
    with pytest.raises(VLMError, match="at least 1"):
        select_exemplars(targets, ["I", "N", "G", "E"], 0)


def test_soft_labels_give_agreement_when_none_is_given() -> None:
    soft = np.array([[0.5, 0.5, 0], [0.9, 0.1, 0], [0.2, 0.0, 0.8]])
    picked = select_exemplars(soft, ["I", "N", "G"], 1)
    assert [e.index for e in picked["I"]] == [1] and picked["I"][0].agreement == pytest.approx(0.9)
    assert [e.index for e in picked["G"]] == [2]


def test_fewshot_prompt_images_in_order_query_last_and_paper_text() -> None:
    images, _ = frames(8)
    spec = PromptSpec(CLASSES)
    exemplars = {"I": [images[0], images[1]], "N": [images[2]], "C": [images[3], images[4], images[5]]}
    query = images[7]
    prompt = fewshot_prompt(spec, exemplars, query)
    order = [v for kind, v in prompt.parts if kind == "image"]
    assert order == list(range(7))  # 6 exemplars + the query, in message order
    expected = [images[0], images[1], images[2], images[3], images[4], images[5], query]
    assert all(np.array_equal(a, b) for a, b in zip(prompt.images, expected, strict=True))
    assert prompt.parts[-1] == ("image", 6)  # the query frame is the last part
    text = prompt.text()
    assert PAPER_INSTRUCTION in text
    for label in CLASSES:
        assert f"{label} = {PAPER_MEANINGS[label]}" in text
    assert "Label G (grab): no sample image." in text
    assert text.index("Label I") < text.index("Label N") < text.index("Label C") < text.rindex("<image>")
    assert text.count("<image>") == 7
    # the OpenAI rendering carries the same images as PNG data URLs, query last
    content = prompt.openai_messages()[0]["content"]
    urls = [c["image_url"]["url"] for c in content if c["type"] == "image_url"]
    assert len(urls) == 7 and content[-1]["type"] == "image_url"
    from PIL import Image

    last = np.asarray(Image.open(io.BytesIO(base64.b64decode(urls[-1].split(",", 1)[1]))))
    assert np.array_equal(last, query)


def test_prompt_spec_needs_a_meaning_for_unknown_labels() -> None:
    with pytest.raises(VLMError, match="no meaning for labels \\['X'\\]"):
        PromptSpec(["I", "X"])
    spec = PromptSpec(["I", "X"], {"X": "something else"})
    assert spec.meanings == {"I": "initialize", "X": "something else"}


def test_chat_rendering_puts_the_query_tokens_last(tiny_vlm) -> None:
    images, _ = frames(4)
    spec = PromptSpec(CLASSES)
    prompt = fewshot_prompt(spec, {"I": [images[0]], "N": [images[1], images[2]]}, images[3])
    enc = encode(tiny_vlm.processor, [prompt], "cpu")
    ids = enc["input_ids"][0].tolist()
    tok = tiny_vlm.processor.tokenizer
    pad = tok.convert_tokens_to_ids("<|image_pad|>")
    start = tok.convert_tokens_to_ids("<|vision_start|>")
    assert ids.count(start) == 4 and ids.count(pad) == 4 * 4  # 4 images of 4 tokens each (56x56 budget)
    assert enc["image_grid_thw"].shape[0] == 4
    text = tok.decode(ids)
    assert text.rstrip().endswith("<|im_start|>assistant")
    assert text.rindex("<|vision_start|>") > text.rindex("Image to classify:")
    assert PAPER_INSTRUCTION in text


def test_scoring_is_a_distribution_over_the_labels(tiny_vlm) -> None:
    import torch

    images, _ = frames(3)
    spec = PromptSpec(CLASSES)
    prompts = [fewshot_prompt(spec, {"I": [images[0]]}, q) for q in images] + [single_image_prompt(spec, images[0])]
    scorer = LabelScorer(tiny_vlm, CLASSES, batch_size=4)
    probs = scorer.probs(prompts)
    assert probs.shape == (4, len(CLASSES))
    assert np.allclose(probs.sum(1), 1.0, atol=1e-6) and (probs > 0).all()
    # the same numbers from a plain forward pass of one prompt: label-token logits at the last position
    enc = encode(tiny_vlm.processor, prompts[-1:], "cpu")
    with torch.no_grad():
        logits = tiny_vlm.model(**enc).logits[0, -1]
    ids = [tiny_vlm.processor.tokenizer.convert_tokens_to_ids(c) for c in CLASSES]
    expected = torch.softmax(logits[ids], 0).numpy()
    assert np.allclose(probs[-1], expected, atol=1e-5)
    # left padding: scoring in a batch gives the same as one at a time
    assert np.allclose(LabelScorer(tiny_vlm, CLASSES, batch_size=1).probs(prompts), probs, atol=1e-5)
