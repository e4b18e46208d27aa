"""The paper's two optional studies of a trained classifier: data efficiency and noise robustness."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from classifiers.cnn import CNNClassifier
from classifiers.evaluation import evaluate
from classifiers.params import TrainParams
from classifiers.preprocess import add_noise
from classifiers.training.fit import FitSetting, Report, ShouldStop, fit
from classifiers.training.inputs import CheckedData, Images, take
from classifiers.training.resume import load_study_rows, save_study_rows, study_checkpoint


def data_efficiency(setting: FitSetting, data: CheckedData, classes: list[str], ckdir: Path | None,
                    part: Callable[[int, str], Report], should_stop: ShouldStop | None) -> dict[str, Any]:
    """Train on the first n of one seeded shuffle of the training split (nested subsets), same
    validation and test splits, same recipe; accuracy on the test split per n. ``part(i, label)``: the
    progress reporter of the i-th fit (the main fit is 0). Rows measured already are kept in ``ckdir``."""
    p = setting.params
    train_idx, test_idx = data.index["train"], data.index["test"]
    order = train_idx[np.random.default_rng(setting.seed).permutation(len(train_idx))]
    done = load_study_rows(ckdir, setting.fingerprint)
    sub_params = p.model_copy(update={"data_efficiency": None, "noise_robustness": None})
    sub = dataclasses.replace(setting, params=sub_params)
    test_images = take(data.images, test_idx)
    rows = []
    fit_no = 0
    for n in p.data_efficiency or []:
        if n > len(train_idx):
            rows.append({"train_images": n, "accuracy": None, "test_size": int(len(test_idx)),
                         "skipped": f"only {len(train_idx)} training images"})
            continue
        fit_no += 1
        if str(n) not in done:
            result = fit(sub, order[:n], data.index["val"], study_checkpoint(ckdir, n),
                         part(fit_no, f"[{n} images] "), should_stop)
            clf = CNNClassifier(result.model, setting.pre, classes, device="cpu")
            probs = clf.predict(test_images) if len(test_idx) else np.zeros((0, len(classes)), np.float32)
            acc = evaluate(probs, data.hard[test_idx], classes)["accuracy"]
            done[str(n)] = {"train_images": n, "accuracy": acc, "test_size": int(len(test_idx)),
                            "epochs_run": result.epochs_run}
            save_study_rows(ckdir, setting.fingerprint, done)
        rows.append(done[str(n)])
    return {"rows": rows, "test_size": int(len(test_idx)), "subsets": "nested, one seeded shuffle of train"}


def noise_robustness(clf: CNNClassifier, images: Images, labels: np.ndarray, p: TrainParams) -> dict[str, Any]:
    """Accuracy of this artifact's model on the test split with Gaussian noise added to the frames
    (scaled to [0, 1], clipped), before the usual preprocessing."""
    rows = []
    clean = None
    for sigma in p.noise_robustness or []:
        if len(labels) == 0:
            rows.append({"sigma": float(sigma), "accuracy": None, "delta": None})
            continue
        noisy = add_noise(images, float(sigma), seed=p.noise_seed)
        acc = float((clf.predict(noisy).argmax(axis=1) == labels).mean())
        if sigma == 0:
            clean = acc
        rows.append({"sigma": float(sigma), "accuracy": round(acc, 6)})
    if clean is None and len(labels):
        clean = float((clf.predict(images).argmax(axis=1) == labels).mean())
    for r in rows:
        r["delta"] = None if r["accuracy"] is None or clean is None else round(r["accuracy"] - clean, 6)
    return {"rows": rows, "seed": p.noise_seed, "test_size": int(len(labels)), "clean_accuracy": clean,
            "applied_to": "frames scaled to [0, 1] before preprocessing, clipped"}
