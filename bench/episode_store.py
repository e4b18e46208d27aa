"""Benchmark of the episode store: write throughput, random frame and window reads, one-call loading,
the image codec choice, and the LeRobot video round-trip error.

    .venv/bin/python bench/episode_store.py [--episodes 100] [--steps 150] [--size 256]

Frames are synthetic Push-T-like renders (flat background, a moving grey T and a blue disk, drawn with
OpenCV) so that compression behaves as on rendered frames, not as on noise. Writes bench/out/episode_store.json
and bench/out/episode_store.md and prints the table. Read times are medians per call (the machine is shared).
Single process; zarr's own I/O threads as configured.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import zarr  # noqa: E402
from numcodecs import Blosc  # noqa: E402

from policy.episodes import EpisodeStore, EpisodeWriter  # noqa: E402
from policy.episodes.importers import import_lerobot  # noqa: E402
from policy.episodes.lerobot import export_lerobot  # noqa: E402


def render_episode(rng: np.random.Generator, steps: int, size: int) -> np.ndarray:
    """A T that drifts and turns and a disk that moves towards it, on a light background."""
    s = size / 96.0
    frames = np.empty((steps, size, size, 3), np.uint8)
    t_xy = rng.uniform(30, 66, 2)
    t_ang = rng.uniform(0, np.pi)
    agent = rng.uniform(10, 86, 2)
    for i in range(steps):
        img = np.full((size, size, 3), (235, 235, 235), np.uint8)
        cv2.rectangle(img, (int(4 * s), int(4 * s)), (int(92 * s), int(92 * s)), (200, 200, 200), max(1, int(s)))
        c, sn = np.cos(t_ang), np.sin(t_ang)
        rot = np.array([[c, -sn], [sn, c]])
        bar = np.array([[-12, -3], [12, -3], [12, 3], [-12, 3]], float)
        stem = np.array([[-3, 3], [3, 3], [3, 20], [-3, 20]], float)
        for poly in (bar, stem):
            pts = ((poly @ rot.T) + t_xy) * s
            cv2.fillPoly(img, [pts.astype(np.int32)], (110, 110, 120), lineType=cv2.LINE_AA)
        cv2.circle(img, tuple((agent * s).astype(int)), int(4 * s), (200, 90, 40), -1, lineType=cv2.LINE_AA)
        frames[i] = img
        agent += np.clip(t_xy - agent, -1.5, 1.5) + rng.normal(0, 0.3, 2)
        if np.linalg.norm(t_xy - agent) < 12:
            t_xy += rng.normal(0, 0.4, 2)
            t_ang += rng.normal(0, 0.02)
    return frames


def make_episode(rng: np.random.Generator, steps: int, size: int) -> dict[str, np.ndarray]:
    return {
        "img": render_episode(rng, steps, size),
        "state": rng.normal(size=(steps, 5)).astype(np.float32),
        "action": np.cumsum(rng.normal(size=(steps, 2)), 0).astype(np.float32),
        "reward": rng.random(steps).astype(np.float32),
        "success": np.arange(steps) == steps - 1,
        "phase": np.minimum(np.arange(steps) * 6 // steps, 5).astype(np.uint8),
        "sim_state": rng.normal(size=(steps, 10)).astype(np.float32),
    }


def timed(fn, n: int) -> float:
    """Median milliseconds per call over n calls: the machine is shared, and the median ignores the calls
    that another process's burst slowed down."""
    times = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t
    return float(np.median(times)) * 1000


def folder_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 2**20


