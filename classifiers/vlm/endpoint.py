"""Client for an OpenAI-compatible chat endpoint (e.g. a vLLM server hosting Qwen2.5-VL).

Optional: the local model is the default. The answer is parsed strictly: after trimming whitespace and one
trailing period it must be one of the labels (case-insensitive when that is unambiguous), else EndpointError.
When the server returns token log-probabilities, the label probabilities come from the first answer token's
top log-probabilities (softmax over the labels found); otherwise the parsed answer gets probability 1.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from classifiers.vlm.errors import EndpointError
from classifiers.vlm.prompt import Prompt

API_KEY_ENV = "DASIP_VLM_API_KEY"


def parse_answer(text: Any, classes: Sequence[str]) -> str:
    """The label an answer names; EndpointError for anything else."""
    if not isinstance(text, str):
        raise EndpointError(f"endpoint answer is not text: {text!r}")
    s = text.strip()
    if s.endswith("."):
        s = s[:-1].rstrip()
    if s in classes:
        return s
    folded = {c.lower(): c for c in classes}
    if len(folded) == len(classes) and s.lower() in folded:
        return folded[s.lower()]
    shown = text if len(text) <= 80 else text[:77] + "..."
    raise EndpointError(f"endpoint answer {shown!r} is not one of the labels {list(classes)}")


def chat_url(url: str) -> str:
    u = url.rstrip("/")
    if u.endswith("/chat/completions"):
        return u
    return u + "/chat/completions" if u.endswith("/v1") else u + "/v1/chat/completions"


class EndpointClient:
    """``classify(prompt, classes) -> (label, probs)`` through POST {url}/v1/chat/completions."""

    def __init__(self, url: str, model: str = "default", api_key: str | None = None, timeout: float = 60.0,
                 max_tokens: int = 4, top_logprobs: int = 20) -> None:
        if not url.startswith(("http://", "https://")):
            raise EndpointError(f"endpoint URL {url!r} must start with http:// or https://")
        self.url = chat_url(url)
        self.model = model
        self.api_key = api_key if api_key is not None else os.environ.get(API_KEY_ENV)
        self.timeout = timeout
        self.max_tokens = max_tokens
        self.top_logprobs = top_logprobs

    def request_body(self, prompt: Prompt) -> dict[str, Any]:
        return {
            "model": self.model,
            "messages": prompt.openai_messages(),
            "max_tokens": self.max_tokens,
            "temperature": 0.0,
            "logprobs": True,
            "top_logprobs": self.top_logprobs,
        }

    def complete(self, prompt: Prompt) -> dict[str, Any]:
        import httpx

        headers = {"Authorization": f"Bearer {self.api_key}"} if self.api_key else {}
        try:
            resp = httpx.post(self.url, json=self.request_body(prompt), headers=headers, timeout=self.timeout)
        except httpx.HTTPError as exc:
            raise EndpointError(f"{self.url}: request failed ({type(exc).__name__}: {exc})") from None
        if resp.status_code != 200:
            raise EndpointError(f"{self.url}: HTTP {resp.status_code}: {resp.text[:200]}")
        try:
            data = resp.json()
        except ValueError:
            raise EndpointError(f"{self.url}: the response is not JSON: {resp.text[:200]!r}") from None
        if not isinstance(data, dict):
            raise EndpointError(f"{self.url}: the response is not a JSON object")
        return data

    def classify(self, prompt: Prompt, classes: Sequence[str]) -> tuple[str, np.ndarray]:
        data = self.complete(prompt)
        try:
            choice = data["choices"][0]
            text = choice["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise EndpointError(f"{self.url}: the response has no choices[0].message.content") from None
        label = parse_answer(text, classes)
        probs = _label_probs(choice.get("logprobs"), classes)
        if probs is None or int(np.argmax(probs)) != list(classes).index(label):
            # No usable log-probabilities (or they disagree with the text): the parsed answer is the prediction.
            probs = np.zeros(len(classes), dtype=np.float32)
            probs[list(classes).index(label)] = 1.0
        return label, probs


def _label_probs(logprobs: Any, classes: Sequence[str]) -> np.ndarray | None:
    try:
        top = logprobs["content"][0]["top_logprobs"]
    except (KeyError, IndexError, TypeError):
        return None
    best: dict[str, float] = {}
    for item in top if isinstance(top, list) else []:
        try:
            tok, lp = str(item["token"]).strip(), float(item["logprob"])
        except (KeyError, TypeError, ValueError):
            continue
        if tok in classes and math.isfinite(lp):
            best[tok] = max(best.get(tok, -math.inf), lp)
    if not best:
        return None
    lps = np.array([best.get(c, -math.inf) for c in classes], dtype=np.float64)
    e = np.exp(lps - lps.max())
    return (e / e.sum()).astype(np.float32)
