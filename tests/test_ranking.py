"""The paper's ranking rule on given metrics: mean ascending, ties by name, failures reported and not ranked."""
from __future__ import annotations

import pytest

from orchestrator.results.ranking import Candidate, mean_of, rank

B = ["kitti12", "kitti15", "middlebury", "eth3d"]


def test_rank_by_mean_with_ties_by_name():
    cands = [Candidate("Spring", metrics=dict(zip(B, [8.0, 8.0, 10.0, 10.0]))),       # mean 9.0
             Candidate("CREStereo", metrics=dict(zip(B, [9.0, 9.0, 9.0, 9.0]))),      # mean 9.0 (tie)
             Candidate("FoundationStereo", metrics=dict(zip(B, [4.13, 3.64, 6.56, 2.76])))]
    entries, failures = rank(cands, B)
    assert [e["dataset"] for e in entries] == ["FoundationStereo", "CREStereo", "Spring"]
    assert [e["rank"] for e in entries] == [1, 2, 3]
    assert entries[0]["mean"] == pytest.approx((4.13 + 3.64 + 6.56 + 2.76) / 4)   # the paper's 4.27
    assert round(entries[0]["mean"], 2) == 4.27
    assert failures == []


def test_failed_and_incomplete_runs_are_reported_not_ranked():
    cands = [Candidate("A", metrics=dict(zip(B, [1, 1, 1, 1]))),
             Candidate("B", error="fine-tune failed: TrainingError: loss is nan", node="k1"),
             Candidate("C", metrics={"kitti12": 1.0, "kitti15": None, "middlebury": 1.0, "eth3d": float("nan")}),
             Candidate("D", metrics=dict(zip(B, [2, 2, 2, 2])))]
    entries, failures = rank(cands, B)
    assert [e["dataset"] for e in entries] == ["A", "D"]
    assert [(f["dataset"], f["reason"]) for f in failures] == [
        ("B", "fine-tune failed: TrainingError: loss is nan"), ("C", "no result on kitti15, eth3d")]


def test_mean_of_needs_every_benchmark():
    assert mean_of({"kitti12": 1.0, "kitti15": 3.0}, ["kitti12", "kitti15"]) == 2.0
    assert mean_of({"kitti12": 1.0}, ["kitti12", "kitti15"]) is None
    assert mean_of({}, []) is None
