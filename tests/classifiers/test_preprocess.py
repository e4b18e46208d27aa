"""The preprocessing shared by training and inference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from classifiers.preprocess import ImageError, Preprocessing, add_noise, channel_stats, prepare


def test_equalisation_is_per_channel_and_per_image() -> None:
    rng = np.random.default_rng(0)
    img = np.stack([rng.integers(100, 120, (32, 32)), rng.integers(0, 256, (32, 32)),
                    np.full((32, 32), 7)], axis=-1).astype(np.uint8)
    out = prepare(img[None], 32)[0]
    # the narrow red channel is spread over the whole range, the constant blue one is left alone
    assert int(out[0].min()) < 20 and int(out[0].max()) == 255
    assert torch.all(out[2] == 7)
    # each channel on its own: equalising red alone gives the same red
    red_only = np.repeat(img[..., :1], 3, axis=-1)
    assert torch.equal(prepare(red_only[None], 32)[0, 0], out[0])
    # per image: the batch neighbour does not change the result
    other = rng.integers(0, 256, (32, 32, 3)).astype(np.uint8)
    assert torch.equal(prepare(np.stack([img, other]), 32)[0], out)


def test_resize_and_lists_of_sizes() -> None:
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (96, 96, 3)).astype(np.uint8)
    b = rng.integers(0, 256, (40, 70, 3)).astype(np.uint8)
    batch = prepare([a, b], 32)
    assert batch.shape == (2, 3, 32, 32) and batch.dtype == torch.uint8
    assert torch.equal(batch[0], prepare(a[None], 32)[0])
    assert torch.equal(prepare(a[None], 96, equalize=False)[0], torch.from_numpy(a).permute(2, 0, 1))


def test_normalisation_uses_the_stored_statistics() -> None:
    pre = Preprocessing(image_size=8, mean=[0.1, 0.2, 0.3], std=[0.5, 0.25, 1.0])
    x = torch.full((1, 3, 8, 8), 255, dtype=torch.uint8)
    y = pre.normalize(x)
    assert y[0, :, 0, 0].tolist() == pytest.approx([(1 - 0.1) / 0.5, (1 - 0.2) / 0.25, (1 - 0.3) / 1.0])
    assert Preprocessing.from_dict(pre.to_dict()) == pre
    mean, std = channel_stats(torch.stack([torch.zeros(3, 4, 4), torch.full((3, 4, 4), 255.0)]).to(torch.uint8))
    assert mean == pytest.approx([0.5] * 3) and std == pytest.approx([0.5] * 3)


@pytest.mark.parametrize(
    ("images", "message"),
    [
        (np.zeros((2, 8, 8, 3), np.float32), "expected uint8"),
        (np.zeros((2, 8, 8), np.uint8), r"expected shape \(B, H, W, 3\)"),
        (np.zeros((0, 8, 8, 3), np.uint8), "empty batch"),
        ([], "empty batch"),
        ([np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8, 4), np.uint8)], r"image 1: expected shape"),
    ],
)
def test_bad_images_are_refused(images: object, message: str) -> None:
    with pytest.raises(ImageError, match=message):
        prepare(images, 16)  # type: ignore[arg-type]


def test_bad_preprocessing_fields_are_refused() -> None:
    with pytest.raises(ValueError, match="preprocessing"):
        Preprocessing.from_dict({"image_size": 4})
    with pytest.raises(ValueError, match="unknown resize"):
        Preprocessing.from_dict({"image_size": 32, "resize": "nearest"})


def test_noise_is_seeded_clipped_and_zero_at_sigma_zero() -> None:
    img = np.full((2, 8, 8, 3), 128, np.uint8)
    assert np.array_equal(add_noise(img, 0.0), img)
    a, b = add_noise(img, 0.15, seed=42), add_noise(img, 0.15, seed=42)
    assert np.array_equal(a, b) and not np.array_equal(a, add_noise(img, 0.15, seed=1))
    assert abs(float((a.astype(float) - 128).std()) / 255 - 0.15) < 0.03
    extreme = add_noise(img, 2.0)
    assert extreme.dtype == np.uint8 and ((extreme == 0) | (extreme == 255)).mean() > 0.6
    listed = add_noise([img[0], img[1, :4]], 0.05)
    assert [x.shape for x in listed] == [(8, 8, 3), (4, 8, 3)]
