"""`msbot label eval` with annotators (human:NAME) and `msbot label agreement`, on real episodes with human revisions
whose boundary shifts are known, so every number below is worked out by hand.

Truth of the fixture's episodes (boundaries = first step of stages 2, 3, 4): pour-0 (35 steps) 11, 17, 29; pour-1
(15) 4, 7, 12; pour-2 (19) 3, 7, 16. alice moves boundary 2 by +3 in all three; bob moves boundary 1 by -2 in pour-0
and pour-1; carol labels pour-0 as the truth but splits stage 3 with two steps of stage 2 (an over-segmentation)."""
import json

import cv2
import numpy as np
import pytest
from labeler_testkit import ids, seq

from collector import Dataset, load_task
from collector.cli import main
from collector.format.stages import labels_from_boundaries
from collector.record.synthetic import make_episode

TRUTH = {"pour-0": ((11, 17, 29), 35), "pour-1": ((4, 7, 12), 15), "pour-2": ((3, 7, 16), 19)}


def run(capsys, *argv):
    code = main(["label", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def annotated(dataset, capsys):
    for eid, ((b1, b2, b3), n) in TRUTH.items():
        dataset.catalog.add_revision(eid, labels_from_boundaries((b1, b2 + 3, b3), n), "human", "alice")
    for eid in ("pour-0", "pour-1"):
        (b1, b2, b3), n = TRUTH[eid]
        dataset.catalog.add_revision(eid, labels_from_boundaries((b1 - 2, b2, b3), n), "human", "bob")
    dataset.catalog.add_revision("pour-0", [0] * 11 + [1] * 6 + [2] * 5 + [1] * 2 + [2] * 5 + [3] * 6, "human",
                                 "carol")
    assert run(capsys, "rules", dataset.root, "--rules", "code")[0] == 0   # rule labels equal the truth here
    return dataset


def test_eval_one_annotator_against_truth(annotated, capsys):
    code, out, _ = run(capsys, "eval", annotated.root, "--source", "human:alice", "--against", "truth", "--json")
    r = json.loads(out)
    assert code == 0 and r["episodes"] == 3
    assert r["accuracy"] == round(60 / 69, 6)                  # 3 steps off in each episode
    # stage 2 grows by 3, stage 3 shrinks by 3. pour-1: [4,10) vs [4,7) IoU 3/6 = 0.5 (a hit at 50), [10,12) vs
    # [7,12) 2/5 (a miss at 50); every other IoU >= 4/7. So at 50: 11 hits, 1 FP, 1 FN in 12 segments per side
    assert r["f1"] == {"10": 100.0, "25": 100.0, "50": round(200 * 11 / 24, 3)}
    assert r["segments"]["50"] == {"tp": 11, "fp": 1, "fn": 1}
    assert r["f1_episode_mean"]["50"] == round((100 + 75 + 100) / 3, 3)   # pour-1: 6 / 8
    assert r["edit"] == 100.0                                  # same stages in the same order
    assert [(b["boundary"], b["mean"], b["max"]) for b in r["boundaries"]] == [(1, 0, 0), (2, 3, 3), (3, 0, 0)]
    assert r["rows"][1]["f1"]["50"] == 75.0 and r["rows"][1]["boundary_errors"] == [0, 3, 0]


def test_eval_annotator_against_annotator_and_newest_human(annotated, capsys):
    code, out, _ = run(capsys, "eval", annotated.root, "--source", "human:bob", "--against", "human:alice", "--json")
    r = json.loads(out)
    # bob did not label pour-2. pour-1: bob [2,7) vs alice [4,10) IoU 3/8 and [7,12) vs [10,12) 2/5 miss at 50
    assert code == 0 and r["episodes"] == 2 and r["skipped"] == [{"episode": "pour-2", "missing": "human:bob"}]
    assert r["accuracy"] == 0.8                                # 5 steps off in each of 35 + 15
    assert r["f1"] == {"10": 100.0, "25": 100.0, "50": 75.0}   # 6 / 8 hits: 12 / 16
    assert [(b["mean"], b["max"]) for b in r["boundaries"]] == [(2, 2), (3, 3), (0, 0)]
    # plain `human`: the newest human revision by anyone (carol on pour-0, bob on pour-1, alice on pour-2)
    code, out, _ = run(capsys, "eval", annotated.root, "--source", "human", "--against", "truth", "--json")
    rows = {row["episode"]: row for row in json.loads(out)["rows"]}
    assert rows["pour-0"]["accuracy"] == round(33 / 35, 6) and rows["pour-0"]["edit"] == pytest.approx(66.667)
    assert rows["pour-1"]["accuracy"] == round(13 / 15, 6) and rows["pour-2"]["accuracy"] == round(16 / 19, 6)


def test_eval_table_and_summary(annotated, capsys):
    code, out, _ = run(capsys, "eval", annotated.root, "--source", "human:carol", "--against", "truth")
    assert code == 0
    # carol on pour-0: runs 0,1,2,1,2,3 against 0,1,2,3. Her [17,22) takes truth's [17,29) (5/12) at 10 and 25;
    # [22,24) and [24,29) are false positives: TP 4, FP 2 -> 80; at 50 nothing takes [17,29): TP 3, FP 3, FN 1 -> 60
    row = next(line.split() for line in out.splitlines() if line.startswith("pour-0"))
    assert row == ["pour-0", "35", "94.29", "80.0", "80.0", "60.0", "66.7", "0.00", "0"]
    flat = " ".join(out.split())
    assert "F1@{10,25,50} 80.0 / 80.0 / 60.0" in flat and "edit 66.7" in flat
    assert "boundary 1: mean 0.0, max 0 steps; boundary 2: mean 0.0" in flat


def test_agreement_pairs_and_matrix(annotated, capsys):
    code, out, _ = run(capsys, "agreement", annotated.root, "--json")
    r = json.loads(out)
    assert code == 0 and r["sources"] == ["rule", "truth"]
    assert r["annotators"] == [{"name": "human:alice", "episodes": 3}, {"name": "human:bob", "episodes": 2},
                               {"name": "human:carol", "episodes": 1}]
    pairs = {(p["source"], p["against"]): p for p in r["pairs"]}
    assert [k for k, p in pairs.items() if p["kind"] == "annotators"] == [
        ("human:alice", "human:bob"), ("human:alice", "human:carol"), ("human:bob", "human:carol")]
    ab = pairs["human:alice", "human:bob"]
    assert (ab["episodes"], ab["accuracy"], ab["f1"], ab["edit"], ab["mean_boundary_error"]) == (
        2, 0.8, {"10": 100.0, "25": 100.0, "50": 75.0}, 100.0, round(5 / 3, 3))
    # alice against carol (pour-0 only): alice's four runs each find a carol run (her stage 3 [20,29) takes
    # carol's [24,29), 5/9), two of carol's six are left: TP 4, FN 2 -> 80 at every threshold; Edit 1 - 2/6
    ac = pairs["human:alice", "human:carol"]
    assert ac["episodes"] == 1 and ac["f1"] == {"10": 80.0, "25": 80.0, "50": 80.0}
    assert ac["edit"] == pytest.approx(66.667) and ac["accuracy"] == round(30 / 35, 6)
    # bob's [17,29) ties 5/12 with carol's [17,22) and [24,29): a hit at 10 and 25, not at 50
    assert pairs["human:bob", "human:carol"]["f1"] == {"10": 80.0, "25": 80.0, "50": 60.0}
    # sources are scored against each annotator, over the episodes that annotator labelled
    assert pairs["truth", "human:alice"]["f1"] == pairs["rule", "human:alice"]["f1"] == {
        "10": 100.0, "25": 100.0, "50": round(200 * 11 / 24, 3)}
    assert pairs["truth", "human:bob"]["episodes"] == 2 and pairs["truth", "human:bob"]["f1"]["50"] == 100.0
    assert pairs["truth", "human:carol"]["f1"] == {"10": 80.0, "25": 80.0, "50": 60.0}
    m = r["matrix"]
    assert m["labellers"] == ["human:alice", "human:bob", "human:carol", "rule", "truth"] and m["metric"] == "f1@25"
    assert m["values"][0][0] is None and m["values"][0][2] == 80.0 and m["values"][3][4] == 100.0
    assert m["shared"][0] == [3, 2, 1, 3, 3] and m["shared"][2][2] == 1


def test_agreement_table_png_and_episode_filter(annotated, capsys, tmp_path):
    png = tmp_path / "agreement.png"
    code, out, _ = run(capsys, "agreement", annotated.root, "--png", png)
    assert code == 0
    row = next(line.split() for line in out.splitlines() if line.startswith("human:bob") and "human:carol" in line)
    # steps 9, 10 and 22, 23 differ (31 / 35); boundary errors 2, 0, 0
    assert row == ["human:bob", "human:carol", "1", "88.57", "80.0", "80.0", "60.0", "66.7", "0.67"]
    assert "alice (3 episodes), bob (2 episodes), carol (1 episode)" in " ".join(out.split())
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = cv2.imread(str(png))
    assert img is not None and img.ndim == 3 and 300 <= img.shape[0] <= 1500 and 500 <= img.shape[1] <= 2000
    # the grey diagonal, and viridis' top (100) as well as a lower value (80) appear as cell colours
    viridis = cv2.applyColorMap(np.array([[255], [204]], np.uint8), cv2.COLORMAP_VIRIDIS)[:, 0]
    colours = {tuple(int(c) for c in px) for px in img.reshape(-1, 3)}
    assert (200, 200, 200) in colours and {tuple(int(c) for c in v) for v in viridis} <= colours

    code, out, _ = run(capsys, "agreement", annotated.root, "--episode", "pour-2", "--json")
    r = json.loads(out)
    assert code == 0 and [a["name"] for a in r["annotators"]] == ["human:alice"]
    assert {(p["kind"], p["source"], p["episodes"]) for p in r["pairs"]} == {("source", "rule", 1),
                                                                             ("source", "truth", 1)}


@pytest.mark.parametrize("argv, needle", [
    (["eval", "{ds}", "--source", "rule", "--against", "human:"], "--against 'human:': give the annotator's name"),
    (["eval", "{ds}", "--source", "robot", "--against", "truth"], "--source 'robot': expected one of rule, llm"),
    (["eval", "{ds}", "--source", "human:dave", "--against", "truth"], "no human revisions by 'dave'"),
    (["agreement", "{ds}", "--episode", "ghost"], "no episode 'ghost'"),
    (["agreement", "{ds}", "--png", "{tmp}/m.jpg"], "give a name ending in .png"),
    (["agreement", "{ds}", "--png", "{tmp}/no/such/m.png"], "no such directory"),
])
def test_bad_input_is_one_line_and_exit_2(annotated, capsys, tmp_path, argv, needle):
    code, _, err = run(capsys, *[a.format(ds=annotated.root, tmp=tmp_path) for a in argv])
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("msbot: error: ") and needle in lines[0], err
    assert not (tmp_path / "m.jpg").exists()


def test_agreement_without_human_labels(dataset, capsys):
    code, _, err = run(capsys, "agreement", dataset.root)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "no human labels" in err


def test_agreement_needs_a_second_labeller(tmp_path, capsys):
    spec = load_task("pouring")
    ds = Dataset(tmp_path / "one", create=True)
    make_episode(ds, spec, ids(spec, seq(("x+", 2), ("phi-", 2), ("hold", 2), ("phi+", 2))), episode_id="e",
                 size=(16, 12))
    ds.catalog.add_revision("e", [0, 0, 1, 1, 2, 2, 3, 3], "human", "alice")
    ds.close()
    code, _, err = run(capsys, "agreement", tmp_path / "one")
    assert code == 2 and "no episode was labelled by two annotators" in err and len(err.strip().splitlines()) == 1
