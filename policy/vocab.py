"""The words a run is configured with, each list written once: tasks, interpolants, targets, solvers, ...

Every other module (the SIP maths, the runtime, the app's jobs, CLI and forms) imports these instead of
spelling the names again. The `Literal` types are what pydantic models and type checkers use; the tuples
(derived from them) are for membership tests and error messages.

"Mode" alone means a rollout mode (max, min, adaptive, ...); a triple's ODE or SDE integration is `SdeMode`.
"""

from __future__ import annotations

from typing import Literal, get_args

Task = Literal["pusht", "lift", "can"]
Interpolant = Literal["linear", "vp", "gvp"]
Target = Literal["velocity", "score", "noise"]
ObsType = Literal["state", "image"]
Solver = Literal["euler", "heun", "rk4"]
SdeMode = Literal["ode", "sde"]
Last = Literal["none", "euler", "tweedie"]
Smoothing = Literal["none", "grammar", "hysteresis", "grammar+hysteresis"]
RolloutMode = Literal["max", "min", "fixed", "adaptive", "oracle", "random", "matched", "frontier"]
MappingPreset = Literal["paper", "paper-3level"]
Device = Literal["cpu", "cuda", "auto"]

TASKS: tuple[str, ...] = get_args(Task)
INTERPOLANTS: tuple[str, ...] = get_args(Interpolant)
TARGETS: tuple[str, ...] = get_args(Target)
OBS_TYPES: tuple[str, ...] = get_args(ObsType)
SOLVERS: tuple[str, ...] = get_args(Solver)
SDE_MODES: tuple[str, ...] = get_args(SdeMode)
LAST_STEPS: tuple[str, ...] = get_args(Last)
SMOOTHING: tuple[str, ...] = get_args(Smoothing)
ROLLOUT_MODES: tuple[str, ...] = get_args(RolloutMode)
MAPPING_PRESET_NAMES: tuple[str, ...] = get_args(MappingPreset)  # their triples: policy.triple.MAPPING_PRESETS
DEVICES: tuple[str, ...] = get_args(Device)

DEFAULT_MODES = "max,min,adaptive,oracle,random,matched"
