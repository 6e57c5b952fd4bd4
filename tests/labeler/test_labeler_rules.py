import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from labeler_testkit import PEG, PEG_TRUTH, POURING, POURING_TRUTH, ids, seq

from collector import UserError, load_task
from collector.format.stages import boundaries_from_labels, labels_from_boundaries
from labeler.evaluate import evaluate, score
from labeler.rules import label_dataset, rule_labels
from labeler.runs import decode, encode, format_runs, format_steps, parse_runs


def test_pouring_paper_rules_on_a_hand_built_sequence(pouring):
    r = rule_labels(pouring, ids(pouring, POURING), "paper")
    # first phi- at 11; first hold after it at 17 (the lone phi- inside holding does not matter); first phi+ at 29
    assert r.boundaries == [11, 17, 29]
    assert r.labels.tolist() == POURING_TRUTH
    assert r.missing == [] and r.trimmed == 0


def test_pouring_code_rules_trim_leading_holds_and_keep_them_as_stage_0(pouring):
    names = seq(("hold", 4), ("phi-", 2), ("hold", 3), ("phi+", 2))
    paper = rule_labels(pouring, ids(pouring, names), "paper")
    code = rule_labels(pouring, ids(pouring, names), "code")
    assert paper.boundaries == code.boundaries == [4, 6, 9]   # trimming holds cannot move a -phi boundary
    assert code.trimmed == 4 and code.info()["trimmed_steps_labelled"] == "stage 0"
    assert code.labels[:4].tolist() == [0] * 4 and len(code.labels) == len(names)
    # only leading holds with index <= 10 are dropped: a later hold is not touched
    long_holds = seq(("hold", 14), ("phi-", 1), ("hold", 1), ("phi+", 1))
    assert rule_labels(pouring, ids(pouring, long_holds), "code").trimmed == 11


def test_peg_paper_and_code_variants_differ_where_rotation_pauses(peg):
    paper = rule_labels(peg, ids(peg, PEG), "paper")
    code = rule_labels(peg, ids(peg, PEG), "code")
    assert paper.boundaries == [13, 21]            # first z- after the first phi+
    assert code.boundaries == [13, 21]             # right after the last phi+
    assert paper.labels.tolist() == PEG_TRUTH
    # a hold and an x correction after rotating: the paper waits for z-, the code starts right after the last phi+
    names = seq(("z-", 3), ("phi+", 4), ("hold", 2), ("x+", 1), ("z-", 3))
    assert rule_labels(peg, ids(peg, names), "paper").boundaries == [3, 10]
    assert rule_labels(peg, ids(peg, names), "code").boundaries == [3, 7]


def test_missing_transition_puts_remaining_boundaries_at_the_end_and_flags_it(peg):
    r = rule_labels(peg, ids(peg, seq(("x+", 3), ("z-", 5))))   # the key was aligned: no rotation
    assert r.boundaries == [8, 8] and r.missing == ["rotating", "second_insertion"]
    assert r.labels.tolist() == [0] * 8 and r.info()["missing"] == r.missing


def test_unknown_rule_set_is_a_user_error(pouring):
    try:
        rule_labels(pouring, [0, 1], "nope")
    except UserError as e:
        assert "nope" in str(e)
    else:
        raise AssertionError("expected UserError")


def test_dataset_rules_match_truth_and_rerun_adds_nothing(dataset):
    s = label_dataset(dataset, "paper")
    assert s == {"episodes": 3, "stored": 3, "unchanged": 0, "missing": [], "unreadable": []}
    r = evaluate(dataset, "rule", "truth")
    assert r["accuracy"] == 1.0 and r["worst_boundary_error"] == 0 and r["episodes"] == 3
    rev = dataset.catalog.newest("pour-0", "rule")
    assert rev.author == "rules:paper" and rev.info["boundaries"] == [11, 17, 29]
    assert label_dataset(dataset, "paper")["unchanged"] == 3
    assert len(dataset.catalog.revisions(source="rule")) == 3
    assert label_dataset(dataset, "code")["stored"] == 3    # another rule set is another author


def test_score_counts_frames_and_boundary_errors():
    s = score([0, 0, 1, 1, 2, 2], [0, 1, 1, 1, 1, 2], 3)
    assert s.matching == 4 and s.boundary_errors == [1, 1]
    assert s.row()["worst_boundary_error"] == 1


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 4), max_size=300), st.sets(st.integers(0, 300), max_size=5))
def test_run_length_encoding_round_trips(actions, cuts):
    names = load_task("pouring").vocabulary.names
    runs = encode(actions, cuts)
    assert decode(runs).tolist() == actions
    assert sum(r.count for r in runs) == len(actions)
    assert all(r.count >= 1 for r in runs)
    assert all(c in {r.start for r in runs} for c in cuts if 0 < c < len(actions))
    for numbered in (False, True):
        assert decode(parse_runs(format_runs(runs, names, numbered), names)).tolist() == actions
        assert decode(parse_runs(format_steps(actions, names, numbered), names)).tolist() == actions
    merged = encode(actions)
    assert all(a.symbol != b.symbol for a, b in zip(merged, merged[1:]))
    assert parse_runs(format_runs(runs, names), names) == merged


@given(st.lists(st.integers(0, 50), min_size=3, max_size=3).map(sorted), st.integers(50, 80))
def test_boundaries_and_labels_invert_each_other(bounds, n):
    labels = labels_from_boundaries(bounds, n)
    assert np.all(np.diff(labels) >= 0)
    assert boundaries_from_labels(labels, 4) == bounds


def test_run_text_format(pouring):
    actions = ids(pouring, seq(("x+", 3), ("hold", 1), ("phi-", 2)))
    names = pouring.vocabulary.names
    runs = encode(actions)
    assert format_runs(runs, names) == "[x+*3, hold*1, phi-*2]"
    assert format_runs(runs, names, numbered=True) == "[0:x+*3, 1:hold*1, 2:phi-*2]"
    for bad in ("x+*3", "[jump*2]", "[x+*0]"):
        try:
            parse_runs(bad, names)
        except UserError:
            continue
        raise AssertionError(f"{bad!r} parsed")
