"""Segmental F1@{10,25,50} and Edit on hand-made label sequences; every expected number is worked out by hand in the
comments."""
import pytest

from collector.errors import UserError
from labeler.evaluate import edit_score, f1, parse_source, score, segment_counts, segments, summarise

TAUS = (0.10, 0.25, 0.50)


def test_segments_are_maximal_runs():
    lab, start, end = segments([0, 0, 1, 1, 1, 0, 2])
    assert lab.tolist() == [0, 1, 0, 2] and start.tolist() == [0, 2, 5, 6] and end.tolist() == [2, 5, 6, 7]
    assert [len(x) for x in segments([])] == [0, 0, 0]


def test_identical_sequences_score_100():
    a = [0] * 3 + [1] * 4 + [2] * 2
    assert all(segment_counts(a, a, t) == (3, 0, 0) for t in TAUS)
    assert f1(3, 0, 0) == 100.0 and edit_score(a, a) == 100.0
    s = score(a, a, 3)
    assert s.accuracy == 1.0 and s.boundary_errors == [0, 0] and s.row()["f1"] == {"10": 100.0, "25": 100.0,
                                                                                   "50": 100.0}


def test_one_stage_sequences():
    assert segment_counts([0] * 5, [0] * 5, 0.5) == (1, 0, 0) and edit_score([0] * 5, [0] * 5) == 100.0
    # one segment [0,10) against [0,5) + [5,10): IoU 5/10 = 0.5 is a hit even at 50 (>=); the 1-run is missed
    assert all(segment_counts([0] * 10, [0] * 5 + [1] * 5, t) == (1, 0, 1) for t in TAUS)
    assert f1(1, 0, 1) == pytest.approx(200 / 3)            # 2*1 / (2*1 + 0 + 1)
    assert edit_score([0] * 10, [0] * 5 + [1] * 5) == 50.0   # [0] vs [0, 1]: one insertion over 2


def test_shifted_boundary_fails_the_higher_thresholds_first():
    ref = [0] * 10 + [1] * 10
    # [0,16) vs [0,10): 10/16; [16,20) vs [10,20): 4/10 = 0.4, a hit at 10 and 25, a miss at 50
    got = [0] * 16 + [1] * 4
    assert [segment_counts(got, ref, t) for t in TAUS] == [(2, 0, 0), (2, 0, 0), (1, 1, 1)]
    assert f1(1, 1, 1) == 50.0 and edit_score(got, ref) == 100.0   # same order of stages: Edit does not see shifts
    # [18,20) vs [10,20): 2/10 = 0.2, a hit at 10 only
    assert [segment_counts([0] * 18 + [1] * 2, ref, t) for t in TAUS] == [(2, 0, 0), (1, 1, 1), (1, 1, 1)]


def test_over_segmentation_lowers_edit_and_f1():
    ref = [0] * 4 + [1] * 4 + [2] * 4
    got = [0] * 4 + [1] * 2 + [0] + [1] + [2] * 4   # runs 0 [0,4), 1 [4,6), 0 [6,7), 1 [7,8), 2 [8,12)
    # 0 [0,4): IoU 1, hit; 1 [4,6) vs [4,8): 2/4 = 0.5, hit; 0 [6,7) overlaps no 0-run: false positive;
    # 1 [7,8) vs [4,8): 1/4, but that run is matched already: false positive; 2: hit. TP 3, FP 2, FN 0
    assert all(segment_counts(got, ref, t) == (3, 2, 0) for t in TAUS)
    assert f1(3, 2, 0) == 75.0                               # 6 / (6 + 2)
    assert edit_score(got, ref) == pytest.approx(60.0)       # [0,1,0,1,2] vs [0,1,2]: 2 deletions over 5
    assert edit_score(ref, got) == pytest.approx(60.0)


def test_wrong_label_is_a_false_positive_and_a_miss():
    got, ref = [0, 0, 2, 2], [0, 0, 1, 1]
    assert segment_counts(got, ref, 0.1) == (1, 1, 1) and f1(1, 1, 1) == 50.0
    assert edit_score(got, ref) == 50.0                      # [0,2] vs [0,1]: one substitution over 2


def test_empty_sequences():
    assert segment_counts([], [], 0.5) == (0, 0, 0) and f1(0, 0, 0) == 100.0 and edit_score([], []) == 100.0
    assert segment_counts([0, 0], [], 0.5) == (0, 1, 0) and f1(0, 1, 0) == 0.0


def test_summary_pools_counts_and_averages_episodes():
    a = score([0] * 16 + [1] * 4, [0] * 10 + [1] * 10, 2, "a")             # @50: (1, 1, 1), F1 50; boundary 1 off 6
    b = score([0] * 4 + [1] * 2 + [0] + [1] + [2] * 4, [0] * 4 + [1] * 4 + [2] * 4, 3, "b")   # (3, 2, 0), F1 75
    r = summarise([a, b], "x", "y")
    assert r["segments"]["50"] == {"tp": 4, "fp": 3, "fn": 1}
    assert r["f1"]["50"] == pytest.approx(200 * 4 / (8 + 3 + 1), abs=1e-3)   # pooled, not (50 + 75) / 2
    assert r["f1_episode_mean"]["50"] == 62.5                  # (50 + 75) / 2
    assert r["f1"]["10"] == pytest.approx(200 * 5 / (10 + 2), abs=1e-3)     # (2, 0, 0) + (3, 2, 0)
    assert r["edit"] == 80.0                                   # (100 + 60) / 2
    # boundary 1: errors 6 (a) and 0 (b: first step above stage 0 is 4 in both); boundary 2 only in b
    assert r["boundaries"] == [{"boundary": 1, "episodes": 2, "mean": 3.0, "max": 6},
                               {"boundary": 2, "episodes": 1, "mean": 0.0, "max": 0}]
    assert summarise([])["f1"] is None and summarise([])["boundaries"] == []


@pytest.mark.parametrize("text, ok", [("rule", True), ("human", True), ("human:alice", True), ("truth", True),
                                      ("human:", False), ("human: ", False), ("robot", False), ("rule:x", False)])
def test_parse_source(text, ok):
    if ok:
        assert parse_source(text, "--against") == text
    else:
        with pytest.raises(UserError, match="--against"):
            parse_source(text, "--against")
