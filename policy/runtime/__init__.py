"""The DASIP adaptive runtime: classifier labels pick the SIP's inference triple at every control step.

    from policy.runtime import RolloutConfig, ClassifierSpec, run_rollouts, calibrate
    result = run_rollouts(RolloutConfig(env="pusht", ckpt=..., classifiers=[ClassifierSpec("cnn", clf, mapping)]))

See docs/runtime.md (options, modes, the result schema, calibration).
"""

from policy.runtime.calibration import CalibrationConfig, calibrate, search_label
from policy.runtime.controller import ClassifierSource, Controller, EpisodeState, OracleSource, RandomSource
from policy.runtime.errors import RolloutCancelled, RuntimeConfigError
from policy.runtime.grouping import GroupResult, episode_generator, group_by_triple, sample_group
from policy.runtime.modes import ABLATION_GRID, FRONTIER_GRID, KINDS, ModeSpec, matched_triple, parse_modes
from policy.runtime.protocol import Classifier, ClassifierSpec
from policy.runtime.results import (
    FRONTIER_TOLERANCE_POINTS,
    episodes_csv,
    frontier,
    frontier_table,
    modes_csv,
    paper_tables,
    plot_compute_along_episode,
    plot_success_vs_compute,
    steps_along_episode,
    success_table,
    summarise,
    time_table,
    write_result_files,
)
from policy.runtime.rollout import RolloutConfig, run_episodes, run_rollouts
from policy.runtime.smoothing import GRAMMAR_LEVEL, SMOOTHING, LabelSmoother, grammar_allows

__all__ = [
    "ABLATION_GRID", "FRONTIER_GRID", "FRONTIER_TOLERANCE_POINTS", "GRAMMAR_LEVEL", "KINDS", "SMOOTHING",
    "CalibrationConfig", "Classifier", "ClassifierSource", "ClassifierSpec", "Controller", "EpisodeState",
    "GroupResult", "LabelSmoother", "ModeSpec", "OracleSource", "RandomSource", "RolloutCancelled",
    "RolloutConfig", "RuntimeConfigError",
    "calibrate", "episode_generator", "episodes_csv", "frontier", "frontier_table", "grammar_allows", "group_by_triple", "matched_triple",
    "modes_csv", "paper_tables", "parse_modes", "plot_compute_along_episode", "plot_success_vs_compute",
    "run_episodes", "run_rollouts", "sample_group", "search_label", "steps_along_episode", "success_table",
    "summarise", "time_table", "write_result_files",
]
