"""classifiers.uncertainty: top label, confidence and margin per row; batched prediction keeps the order."""

from __future__ import annotations

import numpy as np
import pytest

from classifiers.uncertainty import predict_in_batches, score


def test_score_top_label_confidence_margin_and_measures() -> None:
    rows = score(np.array([[0.1, 0.7, 0.2], [0.45, 0.1, 0.45], [1.0, 0.0, 0.0]]), ["I", "N", "C"])
    assert [r.label for r in rows] == ["N", "I", "I"]  # a tie goes to the first class
    assert rows[0].confidence == pytest.approx(0.7) and rows[0].margin == pytest.approx(0.5)
    assert rows[1].margin == 0.0 and rows[1].uncertainty("margin") == 1.0
    assert rows[1].uncertainty("uncertainty") == pytest.approx(0.55)
    assert rows[2].uncertainty("uncertainty") == 0.0 and rows[0].probs == {"I": 0.1, "N": 0.7, "C": 0.2}
    assert score(np.array([[1.0]]), ["I"])[0].margin == 1.0  # one class: the margin is the probability
    with pytest.raises(ValueError, match="do not match"):
        score(np.ones((2, 3)) / 3, ["I", "N"])
    with pytest.raises(ValueError, match="measure"):
        rows[0].uncertainty("entropy")


def test_predict_in_batches_covers_every_image_in_order() -> None:
    seen: list[int] = []

    def predict(batch: list[np.ndarray]) -> np.ndarray:
        assert len(batch) <= 4
        return np.array([[float(im[0, 0, 0]), 1.0] for im in batch])

    images = (np.full((2, 2, 3), i, np.uint8) for i in range(10))
    out = predict_in_batches(predict, images, batch=4, on_batch=seen.append)
    assert out[:, 0].tolist() == list(range(10)) and seen == [4, 8, 10]
    assert predict_in_batches(predict, iter([]), batch=4).shape == (0, 0)
