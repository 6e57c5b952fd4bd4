"""A task's stage vocabulary in a dataset: renames and merges for the whole dataset keep every revision's meaning,
survive `msbot catalog rebuild`, and a write killed at any point leaves the old vocabulary or the new one. Real
episode files, the real catalog and journal, the real command line."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

from collector import Dataset, load_task, parse_task
from collector.cli import main
from collector.format.spec import toml_document
from collector.format.stage_vocabulary import check_mapping, check_names
from collector.record.synthetic import make_episode

PEG = [0] * 4 + [5] * 3 + [4] * 3 + [1] * 2
TRUTH = [0] * 4 + [1] * 4 + [2] * 4


def make_dataset(root: Path, n: int = 3) -> Path:
    spec = load_task("peg_insertion")
    with Dataset(root, create=True) as ds:
        for k in range(n):
            make_episode(ds, spec, PEG, truth=TRUTH, episode_id=f"peg-{k}", seed=k, size=(32, 24),
                         rates={"rgb": 5.0, "depth": 5.0, "tactile": 5.0})
    return root


def msbot(capsys, *args) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def state(root: Path) -> dict:
    """The vocabulary chain and every revision with its version, comparably."""
    with Dataset(root) as ds:
        chain = ds.catalog.stage_chain("peg_insertion")
        return {"chain": {v: (c.stages, c.mapping, c.change) for v, c in chain.items()},
                "revisions": [(r.id, r.source, tuple(r.labels), r.vocabulary) for r in ds.catalog.revisions()]}


@pytest.fixture
def root(tmp_path):
    return make_dataset(tmp_path / "ds")


def test_rename_and_merge_keep_every_revision_meaning(root, capsys):
    rc, out, _ = msbot(capsys, "stages", "rename", root, "rotating", "turning", "--author", "ana")
    assert rc == 0 and "renamed 'turning'" in out and "first_insertion > turning > second_insertion" in out
    with Dataset(root) as ds:   # an annotator saves under the renamed stages (as the viewer does)
        human = ds.catalog.add_revision("peg-0", [0] * 6 + [1] * 2 + [2] * 4, "human", "ana", vocabulary=1)
    rc, out, _ = msbot(capsys, "stages", "merge", root, "turning", "second_insertion", "--into", "finish")
    assert rc == 0 and "stages now first_insertion > finish (stage vocabulary version 2)" in out

    with Dataset(root) as ds:
        truth = ds.catalog.newest("peg-0", "truth")
        # old revisions read back with their own names and labels, untouched
        assert truth.vocabulary == 0 and truth.labels == TRUTH
        assert ds.stage_names(truth) == ("first_insertion", "rotating", "second_insertion")
        assert ds.stage_names(ds.catalog.newest("peg-0", "human")) == ("first_insertion", "turning",
                                                                       "second_insertion")
        # ... and in the current stages through the maps
        assert ds.catalog.labels_in(truth) == [0] * 4 + [1] * 8
        assert ds.catalog.labels_in(human) == [0] * 6 + [1] * 6
        assert ds.catalog.labels_in(human, 0) == human.labels          # back through a rename: the same steps
        assert ds.catalog.labels_in(truth, 1) == TRUTH
        assert ds.catalog.labels_in(ds.catalog.add_revision("peg-1", [0] * 6 + [1] * 6, "human", "bo",
                                                            vocabulary=2), 1) is None   # a merge is not undone
        sel = {s.episode.id: s for s in ds.select()}
        assert sel["peg-0"].revision.id == human.id and sel["peg-0"].labels == [0] * 6 + [1] * 6
        assert sel["peg-2"].stages == ("first_insertion", "finish") and sel["peg-2"].labels == [0] * 4 + [1] * 8

    rc, out, _ = msbot(capsys, "stages", "show", root, "--json")
    shown = json.loads(out)[0]
    assert shown["stages"] == ["first_insertion", "finish"] and shown["version"] == 2
    assert [(v["version"], v["change"], v["revisions"]) for v in shown["versions"]] == \
        [(0, "spec", 3), (1, "rename", 1), (2, "merge", 1)]
    rc, out, _ = msbot(capsys, "info", root, "--json")
    assert json.loads(out)["tasks"]["peg_insertion"]["stages"] == ["first_insertion", "finish"]
    rc, out, _ = msbot(capsys, "info", root)
    assert "stages first_insertion > finish (stage vocabulary version 2)" in out

    # scored in the current stages: human (2 stages after the map) against truth (merged the same way)
    rc, out, _ = msbot(capsys, "label", "eval", root, "--source", "human", "--against", "truth", "--json")
    r = json.loads(out)
    by = {row["episode"]: row for row in r["rows"]}
    assert by["peg-0"]["accuracy"] == pytest.approx(10 / 12) and by["peg-1"]["accuracy"] == pytest.approx(10 / 12)

    before = state(root)
    for name in ("catalog.sqlite", "catalog.sqlite-wal", "catalog.sqlite-shm"):
        (root / name).unlink(missing_ok=True)
    rc, out, _ = msbot(capsys, "catalog", "rebuild", root)
    assert rc == 0 and state(root) == before and "stage names: peg_insertion at version 2" in out


@pytest.mark.parametrize("args, says", [
    (("rename", "nope", "x"), "no stage 'nope' (stages: first_insertion, rotating, second_insertion)"),
    (("rename", "rotating", "first_insertion"), "there is a stage 'first_insertion' already"),
    (("rename", "rotating", "a|b"), "'a|b' is not a stage name"),
    (("merge", "first_insertion", "second_insertion", "--into", "x"), "rotating lies between them"),
    (("merge", "rotating", "--into", "x"), "merging needs two or more different stages"),
    (("merge", "rotating", "second_insertion", "--into", "first_insertion"), "is the name of another stage"),
    (("rename", "rotating", "x", "--task", "pouring"), "--task 'pouring': no episode of that task"),
])
def test_bad_stage_changes_are_one_line_and_change_nothing(root, capsys, args, says):
    journal = (root / "journal.jsonl").read_bytes()
    rc, out, err = msbot(capsys, "stages", args[0], root, *args[1:])
    assert rc == 2 and says in err and err.count("\n") == 1 and err.startswith("msbot: error: "), err
    assert (root / "journal.jsonl").read_bytes() == journal


def test_a_vocabulary_is_checked_as_it_is_written(root):
    with pytest.raises(Exception, match="named twice"):
        check_names(["a", "b", "a"])
    with pytest.raises(Exception, match="does not map 3 stages onto 2 in order"):
        check_mapping([0, 2, 1], 3, 2)
    with Dataset(root) as ds:
        with pytest.raises(Exception, match="needs the spec's stages"):
            ds.catalog.add_stage_vocabulary("peg_insertion", ["a", "b"], None, "propose", "x")
        with pytest.raises(Exception, match="not one set of 2"):
            ds.catalog.add_stage_vocabulary("peg_insertion", ["a", "b"], None, "propose", "x", base=["p", "q"])
        v = ds.propose_stages("peg_insertion", ["align", "insert", "turn", "push"], "llm:test")
        with pytest.raises(Exception, match=r"stage labels must lie in 0\.\.3"):
            ds.catalog.add_revision("peg-0", [0] * 6 + [4] * 6, "llm", "x", vocabulary=v.version)
        with pytest.raises(Exception, match="no stage vocabulary version 7"):
            ds.catalog.add_revision("peg-0", [0] * 12, "llm", "x", vocabulary=7)
        with pytest.raises(Exception, match="changed meanwhile"):
            ds.rename_stage("peg_insertion", "turn", "rotate", "ana", expect_version=0)
        # a proposal's stages are not the old ones renamed: what was labelled before keeps its own, unread now
        truth = ds.catalog.newest("peg-0", "truth")
        assert ds.catalog.labels_in(truth) is None and ds.catalog.current("peg-0") is None
        assert ds.stage_names(truth) == ("first_insertion", "rotating", "second_insertion")
        llm = ds.catalog.add_revision("peg-0", [0] * 3 + [1] * 3 + [2] * 3 + [3] * 3, "llm", "x", vocabulary=1)
        assert ds.catalog.current("peg-0").id == llm.id
        # an episode whose spec has another number of stages cannot join the task now: one line, not registered
        doc = tomllib.loads(load_task("peg_insertion").source)
        doc["stages"] = ["a", "b"]
        del doc["rules"], doc["default_rules"]
        with pytest.raises(Exception, match="its spec has 2 stages; task peg_insertion's stages in this dataset "
                                            "start from 3"):
            make_episode(ds, parse_task(toml_document(doc)), PEG, episode_id="peg-9", size=(32, 24))
        assert "peg-9" not in {e.id for e in ds.catalog.episodes()}


def test_human_revisions_export_and_import_with_their_stages(root):
    with Dataset(root) as ds:
        ds.rename_stage("peg_insertion", "rotating", "turning", "ana")
        ds.catalog.add_revision("peg-0", [0] * 6 + [1] * 2 + [2] * 4, "human", "ana", vocabulary=1)
        items = ds.catalog.export_human()
    assert items[0]["vocabulary"] == 1 and items[0]["stages"] == ["first_insertion", "turning", "second_insertion"]
    other = make_dataset(root.parent / "other")
    with Dataset(other) as ds:
        with pytest.raises(Exception, match="nothing was imported"):
            ds.catalog.import_human(items)
        ds.rename_stage("peg_insertion", "rotating", "turning", "bo")
        assert ds.catalog.import_human(items) == 1
        assert ds.catalog.revisions(source="human")[0].vocabulary == 1


WRITER = textwrap.dedent("""
    import os, signal, sys
    from collector import Dataset
    from collector.format import journal
    how = sys.argv[2]
    real = journal.Journal.append

    def append(self, entries):
        if entries[0]["op"] != "vocabulary":
            return real(self, entries)
        if how == "torn":   # killed in the middle of writing the line: never acknowledged
            data = journal.encode(entries[0])
            with open(self.path, "ab") as f:
                f.write(data[: len(data) // 2])
                f.flush()
                os.fsync(f.fileno())
        else:               # killed after the line is durable, before SQLite commits it
            real(self, entries)
        os.kill(os.getpid(), signal.SIGKILL)
    journal.Journal.append = append
    with Dataset(sys.argv[1]) as ds:
        ds.merge_stages("peg_insertion", ["rotating", "second_insertion"], "finish", "ana")
""")


@pytest.mark.parametrize("how, after", [("torn", ("first_insertion", "rotating", "second_insertion")),
                                        ("appended", ("first_insertion", "finish"))])
def test_kill_9_mid_change_leaves_the_old_or_the_new_vocabulary(root, tmp_path, how, after):
    with Dataset(root) as ds:
        ds.rename_stage("peg_insertion", "rotating", "rotating_", "ana")
        ds.rename_stage("peg_insertion", "rotating_", "rotating", "ana")
    before = state(root)
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    p = subprocess.run([sys.executable, str(script), str(root), how], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert p.returncode == -signal.SIGKILL, p.stderr[-500:]
    live = state(root)   # opening applies a line the killed writer appended, or cuts its torn one off
    with Dataset(root) as ds:
        assert ds.stage_vocabulary("peg_insertion").stages == after
        for v, voc in ds.catalog.stage_chain("peg_insertion").items():   # every version whole
            check_names(voc.stages)
            if voc.mapping is not None:
                check_mapping(voc.mapping, ds.catalog.stage_chain("peg_insertion")[v - 1].size, voc.size)
    assert live["revisions"] == before["revisions"]
    assert len(live["chain"]) == len(before["chain"]) + (how == "appended")
    for name in ("catalog.sqlite", "catalog.sqlite-wal", "catalog.sqlite-shm"):
        (root / name).unlink(missing_ok=True)
    with Dataset(root, open_catalog=False) as ds:
        ds.rebuild()
    assert state(root) == live


def test_a_catalog_from_before_vocabularies_gains_the_column(root):
    import sqlite3
    db = sqlite3.connect(root / "catalog.sqlite")   # as an old catalog: no vocabulary column, no table
    db.executescript("DROP TRIGGER revisions_no_update; DROP TABLE vocabularies;"
                     "ALTER TABLE revisions DROP COLUMN vocabulary;")
    db.close()
    with Dataset(root) as ds:
        assert [r.vocabulary for r in ds.catalog.revisions()] == [0, 0, 0]
        v = ds.rename_stage("peg_insertion", "rotating", "turning", "ana")
        assert v.version == 1 and ds.catalog.labels_in(ds.catalog.newest("peg-0", "truth")) == TRUTH
