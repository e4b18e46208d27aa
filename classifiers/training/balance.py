"""Class balance: the paper's inverse-frequency weights, the draw weight per sample and the prior correction.

The paper: weights = n_samples / (n_classes x class_counts); with soft targets a class's count is its vote mass.
"""

from __future__ import annotations

import numpy as np


def class_balance_weights(targets: np.ndarray) -> np.ndarray:
    """Inverse-frequency weight per class from (N, C) soft/one-hot targets (class count = the vote
    mass of the class). n_classes counts the classes that occur; a class that does not occur gets 0."""
    counts = np.asarray(targets, dtype=np.float64).sum(axis=0)
    present = counts > 0
    weights = np.zeros_like(counts)
    weights[present] = counts.sum() / (present.sum() * counts[present])
    return weights


def sample_weights(targets: np.ndarray) -> np.ndarray:
    """Per-sample draw weight: its target's expected class weight (the paper's formula for hard labels)."""
    return np.asarray(targets, dtype=np.float64) @ class_balance_weights(targets)


def prior_adjustment(targets: np.ndarray, balanced_sampling: bool, class_weighting: bool) -> np.ndarray:
    """log p(c) - log pi(c) per class: p the class mass of the (N, C) training targets, pi the class mass the
    loss sees under the balancing (sampling draws with ``sample_weights``, weighting multiplies each class's
    term). Added to a model's logits it turns answers for pi into answers for p (Bayes' rule: p(x | c) is the
    same under both). 0 for classes without mass, and everywhere when nothing is balanced."""
    t = np.asarray(targets, dtype=np.float64)
    mass = t.sum(axis=0)
    seen = (sample_weights(t) @ t) if balanced_sampling else mass.copy()
    if class_weighting:
        seen = seen * class_balance_weights(t)
    out = np.zeros(t.shape[1])
    present = mass > 0
    out[present] = np.log(mass[present] / mass[present].sum()) - np.log(seen[present] / seen[present].sum())
    return out

