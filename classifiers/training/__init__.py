"""Training of the CNN and ResNet-18 difficulty classifiers into an artifact.

``train_classifier`` takes :class:`~classifiers.data.LabelledFrames` (uint8 frames, labels or vote distributions,
the snapshot's episode-level split, the project's classes and the label -> triple mapping), trains with the
paper's recipe, evaluates on the held-out test split and writes an artifact atomically. It reports progress,
stops cooperatively (:class:`Cancelled`, nothing written at ``out``) and resumes from the per-epoch state it
keeps in ``checkpoint_dir``.

Modules, one idea each: ``inputs`` (the checks of a call and the run's fingerprint), ``balance`` (class weights
and the prior correction), ``augment``, ``fit`` (one network's epochs), ``resume`` (checkpoints and study rows),
``studies`` (data efficiency, noise robustness), ``publish`` (the artifact) and ``trainer`` (the steps of
``train_classifier``). The parameters, their presets and bounds are ``classifiers.params.TrainParams``
(re-exported here), outside this package because it imports torch.
"""

from __future__ import annotations

from classifiers.data import LabelledFrames
from classifiers.errors import Cancelled
from classifiers.params import PRESETS, TrainingError, TrainParams
from classifiers.training.balance import class_balance_weights, prior_adjustment, sample_weights
from classifiers.training.resume import CHECKPOINT, STUDIES, remove_checkpoints
from classifiers.training.trainer import train_classifier

__all__ = ["CHECKPOINT", "PRESETS", "STUDIES", "Cancelled", "LabelledFrames", "TrainParams", "TrainingError",
           "class_balance_weights", "prior_adjustment", "remove_checkpoints", "sample_weights", "train_classifier"]