def codec_comparison(frames: np.ndarray, work: Path, rng: np.random.Generator) -> list[dict]:
    """The same frames under other compressors and chunkings: why the store uses zstd and one frame a chunk."""
    rows = []
    options = [
        ("blosc zstd-3, no shuffle, 1 frame/chunk (used)", Blosc(cname="zstd", clevel=3, shuffle=Blosc.NOSHUFFLE), 1),
        ("blosc lz4, no shuffle, 1 frame/chunk", Blosc(cname="lz4", clevel=5, shuffle=Blosc.NOSHUFFLE), 1),
        ("blosc zstd-3, bit shuffle, 1 frame/chunk", Blosc(cname="zstd", clevel=3, shuffle=Blosc.BITSHUFFLE), 1),
        ("no compression, 1 frame/chunk", None, 1),
        ("blosc zstd-3, no shuffle, 16 frames/chunk", Blosc(cname="zstd", clevel=3, shuffle=Blosc.NOSHUFFLE), 16),
    ]
    n = len(frames)
    arrays = []
    for k, (name, comp, per_chunk) in enumerate(options):
        path = work / f"codec-{k}.zarr"
        t = time.perf_counter()
        arr = zarr.create_array(
            str(path), shape=frames.shape, chunks=(per_chunk, *frames.shape[1:]), dtype=np.uint8,
            compressors=comp, zarr_format=2, fill_value=0,
        )
        arr[...] = frames
        write_ms = (time.perf_counter() - t) / n * 1000
        arrays.append(zarr.open_array(str(path), mode="r"))
        rows.append({"layout": name, "MB per 1000 frames": round(folder_mb(path) / n * 1000, 1),
                     "write ms/frame": round(write_ms, 3)})
    # reads interleaved across the layouts, so that a burst of outside load hits them all alike
    times = np.empty((len(options), 400))
    for j, i in enumerate(rng.integers(0, n, 400).tolist()):
        for k, arr in enumerate(arrays):
            t = time.perf_counter()
            arr[i]
            times[k, j] = time.perf_counter() - t
    for k, row in enumerate(rows):
        row["random frame read ms"] = round(float(np.median(times[k])) * 1000, 3)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--reads", type=int, default=2000)
    ap.add_argument("--export-episodes", type=int, default=10, help="episodes in the LeRobot round trip")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    work = Path(tempfile.mkdtemp(prefix="episode-bench-", dir=args.work))
    out_dir = Path(__file__).resolve().parent / "out"
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        # frames are rendered before timing so that the write figure is the store's, not OpenCV's
        pool = [make_episode(rng, args.steps, args.size) for _ in range(min(args.episodes, 10))]
        ds = work / "ds"
        t = time.perf_counter()
        with EpisodeWriter(ds, attrs={"env": "pusht", "fps": 10}) as w:
            for i in range(args.episodes):
                w.add_episode(pool[i % len(pool)], info={"seed": i})
        write_s = time.perf_counter() - t
        n_steps = args.episodes * args.steps
        raw_mb = n_steps * args.size * args.size * 3 / 2**20
        disk_mb = folder_mb(ds)

        t = time.perf_counter()
        store = EpisodeStore.open(ds)
        open_ms = (time.perf_counter() - t) * 1000
        eps = rng.integers(0, store.n_episodes, args.reads)
        ts = rng.integers(0, args.steps, args.reads)
        it = iter(zip(eps.tolist(), ts.tolist(), strict=True))
        frame_ms = timed(lambda: store.frame(*next(it)), args.reads)
        it = iter(zip(eps.tolist(), (ts - 1).tolist(), strict=True))
        img_window_ms = timed(lambda: store.window("img", *next(it), 2), args.reads)

        cold = EpisodeStore.open(ds)
        t = time.perf_counter()
        cold.window("action", 0, 0, 16)
        first_window_ms = (time.perf_counter() - t) * 1000
        it = iter(zip(eps.tolist(), (ts - 8).tolist(), strict=True))
        act_window_ms = timed(lambda: store.window("action", *next(it), 16), args.reads)
        fresh = EpisodeStore.open(ds)
        t = time.perf_counter()
        loaded = fresh.load()
        load_ms = (time.perf_counter() - t) * 1000

        # LeRobot export + import: time and the codec's pixel error
        k = min(args.export_episodes, args.episodes)
        small = work / "small"
        with EpisodeWriter(small, attrs={"env": "pusht", "fps": 10}) as w:
            for i in range(k):
                w.add_episode(pool[i % len(pool)], info={"seed": i})
        t = time.perf_counter()
        export_lerobot(small, work / "lr")
        export_s = time.perf_counter() - t
        t = time.perf_counter()
        back = import_lerobot(work / "lr", work / "back")
        import_s = time.perf_counter() - t
        src = EpisodeStore.open(small)
        a = np.asarray(src.array("img")[...]).astype(np.int16)
        b = np.asarray(back.array("img")[...]).astype(np.int16)
        mae = float(np.abs(a - b).mean())
        p99 = float(np.percentile(np.abs(a - b), 99))
        lowdim_equal = all(np.array_equal(src.array(key)[...], back.array(key)[...]) for key in src.lowdim_keys)
        video_mb = folder_mb(work / "lr" / "videos")

        sample = np.concatenate([p["img"] for p in pool[:10]])[:1500]
        codecs = codec_comparison(sample, work, rng)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    results = {
        "dataset": {"episodes": args.episodes, "steps_per_episode": args.steps, "image_size": args.size,
                    "steps": n_steps, "raw_image_MB": round(raw_mb, 1), "store_MB": round(disk_mb, 1)},
        "write": {"seconds": round(write_s, 2), "steps_per_s": round(n_steps / write_s, 1),
                  "raw_MB_per_s": round(raw_mb / write_s, 1)},
        "open_ms": round(open_ms, 2),
        "random_frame_read_ms": round(frame_ms, 3),
        "random_img_window_2_ms": round(img_window_ms, 3),
        "first_action_window_ms_cold": round(first_window_ms, 2),
        "random_action_window_16_ms": round(act_window_ms, 4),
        "load_all_lowdim_ms": round(load_ms, 2),
        "load_all_lowdim_MB": round(sum(v.nbytes for v in loaded.values()) / 2**20, 2),
        "lerobot_roundtrip": {"episodes": k, "export_s": round(export_s, 2), "import_s": round(import_s, 2),
                              "video_MB": round(video_mb, 2), "image_mean_abs_error": round(mae, 3),
                              "image_p99_abs_error": p99, "lowdim_equal": lowdim_equal},
        "codecs": codecs,
        "threads": os.environ.get("OMP_NUM_THREADS", "unset"),
    }
    rows = [
        ("dataset", f"{args.episodes} episodes x {args.steps} steps, {args.size}x{args.size} frames "
                    f"({raw_mb:.0f} MB raw -> {disk_mb:.0f} MB on disk)"),
        ("write (EpisodeWriter)", f"{n_steps / write_s:.0f} steps/s, {raw_mb / write_s:.0f} MB/s raw"),
        ("open", f"{open_ms:.1f} ms"),
        ("random frame read (store.frame)", f"{frame_ms:.3f} ms"),
        ("random image window, 2 frames", f"{img_window_ms:.3f} ms"),
        ("first action window on a fresh store (loads all low-dim)", f"{first_window_ms:.2f} ms"),
        ("random action window, 16 steps", f"{act_window_ms:.4f} ms"),
        ("load every low-dim array (store.load)", f"{load_ms:.1f} ms for {results['load_all_lowdim_MB']} MB"),
        (f"LeRobot export / import, {k} episodes", f"{export_s:.2f} s / {import_s:.2f} s, video {video_mb:.1f} MB"),
        ("LeRobot video round trip, pixel error", f"mean {mae:.2f}, p99 {p99:.0f} grey levels (libx264 crf 18); "
                                                   f"low-dim arrays equal: {lowdim_equal}"),
    ]
    md = ["| measure | value |", "| --- | --- |", *[f"| {a} | {b} |" for a, b in rows], "",
          f"| image layout ({len(sample)} frames of {args.size}x{args.size}) | MB per 1000 frames | write ms/frame | random frame read ms |",
          "| --- | --- | --- | --- |",
          *[f"| {c['layout']} | {c['MB per 1000 frames']} | {c['write ms/frame']} | {c['random frame read ms']} |"
            for c in codecs]]
    table = "\n".join(md)
    (out_dir / "episode_store.json").write_text(json.dumps(results, indent=2))
    (out_dir / "episode_store.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
