"""The change-point labeler: the exact partition search, the cost on hand-built action regimes, and accuracy
against the simulator's physics truth on both tasks; continuous action vectors against a scripted arm's truth."""
import itertools
from dataclasses import replace

import numpy as np
import pytest
from labeler_testkit import SIM_SMALL, ids, seq

from collector import Dataset, Episode, load_task
from collector.format.steps import control_steps
from collector.record.synthetic import make_episode, pick_and_place
from labeler.changepoint import (ChangepointConfig, changepoint_labels, direction, label_dataset, optimal_partition,
                                 segment, segment_vectors, velocity)
from labeler.evaluate import evaluate


def test_optimal_partition_is_the_exhaustive_optimum():
    rng = np.random.default_rng(0)
    for m, s in [(6, 2), (7, 3), (8, 4)]:
        cost = rng.random((m + 1, m + 1)) * 10
        cost[np.tril_indices(m + 1)] = np.inf          # a segment must be non-empty
        best = min(itertools.combinations(range(1, m), s - 1),
                   key=lambda c: sum(cost[a, b] for a, b in zip((0, *c), (*c, m))))
        assert optimal_partition(cost, s) == list(best)


def test_peg_cuts_where_the_kind_of_motion_changes_not_the_direction():
    spec = load_task("peg_insertion")
    # alignment mixes x, y and the descent in -z; three stages over four action regimes
    actions = ids(spec, seq(("x+", 12), ("y-", 8), ("z-", 15), ("phi+", 25), ("hold", 1), ("phi+", 4), ("z-", 6)))
    assert segment(actions, spec) == [35, 65]
    # the plain categorical cost (every action its own kind) cuts at the wrong change
    assert segment(actions, spec, ChangepointConfig(within_weight=1.0)) != [35, 65]


def test_direction_breaks_ties_and_idle_ends_join_the_first_and_last_stage():
    spec = load_task("pouring")
    actions = ids(spec, seq(("hold", 9), ("x-", 10), ("x+", 10), ("phi-", 10), ("phi+", 3), ("hold", 12)))
    # translate, translate, rotate-, rotate+: the x-/x+ change only shows in the within-kind term
    assert segment(actions, spec) == [19, 29, 39]


def test_fewer_steps_than_stages():
    spec = load_task("peg_insertion")
    assert segment(ids(spec, ["x+", "z-"]), spec) == [1, 2]
    assert segment(ids(spec, ["hold"] * 5), spec) == [1, 2]


# ---------------------------------------------------------------- continuous action vectors (any robot)

SO101 = "tests/data/specs/so101_pick.toml"


def test_one_move_is_one_segment_however_its_speed_rises_and_falls():
    """Two minimum-jerk moves in different joint directions, still before and after: the cut falls where the
    direction changes, not at either move's peak speed."""
    rng = np.random.default_rng(0)
    s = np.linspace(0, 1, 60)
    jerk = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    a, b = np.array([30.0, -20, 10, 0, 0]), np.array([-10.0, 0, 25, 15, 0])
    path = np.vstack([np.zeros((20, 5)), jerk[:, None] * a, a + jerk[:, None] * b, np.tile(a + b, (20, 1))])
    values = path + rng.normal(0, 0.2, path.shape)
    u, moving = direction(velocity(values, "position", 15), 4.0)
    cut = segment_vectors(u, moving, 2)
    assert abs(cut[0] - 80) <= 4, cut
    assert not moving[:10].any() and not moving[-8:].any()      # the still ends are not cut


def test_changepoint_is_the_default_for_continuous_actions(tmp_path):
    spec = load_task(SO101)
    ds = Dataset(tmp_path / "ds", create=True)
    for seed in range(4):
        actions, states, truth = pick_and_place(seed, spec.control_hz)
        make_episode(ds, spec, actions, truth=truth, states=states, episode_id=f"pick-{seed}", size=(16, 12),
                     rates={"front": 1.0, "wrist": 1.0})
    from collector.cli.app import main
    assert main(["label", "changepoint", str(ds.root)]) == 0           # no flag needed
    r = evaluate(ds, "changepoint", "truth")
    assert r["episodes"] == 4 and r["accuracy"] >= 0.88 and r["worst_boundary_error"] <= 30, r
    rev = ds.catalog.newest("pick-0", "changepoint")
    assert rev.author == "changepoint:dp-vectors"
    assert rev.info["features"] == ["direction", "gripper close", "gripper open", "state direction"]
    assert len(rev.info["boundaries"]) == 3
    # without a state, and without a named gripper, it still cuts (the joints' direction alone)
    plain = replace(spec, state=None, action_vector=replace(spec.action_vector, gripper=None))
    with Episode(ds.path_of(ds.catalog.episode("pick-1"))) as ep:
        labels, info = changepoint_labels(control_steps(ep), plain, None)
    assert info["features"] == ["direction"] and sorted(set(labels.tolist())) == [0, 1, 2, 3]
    ds.close()


pytest.importorskip("sim", reason="the simulator package is not importable")
from collector.record.scripted import record_scripted  # noqa: E402


@pytest.mark.parametrize("task", ["pouring", "peg_insertion"])
def test_changepoint_agrees_with_physics_truth(tmp_path, task):
    spec = load_task(task)
    ds = Dataset(tmp_path / "ds", create=True)
    for seed in (0, 3):
        record_scripted(ds, spec, spec.resolve_params({}), seed=seed, sim_params=SIM_SMALL)
    assert label_dataset(ds)["stored"] == 2
    r = evaluate(ds, "changepoint", "truth")
    assert r["episodes"] == 2 and r["accuracy"] >= 0.9 and r["worst_boundary_error"] <= 6, r
    # the measured moves alone (what an imported dataset's continuous actions give) cut as well
    assert label_dataset(ds, ChangepointConfig(moves=True))["stored"] == 2
    r = evaluate(ds, "changepoint", "truth")
    assert r["episodes"] == 2 and r["accuracy"] >= 0.9 and r["worst_boundary_error"] <= 6, r
    assert ds.catalog.newest(ds.catalog.episodes()[0].id, "changepoint").author == "changepoint:dp-moves"
    ds.close()

