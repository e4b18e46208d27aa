"""Motion context: the steps around a frame from the episode store, at the recorded rate, and their images."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from tests.support.app import client_for


def test_a_clip_is_the_second_around_the_frame_at_the_recorded_rate(app, toy_project, tokens) -> None:
    a1 = client_for(app, tokens["a1"])
    first = a1.get("/api/projects/toy/next").json()
    episode = first["episode"]["id"]
    clip = a1.get(f"/api/episodes/{episode}/clip?center=10").json()
    assert (clip["fps"], clip["start"], clip["stop"]) == (10.0, 0, 20)  # the toy store records 10 steps a second
    assert [s["index"] for s in clip["steps"]] == list(range(21))
    assert clip["steps"][0]["offset_s"] == -1.0 and clip["steps"][20]["offset_s"] == 1.0
    assert clip["steps"][10]["image_url"] == f"/api/episodes/{episode}/steps/10/image"
    end = a1.get(f"/api/episodes/{episode}/clip?center=39&seconds=0.5").json()
    assert (end["start"], end["stop"]) == (34, 39)  # cut at the episode's end
    for bad, status in (("center=40", 404), ("center=-1", 422), ("center=5&seconds=9", 422), ("", 422)):
        r = a1.get(f"/api/episodes/{episode}/clip?{bad}")
        assert r.status_code == status and isinstance(r.json()["detail"], str), bad
    assert a1.get("/api/episodes/99999/clip?center=0").status_code == 404


def test_step_images_come_from_the_episode_store(app, toy_project, tokens) -> None:
    a1 = client_for(app, tokens["a1"])
    episode = a1.get("/api/projects/toy/episodes").json()[1]["id"]
    r = a1.get(f"/api/episodes/{episode}/steps/7/image")  # step 7 is no sampled frame (every 5th is)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    pixels = np.asarray(Image.open(io.BytesIO(r.content)).convert("RGB"))
    assert pixels.shape == (32, 32, 3)
    assert int(pixels[0, 0, 0]) == 7 * 6 and int(pixels[0, 0, 1]) == 40  # red = step * 6, green = episode * 40
    assert int(pixels[7, 3, 2]) == 255  # the blue line sits on row t
    etag = r.headers["etag"]
    assert a1.get(f"/api/episodes/{episode}/steps/7/image", headers={"If-None-Match": etag}).status_code == 304
    assert a1.get(f"/api/episodes/{episode}/steps/40/image").status_code == 404
    assert a1.get(f"/api/episodes/{episode}/steps/-1/image").status_code in (404, 422)
    assert client_for(app).get(f"/api/episodes/{episode}/steps/7/image").status_code == 401
