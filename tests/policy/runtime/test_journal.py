"""The calibration journal on its own: replay, cut lines, foreign files, the policy digest."""

from __future__ import annotations

from pathlib import Path

import torch

from policy.runtime.journal import RunJournal, run_key, tensor_digest

FP = {"env": "pusht", "seeds": [300000, 300049]}


def test_records_replay_in_a_new_journal_and_count(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    j = RunJournal(path, FP)
    key = run_key({"C": "10:euler:ode:euler", "I": "1:euler:ode:none"}, 145)
    assert j.get(key) is None and j.replayed == 0
    j.record(key, {"n_success": 145, "episodes": 149, "label_calls": {"C": 10}})
    again = RunJournal(path, dict(reversed(list(FP.items()))))  # key order of the fingerprint does not matter
    assert again.get(run_key({"I": "1:euler:ode:none", "C": "10:euler:ode:euler"}, 145)) == {
        "n_success": 145, "episodes": 149, "label_calls": {"C": 10}}
    assert again.replayed == 1
    assert again.get(run_key({"C": "10:euler:ode:euler", "I": "1:euler:ode:none"}, None)) is None  # other need


def test_a_cut_line_is_dropped_and_foreign_files_are_set_aside(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    j = RunJournal(path, FP)
    j.record("a", {"n": 1})
    path.write_text(path.read_text() + '{"key": "b", "res')  # killed while writing
    j = RunJournal(path, FP)
    assert j.recorded == {"a": {"n": 1}}
    j.record("c", {"n": 3})
    assert RunJournal(path, FP).recorded == {"a": {"n": 1}, "c": {"n": 3}}
    path.write_bytes(b"\xff\xfe not text")
    assert RunJournal(path, FP).recorded == {} and (tmp_path / "j.jsonl.stale").read_bytes().startswith(b"\xff")
    assert RunJournal(path, {**FP, "vector": 8}).recorded == {}  # another configuration starts afresh


def test_the_policy_digest_follows_every_value() -> None:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    d = tensor_digest(net.state_dict())
    assert d == tensor_digest({k: v.clone() for k, v in net.state_dict().items()})
    with torch.no_grad():
        net[0].bias[2] += 1e-6
    assert tensor_digest(net.state_dict()) != d
    assert tensor_digest({"w": torch.ones(2, dtype=torch.bfloat16)}) != tensor_digest({"w": torch.ones(2)})
