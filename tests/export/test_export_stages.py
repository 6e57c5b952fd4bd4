"""Exports and training sets of a dataset whose stages were renamed and merged: labels and names in the current
stages; the copies' catalog knows them; a LeRobot export imported again keeps them."""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from collector import Dataset, load_task
from collector.record.synthetic import make_episode

N = 18
TRUTH = [0] * 6 + [1] * 6 + [2] * 6          # peg: first_insertion, rotating, second_insertion
HUMAN = [0] * 5 + [1] * 8 + [2] * 5


@pytest.fixture
def merged_ds(tmp_path):
    """Two peg episodes: truth (stages of the spec), a human revision of one under renamed stages, then the last two
    stages merged into "finish"."""
    spec = load_task("peg_insertion")
    with Dataset(tmp_path / "ds", create=True) as ds:
        ids = [a.id for a in spec.actions]
        for j in range(2):
            make_episode(ds, spec, [ids[(k // 3 + j) % len(ids)] for k in range(N)], truth=TRUTH,
                         episode_id=f"peg-{j}", seed=j, size=(32, 24), rates={"rgb": 5.0, "depth": 5.0,
                                                                            "tactile": 5.0})
        ds.rename_stage("peg_insertion", "rotating", "turning", "ana")
        ds.catalog.add_revision("peg-1", HUMAN, "human", "ana", vocabulary=1)
        ds.merge_stages("peg_insertion", ["turning", "second_insertion"], "finish", "ana")
    return tmp_path / "ds"


def current(labels):
    return [min(x, 1) for x in labels]


def test_lerobot_export_writes_the_current_stages_and_imports_back(msbot, merged_ds, tmp_path):
    out = tmp_path / "lerobot"
    assert msbot(["export", "lerobot", merged_ds, out, "--labels", "human,truth"]) == 0
    info = json.loads((out / "meta/info.json").read_text())
    assert info["msbot"]["stages"] == ["first_insertion", "finish"]
    data = pa.concat_tables([pq.read_table(f) for f in sorted((out / "data").rglob("*.parquet"))]).to_pydict()
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert len(episodes) == 2
    for e in episodes:
        rows = slice(e["dataset_from_index"], e["dataset_to_index"])
        want = current(HUMAN if e["msbot/source_episode"] == "peg-1" else TRUTH)
        assert data["observation.stage"][rows] == want
        spans = data["language_persistent"][rows][0]
        assert [r["content"] for r in spans] == ["first_insertion", "finish"]
    # imported again, the labels come back under the stages they were exported in, not the shipped spec's three
    again = tmp_path / "again"
    assert msbot(["import", "lerobot", out, again]) == 0
    with Dataset(again) as ds:
        rev = ds.catalog.newest("peg-1", "human")
        assert ds.stage_names(rev) == ("first_insertion", "finish") and rev.labels == current(HUMAN)
        assert ds.catalog.labels_in(rev) == current(HUMAN)


def test_mcap_export_copies_carry_the_current_stages(msbot, merged_ds, tmp_path):
    out = tmp_path / "mcap"
    assert msbot(["export", "mcap", merged_ds, out, "--labels", "human,truth"]) == 0
    with Dataset(out) as ds:
        assert ds.stage_vocabulary("peg_insertion").stages == ("first_insertion", "finish")
        rev = ds.catalog.newest("peg-1", "human")
        assert ds.stage_names(rev) == ("first_insertion", "finish") and rev.labels == current(HUMAN)
        physics, exported = ds.catalog.revisions("peg-0", "truth")   # the copy's own truth is of the spec's stages
        assert physics.vocabulary == 0 and ds.catalog.labels_in(physics) == current(TRUTH)
        assert exported.vocabulary == 2 and exported.labels == current(TRUTH)
        from collector import Episode
        with Episode(ds.path_of(ds.catalog.episode("peg-1"))) as ep:
            assert [m.message["name"] for m in ep.read("stage")][-1] == "finish"
    # the copies alone (no journal): registering them finds the stages their labels carry
    for name in ("catalog.sqlite", "journal.jsonl"):
        (out / name).unlink()
    with Dataset(out, open_catalog=False) as ds:
        ds.rebuild()
        rev = ds.catalog.newest("peg-1", "human")
        assert ds.stage_names(rev) == ("first_insertion", "finish") and ds.catalog.labels_in(rev) == current(HUMAN)


def test_training_set_uses_the_current_stages(merged_ds, tmp_path):
    from trainer.trainset import BuildOptions, TrainSet, build
    build(merged_ds, tmp_path / "ts", BuildOptions(labels=("human", "truth")))
    ts = TrainSet(tmp_path / "ts")
    assert ts.spec.stages == ("first_insertion", "finish") and ts.info.num_stages == 2
    assert not ts.spec.rules   # merged: the spec's rules no longer fit
    stage, episode = np.asarray(ts.a["stage"]), np.asarray(ts.a["episode"])
    by_id = {e["id"]: k for k, e in enumerate(ts.manifest["episodes"])}
    assert stage[episode == by_id["peg-1"]].tolist() == current(HUMAN)
    assert stage[episode == by_id["peg-0"]].tolist() == current(TRUTH)


def test_a_rename_keeps_the_rules_renamed(tmp_path):
    spec = load_task("peg_insertion")
    with Dataset(tmp_path / "ds", create=True) as ds:
        make_episode(ds, spec, [0] * N, episode_id="peg-0", size=(32, 24))
        ds.rename_stage("peg_insertion", "rotating", "turning", "ana")
        now = ds.current_spec(spec)
    assert now.stages == ("first_insertion", "turning", "second_insertion")
    assert [b.enters for b in now.rule_set().boundaries] == ["turning", "second_insertion"]
    assert [b.actions for b in now.rule_set().boundaries] == [b.actions for b in spec.rule_set().boundaries]
