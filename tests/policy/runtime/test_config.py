"""The run configurations as models: one validator for the runtime, the jobs and the CLI, from plain data."""

from __future__ import annotations

import subprocess
import sys

import pytest

from policy.configs import error_lines
from policy.run_config import EvalConfig, TrainConfig
from policy.runtime.config import (
    CalibrationConfig,
    CheckpointInfo,
    ClassifierInfo,
    RolloutConfig,
    RunSettings,
    plan_run,
)
from policy.runtime.errors import RuntimeConfigError
from policy.vocab import SMOOTHING, TASKS
from tests.support.paths import ROOT

MAPPING = {"I": "1:euler:ode", "N": "5:euler:ode", "C": "10:heun:sde:tweedie", "E": "1:euler:ode"}
CNN = ClassifierInfo("cnn", ("I", "N", "C", "E"), MAPPING, env="pusht", source="art-0123456789abcdef")
CKPT = CheckpointInfo("pusht", horizon=16, n_obs_steps=2)


def test_validating_and_describing_the_configurations_loads_no_torch() -> None:
    """The web process checks job params with these models; torch (seconds to import) stays out of it."""
    code = ("import sys\n"
            "from app.jobs.kinds import all_kinds, get_kind\n"
            "from app.jobs.registry import check_params\n"
            "[k.describe() for k in all_kinds()]\n"
            "check_params(get_kind('rollout'), {'policy': 'p', 'escalate': 'E:2', 'mapping': 'paper'})\n"
            "check_params(get_kind('policy-train'), {'datasets': ['d'], 'down_dims': [8, 16]})\n"
            "from policy.runtime import RolloutConfig, CalibrationConfig\n"
            "RolloutConfig(inference_seeds=[0, 1]); CalibrationConfig(grid=['1:euler:ode'])\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]


def test_settings_are_normalised_and_round_trip_through_json() -> None:
    cfg = RolloutConfig(modes=["max", " fixed:10:HEUN:ode "], sample_seeds=(0, 1), mapping="paper",
                        escalate="E:3,S:5", max_triple="100:heun:sde:tweedie")
    assert cfg.modes == "max,fixed:10:HEUN:ode" and cfg.inference_seeds == [0, 1]
    assert cfg.mapping is not None and cfg.mapping["I"] == "1:euler:ode:none" and cfg.escalate == {"E": 3, "S": 5}
    assert RolloutConfig.parse(cfg.model_dump(mode="json")) == cfg
    assert RolloutConfig(escalate="").escalate is None  # off
    calib = CalibrationConfig(grid=("5:euler:ode",), seed=400000)
    assert calib.grid == ["5:euler:ode:none"] and calib.rollout().seed == 400000
    assert TrainConfig.parse({**TrainConfig(obs="image").to_dict()}).obs_type == "image"  # betas: JSON list
    assert EvalConfig(env="pusht", sample_seed=4).inference_seed == 4


@pytest.mark.parametrize("model,data,where,message", [
    (RolloutConfig, {"episodes": True}, "episodes", "must be an integer, got True"),
    (RolloutConfig, {"inference_seeds": [0, -1]}, "inference_seeds[1]", "must be at least 0, got -1"),
    (RolloutConfig, {"smoothing": "median"}, "smoothing", "must be one of"),
    (RolloutConfig, {"modes": "max,fixed:3:warp:ode"}, "modes", "'fixed:3:warp:ode': unknown solver 'warp'"),
    (RolloutConfig, {"escalate": "E"}, "escalate", "'E' is not LABEL:STEPS"),
    (RolloutConfig, {"mapping": "fast"}, "mapping", "unknown preset 'fast'"),
    (RolloutConfig, {"video_dir": "/tmp"}, "video_dir", "is not a setting here"),
    (CalibrationConfig, {"grid": ["1:euler:ode", "7:nope:ode"]}, "grid[1]", "unknown solver 'nope'"),
    (CalibrationConfig, {"seed": 100010}, "seed", "overlap the test seeds 100000..100049"),
    (CalibrationConfig, {"min_share": 0.1, "verify": False}, "min_share", "needs the whole-mapping check"),
    (TrainConfig, {"down_dims": [8], "policy": {"down_dims": [16]}}, "policy", "given twice"),
    (EvalConfig, {}, "env", "is required"),
])
def test_errors_name_their_field(model, data, where: str, message: str) -> None:
    with pytest.raises(Exception) as info:  # noqa: PT011  (each model has its own error class)
        model.model_validate(data)
    (first, *_) = error_lines(info.value)
    assert first[0] == where and message in first[1], first
    with pytest.raises(model.error, match=f"^{where.replace('[', '.').replace(']', '.')}"):
        model.parse(data)  # the one-line form the runtime and the CLI raise


def test_the_checks_against_checkpoint_and_classifiers_need_no_loaded_objects() -> None:
    plan = plan_run(RolloutConfig(modes="max,adaptive,matched", mapping=None), [CNN], CKPT)
    assert [m.name for m in plan.modes] == ["adaptive:cnn", "max", "matched:cnn"]
    assert str(plan.max_triple) == "10:heun:sde:tweedie"
    cases = [
        (RolloutConfig(env="lift"), [CNN], "env: the checkpoint was trained on 'pusht', not 'lift'"),
        (RolloutConfig(action_steps=16), [], r"action_steps: must be an integer in 1\.\.15"),
        (RolloutConfig(modes="adaptive"), [], "modes: adaptive needs at least one classifier"),
        (RolloutConfig(mapping={"I": "1:euler:ode"}), [CNN], r"mapping: no triple for classifier 'cnn''s classes"),
        (RolloutConfig(escalate="G:2"), [CNN], "escalate: label.s. G not in the mapping of classifier 'cnn'"),
        (RolloutConfig(modes="max"), [CNN, CNN], "classifiers: names must differ"),
    ]
    for cfg, classifiers, match in cases:
        with pytest.raises(RuntimeConfigError, match=match):
            plan_run(cfg, classifiers, CKPT)
    lift = ClassifierInfo("cnn", CNN.classes, MAPPING, env="lift", source="art-0123456789abcdef")
    with pytest.raises(RuntimeConfigError, match=r"^classifier: artifact art-0123456789abcdef learned from 'lift'"):
        plan_run(CalibrationConfig(), [lift], CKPT, modes="max", classifier_field="classifier")


def test_the_vocabularies_are_the_models_choices() -> None:
    props = RolloutConfig.model_json_schema()["properties"]
    assert props["env"]["enum"] == list(TASKS) and props["smoothing"]["enum"] == list(SMOOTHING)
    assert set(RunSettings.model_fields) <= set(CalibrationConfig.model_fields)
    assert props["inference_seeds"]["default"] == [0] and props["vector"]["minimum"] == 1
