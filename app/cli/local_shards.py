"""`dasip rollout|calibrate --shards N` without a queue worker: the shards run in N local processes.

Each process (spawned, so no torch state is shared) loads the classifier artifacts once and runs the shards
it is handed (policy.runtime.run_rollouts / run_calibration_shard) with one torch thread unless `--threads`
says otherwise; the parent pools them (policy.runtime.shards) exactly as a sharded job does.
"""

from __future__ import annotations

import multiprocessing
import tempfile
from collections.abc import Callable
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

_STATE: dict[str, Any] = {}


def _init(ckpt: str, classifiers: list[str], threads: int | None) -> None:
    import torch

    from app.cli.specs import classifier_specs

    torch.set_num_threads(threads or 1)
    _STATE["ckpt"], _STATE["specs"] = ckpt, classifier_specs(classifiers)


def _rollout(cfg: dict[str, Any], phase: str, refs: Any, video_dir: str | None) -> dict[str, Any]:
    from policy.runtime import RolloutConfig, run_rollouts

    return run_rollouts(RolloutConfig.parse(cfg), _STATE["ckpt"], _STATE["specs"], phase=phase, references=refs,
                        video_dir=video_dir)


def _calibration(cfg: dict[str, Any], mapping: dict[str, str], need: int | None, total: int, tally_dir: str,
                 name: str) -> list[dict[str, Any]]:
    from policy.runtime import FileTally, run_calibration_shard

    tally = FileTally(Path(tally_dir), name)
    specs = _STATE["specs"]
    return run_calibration_shard(cfg, _STATE["ckpt"], specs[0] if specs else None, mapping, need=need, total=total,
                                 others=tally.others, on_episode=tally.record)


class LocalShards:
    """A pool of `n` processes and the batch runners that policy.runtime.shards takes."""

    def __init__(self, n: int, ckpt: str, classifiers: list[str], threads: int | None,
                 progress: Callable[[float, str], None] | None = None) -> None:
        self.pool = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_init, initargs=(ckpt, classifiers, threads))
        self.progress = progress or (lambda f, m: None)
        self.tmp = tempfile.TemporaryDirectory(prefix="dasip-tally-")
        self.batches = 0

    def __enter__(self) -> LocalShards:
        return self

    def __exit__(self, *exc: object) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)
        self.tmp.cleanup()

    def _gather(self, futures: list[Any], what: str) -> list[Any]:
        done = 0
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_EXCEPTION, timeout=1.0)
            for f in finished:
                f.result()  # a shard's error (RuntimeConfigError ...) is the command's
            if len(finished):
                done = len(futures) - len(pending)
                self.progress(done / len(futures), f"{what}: {done}/{len(futures)} shards done")
        return [f.result() for f in futures]

    def rollouts(self, video: Path | None, cfg: Any) -> Callable[[list[Any]], list[dict[str, Any]]]:
        from policy.runtime import shard_videos

        def run(tasks: list[Any]) -> list[dict[str, Any]]:
            futures = []
            for shard, phase, refs in tasks:
                on, episodes = shard_videos(cfg, shard, video is not None)
                shard = shard.model_copy(update={"video_episodes": episodes})
                futures.append(self.pool.submit(_rollout, shard.model_dump(mode="json"), phase, refs,
                                                str(video) if on else None))
            return self._gather(futures, f"{tasks[0][1]} modes")

        return run

    def calibrations(self) -> Callable[[list[Any]], list[list[dict[str, Any]]]]:
        def run(tasks: list[Any]) -> list[list[dict[str, Any]]]:
            self.batches += 1
            folder = Path(self.tmp.name) / str(self.batches)
            futures = [self.pool.submit(_calibration, shard.model_dump(mode="json"), mapping, need, total,
                                        str(folder), str(i)) for i, (shard, mapping, need, total) in enumerate(tasks)]
            return self._gather(futures, "validation run")

        return run
