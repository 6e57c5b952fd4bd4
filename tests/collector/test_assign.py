"""Annotators' queues: `msbot assign` plans balanced queues with a shared share, keeps every round in the
append-only catalog (and its journal), and reports each annotator's progress."""
from collections import Counter

import pytest

from collector import Dataset, UserError, load_task
from collector.cli.app import main
from collector.format.assign import plan, progress, queue
from collector.record.synthetic import make_episode


@pytest.fixture
def ds_path(tmp_path):
    spec = load_task("pouring")
    with Dataset(tmp_path / "ds", create=True) as ds:
        for j in range(10):
            make_episode(ds, spec, [spec.actions[0].id] * 8, episode_id=f"ep-{j}", seed=j)
    return tmp_path / "ds"


def test_plan_balances_queues_and_shares_the_overlap():
    ids = [f"e{j}" for j in range(20)]
    pairs = plan(ids, ["a", "b", "c"], overlap=0.25, seed=1)
    per_episode = Counter(e for e, _ in pairs)
    assert set(per_episode) == set(ids)
    assert sorted(per_episode.values()).count(2) == 5                     # a quarter of 20 to two annotators
    assert all(len({w for e2, w in pairs if e2 == e}) == n for e, n in per_episode.items())   # two different ones
    load = Counter(w for _, w in pairs)
    assert max(load.values()) - min(load.values()) <= 1                   # 25 assignments over 3: 9, 8, 8
    assert plan(ids, ["a", "b", "c"], 0.25, seed=1) == pairs              # reproducible
    for bad in ((["a", "a"], 0.2), (["a"], 0.2), (["a", ""], 0.0), (["a", "b"], 1.5)):
        with pytest.raises(UserError):
            plan(ids, *bad)


def test_assign_command_rounds_progress_and_rebuild(ds_path, capsys):
    assert main(["assign", str(ds_path), "--annotators", "ana,ben", "--overlap", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "round 1: 10 episodes to 2 annotators, 2 of them to two" in out
    assert main(["assign", str(ds_path), "--annotators", "ana,ben"]) == 2                 # nothing left to assign
    assert "--reassign" in capsys.readouterr().err
    with Dataset(ds_path) as ds:
        cat = ds.catalog
        mine = [e for e, names in cat.assignments().items() if "ana" in names]
        assert len(mine) == 6
        cat.add_revision(mine[0], [0] * 8, "human", "ana")        # done: a human revision ...
        cat.review(mine[1], "accepted", "ana")                       # ... or a review
        cat.add_revision(mine[2], [0] * 8, "human", "ben")           # somebody else's work does not count
        rows = {p.annotator: p for p in progress(cat)}
        assert (rows["ana"].assigned, rows["ana"].done, rows["ana"].shared) == (6, 2, 2)
        q = queue(cat, "ana")
        assert [done for _, done in q] == [False] * 4 + [True] * 2 and {e for e, _ in q} == set(mine)
    # a new round replaces the queue of the episodes it names; the old round stays in the catalog and journal
    assert main(["assign", str(ds_path), "--annotators", "cleo", "--overlap", "0", "--reassign"]) == 0
    with Dataset(ds_path) as ds:
        assert set(w for names in ds.catalog.assignments().values() for w in names) == {"cleo"}
        assert ds.catalog.db.execute("SELECT COUNT(DISTINCT round) FROM assignments").fetchone()[0] == 2
        before = ds.catalog.assignments()
        ds.rebuild()
        assert ds.catalog.assignments() == before
    capsys.readouterr()
    assert main(["assign", str(ds_path)]) == 0                                           # progress only
    assert "cleo" in capsys.readouterr().out
