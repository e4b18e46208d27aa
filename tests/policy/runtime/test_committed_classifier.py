"""The committed Push-T CNN (checkpoints/pusht_cnn) on episodes it never saw: fresh scripted-expert episodes
(seeds far from the training ones), frames rendered the way the runtime renders the classifier's frame (96 px),
scored against the oracle's phases. Four of five Push-T frames are C, so always answering C is already right
that often; the artifact must be clearly more often right than that (issue 5's criterion), on new data rather
than on the metrics stored in its own manifest."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.support.paths import ROOT

FRESH_SEED = 900_000  # the recordings that trained it start at seed 0 (bench/classifier_study.py)
EPISODES = 20
EVERY = 2


def test_committed_pusht_cnn_beats_always_answering_the_majority_phase_on_fresh_episodes(tmp_path: Path) -> None:
    from classifiers.artifact import load_artifact
    from policy.episodes import EpisodeStore
    from policy.record import record

    record("pusht", EPISODES, tmp_path / "fresh", seed=FRESH_SEED, image_size=96, progress=False)
    store = EpisodeStore.open(tmp_path / "fresh")
    letters = store.phase_letters
    phase = np.asarray(store.array("phase"))[::EVERY]
    frames = np.asarray(store.array("img"))[::EVERY]
    clf = load_artifact(ROOT / "checkpoints" / "pusht_cnn")
    truth = np.array([clf.classes.index(letters[p]) for p in phase])
    pred = clf.predict(frames).argmax(axis=1)
    accuracy = float(np.mean(pred == truth))
    majority = float(np.bincount(truth).max() / len(truth))
    assert len(truth) > 500 and majority > 0.7  # the imbalance the criterion is about
    assert accuracy >= majority + 0.04, (accuracy, majority)
    # and by telling the phases apart, not by answering C more often: balanced accuracy well above the
    # majority answer's 1/4, and the start (I) and the finish (E), where the cheap triples save compute,
    # mostly recognised. (Its prior correction sends most N frames to C: that costs compute, not success.)
    recall = {c: float(np.mean(pred[truth == k] == k)) for k, c in enumerate(clf.classes) if (truth == k).any()}
    assert sum(recall.values()) / len(recall) > 0.25 + 0.3, recall
    assert recall["I"] > 0.6 and recall["E"] > 0.6, recall
