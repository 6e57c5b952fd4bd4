"""`msbot export mcap`: copies read back with collector.Episode carry the catalog's current labels as /stage."""
import json

import numpy as np

from collector import Dataset, Episode


def test_mcap_copies_carry_current_labels(msbot, pouring_ds, tmp_path, capsys):
    out = tmp_path / "labelled"
    assert msbot(["export", "mcap", pouring_ds, out, "--labels", "human,rule", "--split", "20/10"]) == 0
    with Dataset(pouring_ds) as src, Dataset(out) as dst:
        kept = [e for e in src.catalog.episodes() if e.status != "rejected"]
        assert sorted(e.id for e in dst.catalog.episodes()) == sorted(e.id for e in kept)
        for e in kept:
            rev = src.catalog.current(e.id, ("human", "rule"))
            with Episode(src.path_of(e)) as a, dst.open(e.id) as b:
                stage = b.read("stage")
                assert [m.message["stage"] for m in stage] == rev.labels
                assert [m.message["name"] for m in stage] == [b.spec.stages[s] for s in rev.labels]
                assert {(m.message["source"], m.message["revision"]) for m in stage} == {(rev.source, rev.id)}
                assert np.array_equal(b.times("stage"), a.times("action"))
                assert b.streams["stage"].schema == "msbot.Stage"
                for name, info in a.streams.items():      # every source message kept, bytes and times
                    assert b.streams[name].count == info.count and b.streams[name].schema == info.schema
                    sa, sb = a.read(name), b.read(name)
                    assert [(m.t_ns, m.stamp_ns, m.data) for m in sa] == [(m.t_ns, m.stamp_ns, m.data) for m in sb]
                assert b.meta == a.meta
                labels = b.metadata["msbot.labels"]
                assert json.loads(labels["labels"]) == rev.labels and labels["source"] == rev.source
                assert labels["split"] in ("train", "val")
            # the new catalog: registered, the exported labels current, the review kept
            assert dst.catalog.current(e.id, ("human", "rule")).labels == rev.labels
            assert dst.catalog.episode(e.id).status == e.status
    capsys.readouterr()
    assert msbot(["info", out, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["count"] == len(kept)


def test_mcap_reexport_replaces_stage_and_filters(msbot, pouring_ds, tmp_path, capsys):
    first, second = tmp_path / "a", tmp_path / "b"
    assert msbot(["export", "mcap", pouring_ds, first, "--labels", "rule"]) == 0
    assert msbot(["export", "mcap", first, second, "--labels", "human,rule", "--only-accepted"]) == 0
    with Dataset(pouring_ds) as src, Dataset(second) as dst:
        accepted = sorted(e.id for e in src.catalog.episodes(status="accepted"))
        assert sorted(e.id for e in dst.catalog.episodes()) == accepted
        for eid in accepted:
            with dst.open(eid) as ep:
                assert ep.streams["stage"].count == ep.streams["action"].count   # one /stage channel, replaced
                assert [m.message["stage"] for m in ep.read("stage")] == src.catalog.current(eid, ("rule",)).labels
    capsys.readouterr()
    assert msbot(["export", "mcap", pouring_ds, second]) == 2                    # never overwrites
    err = capsys.readouterr().err
    assert err.startswith("msbot: error: ") and err.count("\n") == 1
    assert msbot(["export", "mcap", pouring_ds, tmp_path / "c", "--labels", "llm"]) == 2   # nothing to export
    assert not (tmp_path / "c").exists() and not (tmp_path / "c.tmp").exists()


def test_rrd_of_an_exported_copy_shows_its_stage_labels(msbot, pouring_ds, tmp_path, capsys):
    from rerun.chunk import RrdReader
    out = tmp_path / "labelled"
    assert msbot(["export", "mcap", pouring_ds, out, "--labels", "human,rule"]) == 0
    with Dataset(out) as dst:
        row = dst.catalog.episodes()[0]
        path, rev = dst.path_of(row), dst.catalog.current(row.id, ("human", "rule"))
    rrd = tmp_path / "copy.rrd"
    assert msbot(["export", "rrd", path, rrd]) == 0          # the file alone, no catalog
    lines = RrdReader(rrd).store().summary().splitlines()
    assert any(line.startswith(f"/labels/{rev.source} ") and "StateChange:state" in line for line in lines), lines


def test_mcap_copies_of_a_joint_space_robot(msbot, arm_ds, tmp_path):
    """Continuous actions, a state vector, cameras by their own names: copied whole, the labels as /stage."""
    out = tmp_path / "arm"
    assert msbot(["export", "mcap", arm_ds, out, "--labels", "rule", "--split", "2/1"]) == 0
    with Dataset(arm_ds) as src, Dataset(out) as dst:
        rows = src.catalog.episodes()
        assert sorted(e.id for e in dst.catalog.episodes()) == sorted(e.id for e in rows)
        for e in rows:
            with Episode(src.path_of(e)) as a, dst.open(e.id) as b:
                assert [m.message["stage"] for m in b.read("stage")] == src.catalog.current(e.id, ("rule",)).labels
                assert set(b.streams) == set(a.streams) | {"stage"}
                assert np.array_equal(b.action_values(), a.action_values()) and b.names("action") == a.names("action")
                assert np.array_equal(b.vectors("state")[1], a.vectors("state")[1])
                assert np.array_equal(b.read("gripper_depth")[-1].value, a.read("gripper_depth")[-1].value)
                assert b.spec.action_vector == a.spec.action_vector
