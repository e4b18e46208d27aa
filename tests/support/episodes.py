"""Small episode data and foreign-format files written by hand (h5py, pyarrow, PyAV, zarr, PIL)."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import cv2
import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from PIL import Image

from policy.episodes import EpisodeWriter


def frames(n: int, size: int = 32, seed: int = 0) -> np.ndarray:
    """Smooth synthetic frames (a moving disk on a flat background): video codecs treat them like renders."""
    rng = np.random.default_rng(seed)
    x0, y0 = rng.integers(4, size - 4, 2)
    out = np.empty((n, size, size, 3), np.uint8)
    for i in range(n):
        img = np.full((size, size, 3), (230, 225, 220), np.uint8)
        cv2.rectangle(img, (2, 2), (size // 3, size // 4), (90, 120, 90), -1)
        span = size - 8  # the disk bounces between the walls: no sudden jumps
        x = 4 + abs((int(x0) + i) % (2 * span) - span)
        cv2.circle(img, (x, int(y0)), max(2, size // 8), (40, 40, 200), -1)
        out[i] = img
    return out


def native_episode(rng: np.random.Generator, n: int, size: int = 32) -> dict[str, np.ndarray]:
    return {
        "img": frames(n, size, seed=int(rng.integers(1 << 30))),
        "state": rng.normal(size=(n, 5)).astype(np.float32),
        "action": rng.normal(size=(n, 2)).astype(np.float32),
        "reward": rng.random(n).astype(np.float32),
        "success": np.arange(n) == n - 1,
        "phase": rng.integers(0, 6, n).astype(np.uint8),
        "sim_state": rng.normal(size=(n, 7)),
    }


def write_native(out: Path, lengths: list[int], size: int = 32, seed: int = 0) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    eps = [native_episode(rng, n, size) for n in lengths]
    with EpisodeWriter(out, attrs={"env": "pusht", "fps": 10}) as w:
        for i, ep in enumerate(eps):
            w.add_episode(ep, info={"seed": i, "expert": "scripted"})
    return eps


def encode_mp4(path: Path, imgs: np.ndarray, fps: int = 10, codec: str = "libx264") -> None:
    """Encoded directly with PyAV (not with policy.episodes.video) so importer tests do not trust our writer."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=Fraction(fps), options={"crf": "18"} if codec == "libx264" else {})
        s.width, s.height, s.pix_fmt = imgs.shape[2], imgs.shape[1], "yuv420p"
        for i, img in enumerate(imgs):
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts = i
            c.mux(s.encode(f))
        c.mux(s.encode())


def write_dp_zarr(path: Path, lengths: list[int], float_img: bool = True, seed: int = 0) -> dict[str, np.ndarray]:
    """Diffusion Policy's pusht layout: img float32 0..255, state, action, keypoint, n_contacts."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    arrays = {
        "img": frames(n, 24, seed).astype(np.float32 if float_img else np.uint8),
        "state": rng.normal(size=(n, 5)).astype(np.float32),
        "action": rng.normal(size=(n, 2)).astype(np.float32),
        "keypoint": rng.normal(size=(n, 9, 2)).astype(np.float32),
        "n_contacts": rng.integers(0, 3, (n, 1)).astype(np.float32),
    }
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    for k, v in arrays.items():
        root.create_array(f"data/{k}", shape=v.shape, chunks=(7, *v.shape[1:]), dtype=v.dtype)[...] = v
    root.create_array("meta/episode_ends", shape=(len(lengths),), dtype=np.int64)[...] = np.cumsum(lengths)
    return arrays


def write_robomimic(path: Path, lengths: dict[str, int], seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """robomimic's layout: data/demo_N/{actions, states, rewards, dones, obs/{agentview_image, ...}}."""
    rng = np.random.default_rng(seed)
    demos = {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = sum(lengths.values())
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {}})
        for name, n in lengths.items():
            d = {
                "actions": rng.uniform(-1, 1, (n, 7)).astype(np.float64),
                "states": rng.normal(size=(n, 32)),
                "rewards": (np.arange(n) == n - 1).astype(np.float64),
                "dones": (np.arange(n) == n - 1).astype(np.int64),
                "obs/agentview_image": frames(n, 16, seed=n),
                "obs/robot0_eye_in_hand_image": frames(n, 16, seed=n + 1),
                "obs/robot0_eef_pos": rng.normal(size=(n, 3)),
                "obs/robot0_gripper_qpos": rng.normal(size=(n, 2)),
                "obs/object": rng.normal(size=(n, 10)),
            }
            g = data.create_group(name)
            g.attrs["num_samples"] = n
            for k, v in d.items():
                g.create_dataset(k, data=v)
            demos[name] = d
    return demos


