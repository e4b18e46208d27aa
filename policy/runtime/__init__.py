"""The DASIP adaptive runtime: classifier labels pick the SIP's inference triple at every control step.

    from policy.runtime import RolloutConfig, ClassifierSpec, run_rollouts, calibrate
    result = run_rollouts(RolloutConfig(env="pusht", modes="max,adaptive"), ckpt_folder,
                          [ClassifierSpec("cnn", clf, mapping)])

See docs/runtime.md (options, modes, the result schema, calibration). The names below are imported on first
use, so `policy.runtime.config` (the settings models, no torch) loads without the rest.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "calibration": ("calibrate", "run_calibration_shard", "search_label"),
    "config": ("CalibrationConfig", "RolloutConfig", "RunSettings", "ClassifierInfo", "CheckpointInfo", "plan_run"),
    "controller": ("ClassifierSource", "Controller", "EpisodeState", "OracleSource", "RandomSource"),
    "errors": ("RolloutCancelled", "RuntimeConfigError"),
    "grouping": ("GroupResult", "episode_generator", "group_by_triple", "sample_group"),
    "modes": ("ABLATION_GRID", "FRONTIER_GRID", "KINDS", "ModeSpec", "matched_triple", "parse_modes"),
    "protocol": ("Classifier", "ClassifierSpec"),
    "results": ("FRONTIER_TOLERANCE_POINTS", "episodes_csv", "frontier", "frontier_table", "modes_csv",
                "paper_tables", "plot_compute_along_episode", "plot_success_vs_compute", "steps_along_episode",
                "success_table", "summarise", "time_table", "write_result_files"),
    "rollout": ("run_episodes", "run_rollouts"),
    "shards": ("FileTally", "PoolError", "Shard", "shard_videos", "calibration_runs", "compare_episodes", "plan_shards", "pool_results",
               "reference_stats", "shard_config", "sharded_rollouts"),
    "smoothing": ("GRAMMAR_LEVEL", "SMOOTHING", "LabelSmoother", "grammar_allows"),
}
_MODULE_OF = {name: module for module, names in _WHERE.items() for name in names}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'policy.runtime' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"policy.runtime.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
