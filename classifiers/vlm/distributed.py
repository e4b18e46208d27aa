"""Data-parallel LoRA training on several processes (GPUs, or CPU processes with gloo) through torchrun.

``launch_data_parallel(data, out, nproc=N, ...)`` writes the frames and arguments to a job folder and runs
``python -m torch.distributed.run --standalone --nproc_per_node N -m classifiers.vlm.distributed JOB``. Every
process runs :func:`classifiers.vlm.lora.train_lora`, which uses ``accelerate`` (DDP: gradients are averaged
across processes, so all of them hold the same adapter); rank 0 writes the artifact. The parent passes progress
on (rank 0 prints it as JSON lines), turns ``should_stop()`` into a stop file the workers poll, and raises
Cancelled or VLMError as a single-process run would.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from classifiers.data import LabelledFrames
from classifiers.vlm.errors import Cancelled, VLMError
from classifiers.vlm.loading import DEFAULT_IMAGE_SIZE, check_model_source
from classifiers.vlm.prompt import as_uint8_rgb, resize

PROGRESS_TAG = "DASIP_PROGRESS "
_REPO_ROOT = Path(__file__).resolve().parents[2]


def launch_data_parallel(
    data: LabelledFrames,
    out: str | os.PathLike[str],
    *,
    nproc: int,
    model_path: str | os.PathLike[str] | None = None,
    progress: Callable[[float, str], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    timeout: float | None = None,
    env: Mapping[str, str] | None = None,
    **train_kwargs: Any,
) -> Path:
    """Run ``train_lora`` on ``nproc`` processes; arguments as ``train_lora`` (all JSON-serialisable)."""
    if nproc < 1:
        raise VLMError(f"nproc must be at least 1, got {nproc}")
    if len(data.images) != len(data.targets):
        raise VLMError(f"images: {len(data.images)} images but {len(data.targets)} targets")
    src = check_model_source(model_path).path
    with tempfile.TemporaryDirectory(prefix="dasip-ddp-") as job_str:
        job = Path(job_str)
        write_job(job, data, out, src, train_kwargs)
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
               "-m", "classifiers.vlm.distributed", str(job)]
        child_env = {**os.environ, **(env or {})}
        child_env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(_REPO_ROOT), child_env.get("PYTHONPATH")]))
        child_env.setdefault("OMP_NUM_THREADS", "1")
        with open(job / "stderr.txt", "w") as err:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=child_env)
            lines: queue.Queue[str] = queue.Queue()
            reader = threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True)
            reader.start()
            start = time.monotonic()
            while True:
                _drain(lines, progress)
                if should_stop is not None and not (job / "stop").exists() and should_stop():
                    (job / "stop").touch()
                rc = proc.poll()
                if rc is not None:
                    break
                if timeout is not None and time.monotonic() - start > timeout:
                    proc.kill()
                    proc.wait()
                    raise VLMError(f"data-parallel training ran past its timeout of {timeout:.0f} s")
                time.sleep(0.1)
            reader.join(timeout=5)
            _drain(lines, progress)
        if (job / "cancelled").exists():
            raise Cancelled("LoRA training cancelled")
        if (job / "error.txt").exists():
            raise VLMError((job / "error.txt").read_text().strip())
        if rc != 0:
            tail = (job / "stderr.txt").read_text().strip().splitlines()[-15:]
            raise VLMError(f"data-parallel training failed (torchrun exit {rc}):\n" + "\n".join(tail))
    return Path(out)


def write_job(job: Path, data: LabelledFrames, out: str | os.PathLike[str], model_path: str,
              train_kwargs: Mapping[str, Any]) -> None:
    """The job folder the workers read: data.npz (frames resized to the training size) and job.json."""
    size = int(train_kwargs.get("image_size", DEFAULT_IMAGE_SIZE))
    stacked = np.stack([resize(as_uint8_rgb(im, f"images[{i}]"), size) for i, im in enumerate(data.images)])
    split = data.split
    np.savez(job / "data.npz", images=stacked, targets=np.asarray(data.targets),
             split=np.asarray(split if split is not None else ["train"] * len(stacked)).astype(str))
    spec = {"classes": list(data.classes), "mapping": dict(data.mapping), "out": str(Path(out).resolve()),
            "model_path": model_path, "kwargs": dict(train_kwargs), "stop_file": str(job / "stop")}
    try:
        (job / "job.json").write_text(json.dumps(spec))
    except TypeError as exc:
        raise VLMError(f"launch_data_parallel: arguments must be JSON-serialisable ({exc})") from None


def _drain(lines: queue.Queue[str], progress: Callable[[float, str], None] | None) -> None:
    while True:
        try:
            line = lines.get_nowait()
        except queue.Empty:
            return
        if line.startswith(PROGRESS_TAG) and progress is not None:
            try:
                fraction, message = json.loads(line[len(PROGRESS_TAG):])
            except (ValueError, TypeError):
                continue
            progress(float(fraction), str(message))


def main(argv: Sequence[str] | None = None) -> int:
    """The worker: one torchrun process."""
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m classifiers.vlm.distributed JOB_DIR", file=sys.stderr)
        return 2
    job = Path(args[0])
    spec = json.loads((job / "job.json").read_text())
    data = np.load(job / "data.npz")
    rank = int(os.environ.get("RANK", "0"))
    stop_file = Path(spec["stop_file"])

    def progress(fraction: float, message: str) -> None:
        print(PROGRESS_TAG + json.dumps([fraction, message]), flush=True)

    from classifiers.vlm.lora import train_lora

    try:
        train_lora(
            LabelledFrames(list(data["images"]), data["targets"], list(data["split"]), spec["classes"],
                           spec["mapping"]),
            spec["out"], model_path=spec["model_path"], progress=progress if rank == 0 else None,
            should_stop=stop_file.exists, **spec["kwargs"],
        )
    except Cancelled:
        (job / "cancelled").touch()
        return 3
    except VLMError as exc:
        if rank == 0:
            (job / "error.txt").write_text(str(exc))
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
