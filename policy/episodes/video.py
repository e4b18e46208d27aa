"""Video files through PyAV: encode frames to mp4, decode frames back, and turn FFmpeg failures into one
EpisodeFormatError that names the file."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from policy.episodes.errors import EpisodeFormatError

VIDEO_SUFFIXES = (".mp4", ".webm", ".mkv", ".mov", ".avi", ".m4v")
# libx264 at crf 18 in yuv420p: about 1-2 grey levels of mean error on rendered frames (tests/policy/episodes and
# bench/episode_store.py measure it), and the files play in browsers and in LeRobot's decoders.
DEFAULT_CODEC = "libx264"
DEFAULT_CRF = 18
# FFmpeg picks a demuxer by content, and some (hls, concat, dash) are playlists that open the files they list:
# a "video" could read any other file on the machine. Reading is limited to the single-file containers of
# VIDEO_SUFFIXES (mov/mp4, matroska/webm, avi) over the local file protocol.
_READ_OPTIONS = {"format_whitelist": "mov,matroska,avi", "protocol_whitelist": "file"}
_CONTAINERS = "mp4/mov, mkv/webm and avi files are read"


def _open_for_reading(path: Path) -> av.container.InputContainer:
    return av.open(str(path), options=dict(_READ_OPTIONS))


def write_video(
    path: Path,
    frames: Iterable[np.ndarray],
    fps: float,
    *,
    codec: str = DEFAULT_CODEC,
    crf: int = DEFAULT_CRF,
    pix_fmt: str = "yuv420p",
) -> int:
    """Encode (H, W, 3) uint8 frames to `path`; frame i gets timestamp i / fps. Returns the frame count."""
    rate = Fraction(fps).limit_denominator(1001)
    count = 0
    with av.open(str(path), mode="w") as container:
        stream = None
        for frame in frames:
            if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
                raise EpisodeFormatError(path, f"frames must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
            if stream is None:
                h, w = frame.shape[:2]
                if pix_fmt == "yuv420p" and (h % 2 or w % 2):
                    raise EpisodeFormatError(path, f"yuv420p video needs even image sizes, got {w}x{h}")
                options = {"crf": str(crf)} if codec in ("libx264", "libx264rgb", "libsvtav1") else {}
                if codec == "libx264":
                    options["g"] = "2"  # short GOPs: seeking to one episode decodes few extra frames
                stream = container.add_stream(codec, rate=rate, options=options)
                stream.width, stream.height, stream.pix_fmt = w, h, pix_fmt
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            vf.pts = count  # in the encoder's time base, 1 / fps
            vf.time_base = 1 / rate
            container.mux(stream.encode(vf))
            count += 1
        if stream is None:
            raise EpisodeFormatError(path, "no frames to encode")
        container.mux(stream.encode())
    return count


def video_fps(path: Path) -> float | None:
    """The average frame rate the container declares (None if it declares none)."""
    try:
        with _open_for_reading(path) as container:
            if not container.streams.video:
                raise EpisodeFormatError(path, "has no video stream")
            rate = container.streams.video[0].average_rate
            return float(rate) if rate else None
    except av.error.FFmpegError as exc:
        raise EpisodeFormatError(path, f"cannot be read as video ({exc}); {_CONTAINERS}") from None


def iter_frames(path: Path) -> Iterator[tuple[float | None, np.ndarray]]:
    """Decode every frame of the first video stream as (time in seconds, (H, W, 3) uint8)."""
    if not path.is_file():
        raise EpisodeFormatError(path, "video file does not exist")
    try:
        with _open_for_reading(path) as container:
            if not container.streams.video:
                raise EpisodeFormatError(path, "has no video stream")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for frame in container.decode(stream):
                yield frame.time, frame.to_ndarray(format="rgb24")
    except av.error.FFmpegError as exc:
        raise EpisodeFormatError(path, f"cannot be decoded as video ({exc}); {_CONTAINERS}") from None


def read_video(path: Path) -> np.ndarray:
    """All frames of a video file, (T, H, W, 3) uint8."""
    frames = [f for _, f in iter_frames(path)]
    if not frames:
        raise EpisodeFormatError(path, "holds no decodable video frames")
    return np.stack(frames)


class FrameCursor:
    """Sequential reader of one video file by frame index (timestamp x fps), for files that hold many episodes
    back to back (LeRobot v3.0). Reading forward never decodes a frame twice; going back reopens the file."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path = path
        self.fps = fps
        self._it: Iterator[tuple[float | None, np.ndarray]] | None = None
        self._next_index = 0
        self._t0: float | None = None

    def _restart(self) -> None:
        self._it = iter_frames(self.path)
        self._next_index = 0
        self._t0 = None

    def take(self, start: int, count: int) -> np.ndarray:
        if self._it is None or start < self._next_index:
            self._restart()
        assert self._it is not None
        out: list[np.ndarray] = []
        for time, frame in self._it:
            if self._t0 is None:
                self._t0 = time or 0.0
            # index from the timestamp, not the decode count, so a dropped frame shows up as an error
            idx = round(((time or 0.0) - self._t0) * self.fps) if time is not None else self._next_index
            self._next_index = idx + 1
            if idx < start:
                continue
            if idx >= start + count:
                raise EpisodeFormatError(self.path, f"frame {start + len(out)} missing (next frame is {idx})")
            out.append(frame)
            if len(out) == count:
                return np.stack(out)
        raise EpisodeFormatError(
            self.path, f"ends after frame {self._next_index - 1}, frames {start}..{start + count - 1} were wanted"
        )
