"""The SIP maths: interpolants, prediction targets, diffusion coefficients and ODE/SDE samplers.

Time convention: data at t = 0, noise at t = 1, I_t = alpha_t x + sigma_t eps; sampling runs t: 1 -> 0.
See docs/sip.md.
"""

from policy.sip.diffusion import DIFFUSIONS, Diffusion
from policy.sip.errors import SIPError
from policy.sip.interpolants import GVP, INTERPOLANTS, VP, Interpolant, Linear, get_interpolant
from policy.sip.samplers import (
    LAST_STEP_SIZE,
    SAMPLE_EPS,
    GridEnds,
    SampleResult,
    grid_ends,
    sample,
    time_grid,
)
from policy.sip.targets import (
    TARGETS,
    TRAIN_EPS,
    TrainingExample,
    check_target,
    conversion,
    convert,
    sample_train_times,
    train_time_range,
    training_example,
    training_loss,
)

__all__ = [
    "DIFFUSIONS",
    "GVP",
    "INTERPOLANTS",
    "LAST_STEP_SIZE",
    "SAMPLE_EPS",
    "TARGETS",
    "TRAIN_EPS",
    "VP",
    "Diffusion",
    "GridEnds",
    "Interpolant",
    "Linear",
    "SIPError",
    "SampleResult",
    "TrainingExample",
    "check_target",
    "conversion",
    "convert",
    "get_interpolant",
    "grid_ends",
    "sample",
    "sample_train_times",
    "time_grid",
    "train_time_range",
    "training_example",
    "training_loss",
]
