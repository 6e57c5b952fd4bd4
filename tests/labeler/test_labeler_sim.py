"""Rule labels of simulated demonstrations scored against the simulator's physics truth."""
import pytest

from collector import Dataset
from collector.format.stages import boundaries_from_labels
from labeler.evaluate import evaluate
from labeler.rules import label_dataset
from labeler_testkit import record_sim_takes

pytest.importorskip("sim", reason="the simulator package is not importable")


@pytest.fixture(scope="module")
def sim_ds(tmp_path_factory):
    ds = Dataset(tmp_path_factory.mktemp("sim") / "ds", create=True)
    record_sim_takes(ds)
    yield ds
    ds.close()


def test_peg_rules_agree_with_physics_truth(sim_ds):
    label_dataset(sim_ds)
    peg = [r for r in sim_ds.catalog.episodes(task="peg_insertion")]
    r = evaluate(sim_ds, "rule", "truth", [e.id for e in peg])
    assert r["episodes"] == 1 and r["accuracy"] >= 0.9 and r["worst_boundary_error"] <= 5


def test_pouring_rules_find_the_rotations_of_the_physics_truth(sim_ds):
    label_dataset(sim_ds)
    (row,) = sim_ds.catalog.episodes(task="pouring")
    rule = boundaries_from_labels(sim_ds.catalog.newest(row.id, "rule").labels, 4)
    truth = boundaries_from_labels(sim_ds.catalog.newest(row.id, "truth").labels, 4)
    # first -phi: tilting starts; first hold after it: the operator sees beads flow and stops tilting; first +phi:
    # the return. Each is within a few steps (the operator's reaction time) of the physics event.
    assert all(abs(r - t) <= 4 for r, t in zip(rule, truth)), (rule, truth)
    r = evaluate(sim_ds, "rule", "truth", [row.id])
    assert r["accuracy"] >= 0.9