def write_lerobot(root: Path, lengths: list[int], fps: int = 10, size: int = 32, seed: int = 0) -> dict:
    """A LeRobot v3.0 dataset written from the spec: episodes 0-1 in data file 0 and video file 0, episode 2 in
    data file 1 and video file 1; variable-length list columns as LeRobot's datasets writer may produce."""
    rng = np.random.default_rng(seed)
    n_total = sum(lengths)
    state = rng.normal(size=(n_total, 4)).astype(np.float32)
    action = rng.normal(size=(n_total, 2)).astype(np.float32)
    reward = rng.random(n_total).astype(np.float32)
    imgs = frames(n_total, size, seed)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int)
    file_of = [0 if i < 2 else 1 for i in range(len(lengths))]
    for f in sorted(set(file_of)):
        eps = [i for i in range(len(lengths)) if file_of[i] == f]
        lo, hi = starts[eps[0]], starts[eps[-1]] + lengths[eps[-1]]
        ep_idx = np.concatenate([[i] * lengths[i] for i in eps])
        fr_idx = np.concatenate([np.arange(lengths[i]) for i in eps])
        table = pa.table({
            "observation.state": pa.array(state[lo:hi].tolist(), type=pa.list_(pa.float32())),
            "action": pa.array(action[lo:hi].tolist(), type=pa.list_(pa.float32())),
            "next.reward": pa.array(reward[lo:hi]),
            "timestamp": pa.array((fr_idx / fps).astype(np.float32)),
            "frame_index": pa.array(fr_idx.astype(np.int64)),
            "episode_index": pa.array(ep_idx.astype(np.int64)),
            "index": pa.array(np.arange(lo, hi, dtype=np.int64)),
            "task_index": pa.array(np.zeros(hi - lo, dtype=np.int64)),
        })
        p = root / f"data/chunk-000/file-{f:03d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, p)
        encode_mp4(root / f"videos/observation.images.top/chunk-000/file-{f:03d}.mp4", imgs[lo:hi], fps)
    # from_timestamp counts from the start of the episode's own video file
    offsets = [starts[i] - starts[[j for j in range(len(lengths)) if file_of[j] == file_of[i]][0]] for i in range(len(lengths))]
    ep = pa.table({
        "episode_index": pa.array(np.arange(len(lengths), dtype=np.int64)),
        "tasks": pa.array([["push the T"]] * len(lengths), type=pa.list_(pa.string())),
        "length": pa.array(np.array(lengths, dtype=np.int64)),
        "data/chunk_index": pa.array([0] * len(lengths), type=pa.int64()),
        "data/file_index": pa.array(file_of, type=pa.int64()),
        "dataset_from_index": pa.array(starts.astype(np.int64)),
        "dataset_to_index": pa.array((starts + lengths).astype(np.int64)),
        "videos/observation.images.top/chunk_index": pa.array([0] * len(lengths), type=pa.int64()),
        "videos/observation.images.top/file_index": pa.array(file_of, type=pa.int64()),
        "videos/observation.images.top/from_timestamp": pa.array([o / fps for o in offsets]),
        "videos/observation.images.top/to_timestamp": pa.array([(o + n) / fps for o, n in zip(offsets, lengths, strict=True)]),
        "stats/action/mean": pa.array([[0.0, 0.0]] * len(lengths)),
    })
    (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(ep, root / "meta/episodes/chunk-000/file-000.parquet")
    info = {
        "codebase_version": "v3.0", "robot_type": "pusht", "total_episodes": len(lengths), "total_frames": n_total,
        "total_tasks": 1, "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            "observation.images.top": {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "channels"]},
            "observation.state": {"dtype": "float32", "shape": [4], "names": None},
            "action": {"dtype": "float32", "shape": [2], "names": None},
            "next.reward": {"dtype": "float32", "shape": [1], "names": None},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/stats.json").write_text("{}")
    pq.write_table(pa.table({"task_index": [0], "task": ["push the T"]}), root / "meta/tasks.parquet")
    return {"state": state, "action": action, "reward": reward, "img": imgs, "starts": starts}


def write_image_folder(folder: Path, imgs: np.ndarray, names: list[str] | None = None) -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    names = names or [f"{i}.png" for i in range(len(imgs))]
    for name, img in zip(names, imgs, strict=True):
        Image.fromarray(img).save(folder / name)
    return names


def leftovers(folder: Path) -> list[str]:
    """Names in `folder`, to check that a failed write left nothing behind (temporaries start with '.')."""
    return sorted(p.name for p in folder.iterdir())
