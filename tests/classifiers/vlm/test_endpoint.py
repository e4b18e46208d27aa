"""The OpenAI-compatible endpoint client against a real local HTTP server serving fixed answers."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from classifiers.vlm.endpoint import EndpointClient, parse_answer
from classifiers.vlm.errors import EndpointError
from classifiers.vlm.prompt import PromptSpec, fewshot_prompt
from tests.support.vlm import CLASSES, MAPPING, frames


class _Server:
    """Answers each POST with the next queued (status, body); records the requests."""

    def __init__(self) -> None:
        self.answers: list[tuple[int, Any]] = []
        self.requests: list[dict[str, Any]] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 (http.server's name)
                length = int(self.headers.get("Content-Length", 0))
                outer.requests.append({"path": self.path, "body": json.loads(self.rfile.read(length)),
                                       "auth": self.headers.get("Authorization")})
                status, body = outer.answers.pop(0) if outer.answers else (500, {"error": "no answer queued"})
                data = body.encode() if isinstance(body, str) else json.dumps(body).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args: Any) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def answer(self, content: str, logprobs: list[tuple[str, float]] | None = None, status: int = 200) -> None:
        choice: dict[str, Any] = {"index": 0, "message": {"role": "assistant", "content": content}}
        if logprobs is not None:
            choice["logprobs"] = {"content": [{"token": content, "logprob": logprobs[0][1],
                                               "top_logprobs": [{"token": t, "logprob": lp} for t, lp in logprobs]}]}
        self.answers.append((status, {"id": "x", "object": "chat.completion", "choices": [choice]}))


@pytest.fixture
def server() -> Iterator[_Server]:
    s = _Server()
    thread = threading.Thread(target=s.httpd.serve_forever, daemon=True)
    thread.start()
    yield s
    s.httpd.shutdown()
    s.httpd.server_close()


def _prompt():
    images, _ = frames(4)
    return fewshot_prompt(PromptSpec(CLASSES), {"I": [images[0]], "C": [images[1], images[2]]}, images[3]), images


def test_strict_parsing() -> None:
    assert parse_answer("C", CLASSES) == "C"
    assert parse_answer("  c.\n", CLASSES) == "C"
    for bad in ("The answer is C", "C or N", "", "X", "CC"):
        with pytest.raises(EndpointError, match="not one of the labels"):
            parse_answer(bad, CLASSES)
    with pytest.raises(EndpointError, match="not text"):
        parse_answer(None, CLASSES)


def test_client_sends_the_multi_image_prompt_and_parses_the_answer(server: _Server) -> None:
    prompt, images = _prompt()
    client = EndpointClient(server.url, model="qwen", api_key="secret")
    server.answer("N")
    label, probs = client.classify(prompt, CLASSES)
    assert label == "N" and probs.tolist() == [0, 1, 0, 0, 0, 0]
    req = server.requests[-1]
    assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer secret"
    body = req["body"]
    assert body["model"] == "qwen" and body["temperature"] == 0.0
    content = body["messages"][0]["content"]
    assert sum(part["type"] == "image_url" for part in content) == 4 and content[-1]["type"] == "image_url"
    assert any("closest to what you see" in part.get("text", "") for part in content)


def test_logprobs_become_a_distribution_over_the_labels(server: _Server) -> None:
    prompt, _ = _prompt()
    server.answer("C", logprobs=[("C", np.log(0.6)), ("N", np.log(0.2)), ("The", np.log(0.1))])
    label, probs = EndpointClient(server.url).classify(prompt, CLASSES)
    assert label == "C"
    assert probs[CLASSES.index("C")] == pytest.approx(0.75) and probs[CLASSES.index("N")] == pytest.approx(0.25)
    assert probs.sum() == pytest.approx(1.0)


def test_bad_answers_and_http_errors_are_clear(server: _Server) -> None:
    prompt, _ = _prompt()
    client = EndpointClient(server.url)
    server.answer("I think it is near the block")
    with pytest.raises(EndpointError, match="'I think it is near the block' is not one of the labels"):
        client.classify(prompt, CLASSES)
    server.answers.append((503, {"error": "overloaded"}))
    with pytest.raises(EndpointError, match="HTTP 503"):
        client.classify(prompt, CLASSES)
    server.answers.append((200, "not json"))
    with pytest.raises(EndpointError, match="not JSON"):
        client.classify(prompt, CLASSES)
    server.answers.append((200, {"choices": []}))
    with pytest.raises(EndpointError, match="no choices"):
        client.classify(prompt, CLASSES)
    with pytest.raises(EndpointError, match="request failed"):
        EndpointClient("http://127.0.0.1:9/v1", timeout=2).classify(prompt, CLASSES)
    with pytest.raises(EndpointError, match="must start with http"):
        EndpointClient("localhost:8000")


def test_fewshot_artifact_predicts_through_the_endpoint(server: _Server, tiny_vlm, tmp_path: Path) -> None:
    from classifiers.artifact import load_artifact
    from classifiers.data import LabelledFrames
    from classifiers.vlm.fewshot import build_fewshot

    images, labels = frames(12)
    out = build_fewshot(LabelledFrames(images, labels, ["train"] * 12, CLASSES, MAPPING),
                        tmp_path / "fs", vlm=tiny_vlm, shots=1)
    clf = load_artifact(out, endpoint=server.url)
    server.answer("E")
    server.answer("g")
    probs = clf.predict(images[:2])
    assert probs.argmax(1).tolist() == [CLASSES.index("E"), CLASSES.index("G")]
    sent = server.requests[-1]["body"]["messages"][0]["content"]
    assert sum(part["type"] == "image_url" for part in sent) == 6 + 1  # one exemplar per class + the query
