"""Motion primitives (collector.format.primitives) and rules written over them, on real episode files: the runs of
a known joint-space trajectory, the spec's vocabulary (groups, end effector, two grippers, patterns), rules labelling
a continuous dataset through `msbot label rules`, bad patterns refused in one line, named actions unchanged."""
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from labeler_testkit import POURING, ids

from collector import Dataset, Episode, SpecError, load_task, parse_task
from collector.cli import main
from collector.format.primitives import PrimitiveConfig, episode_primitives, vector_primitives
from collector.format.steps import control_steps
from collector.format.spec import spec_text
from collector.format.stages import rule_boundaries
from collector.record.synthetic import make_episode, pick_and_place, pick_and_place_spec
from labeler.evaluate import evaluate
from labeler.rules import rule_labels
from labeler.store import load_target

SO101 = Path(__file__).resolve().parents[1] / "data" / "specs" / "so101_pick.toml"
JERK = lambda s: 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5   # noqa: E731


def known_trajectory(seed=0):
    """still 20, shoulder_lift +30 deg over 40, still 15, gripper 80 -> 10 % over 20, still 15, elbow_flex -25 deg
    over 40, still 15, gripper open over 20, still 20 (30 Hz), with sensor noise: (values, expected runs)."""
    rng = np.random.default_rng(seed)
    q = np.array([0.0, -90, 90, 60, 0, 80])
    path, runs = [], []

    def hold(k):
        path.extend([path[-1] if path else q.copy()] * k)
        runs.append(("still", k))

    def move(k, j, by, name):
        start = path[-1].copy()
        for s in np.arange(1, k + 1) / k:
            p = start.copy()
            p[j] += JERK(s) * by
            path.append(p)
        runs.append((name, k))
    hold(20)
    move(40, 1, 30.0, "arm shoulder_lift+")
    hold(15)
    move(20, 5, -70.0, "gripper close")
    hold(15)
    move(40, 2, -25.0, "arm elbow_flex-")
    hold(15)
    move(20, 5, 70.0, "gripper open")
    hold(20)
    return np.array(path) + rng.normal(0, 0.2, (len(path), 6)), runs


def starts(runs):
    return np.cumsum([0] + [k for _, k in runs[:-1]])


@pytest.fixture
def arm_ds(tmp_path):
    spec = load_task(SO101)
    ds = Dataset(tmp_path / "arm", create=True)
    values, _ = known_trajectory()
    make_episode(ds, spec, values, episode_id="known", size=(16, 12), rates={"front": 1.0, "wrist": 1.0})
    for seed in range(3):
        actions, states, truth = pick_and_place(seed, spec.control_hz)
        make_episode(ds, spec, actions, truth=truth, states=states, episode_id=f"pick-{seed}", size=(16, 12),
                     rates={"front": 1.0, "wrist": 1.0})
    yield ds
    ds.close()


def test_a_known_trajectory_gives_its_moves_as_runs(arm_ds, capsys):
    _, expected = known_trajectory()
    spec = load_task(SO101)
    with Episode(arm_ds.path_of(arm_ds.catalog.episode("known"))) as ep:
        prims = episode_primitives(spec, control_steps(ep))
    got = prims.runs()
    assert [name for name, _, _ in got] == [name for name, _ in expected], prims.text()
    # each run starts within a few steps of the truth: the slow start of a minimum-jerk move reads as still
    assert np.abs(np.array([s for _, s, _ in got]) - starts(expected)).max() <= 8, prims.text()
    assert prims.names == spec.vocabulary.names and len(prims.descriptions) == len(prims.names)
    assert prims.text().startswith("[still*") and "gripper close*" in prims.text()
    # the command prints the same runs, with times, and the vocabulary as JSON
    assert main(["label", "primitives", str(arm_ds.root), "known", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["primitive"] for r in out["runs"]] == [name for name, _ in expected]
    assert out["names"] == list(prims.names) and out["ids"] == prims.ids.tolist()
    assert out["runs"][1]["t_s"] == pytest.approx(out["runs"][1]["start"] / 30.0, abs=1e-3)
    assert main(["label", "primitives", str(arm_ds.path_of(arm_ds.catalog.episode("known")))]) == 0
    text = capsys.readouterr().out
    assert "9 runs" in text and prims.text() in text


def test_noise_and_a_move_without_a_stop_between(tmp_path):
    spec = load_task(SO101)
    rng = np.random.default_rng(1)
    # noise alone is still, however long
    assert vector_primitives(spec, rng.normal(0, 0.3, (300, 6))).runs() == [("still", 0, 300)]
    # two quick moves of one joint, the second right after the first (each from rest to rest, half a second): the
    # smoothed speed only dips between them, to a valley, and that is a stop between two runs
    s = JERK(np.arange(1, 16) / 15)
    lift = np.r_[np.zeros(20), 20 * s, 20 + 20 * s, np.full(20, 40.0)]
    values = np.zeros((len(lift), 6))
    values[:, 1] = lift
    values += rng.normal(0, 0.2, values.shape)
    names = [n for n, _, _ in vector_primitives(spec, values).runs()]
    assert names == ["still", "arm shoulder_lift+", "still", "arm shoulder_lift+", "still"]
    assert len(vector_primitives(spec, values, cfg=PrimitiveConfig(valley=0.0)).runs()) == 3   # one move without it


def test_vocabulary_groups_end_effector_grippers_and_patterns():
    spec = load_task(SO101)
    grouped = parse_task(SO101.read_text().replace(
        'mode = "position"\n', 'mode = "position"\ngroups = { arm = ["shoulder_pan", "shoulder_lift", '
        '"elbow_flex"], wrist = ["wrist_flex.pos", "wrist_roll"] }\n', 1), "grouped.toml")
    voc = grouped.vocabulary
    assert voc.names[:3] == ("still", "gripper close", "gripper open")
    # the group's own name leaves its elements' names: wrist_roll of group wrist is "wrist roll"
    assert "wrist roll-" in voc.names and "arm wrist_roll-" not in voc.names
    assert voc.match("wrist") == ("wrist flex+", "wrist flex-", "wrist roll+", "wrist roll-")
    assert voc.match("arm *") == tuple(n for n in voc.names if n.startswith("arm "))
    assert voc.match("* close") == ("gripper close",) and voc.match("gripper squeeze") == ()
    # a Cartesian action vector reports the end effector's direction
    cart = parse_task(spec_text("cart", 10, ["a", "b"], action=replace(
        spec.action_vector, names=("ee.x", "ee.y", "ee.z", "yaw", "grip"), units=("m",) * 4 + ("percent",),
        gripper="grip")), "cart.toml")
    assert cart.vocabulary.names[3:9] == ("ee x+", "ee x-", "ee y+", "ee y-", "ee z+", "ee z-")
    assert cart.vocabulary.descriptions[8] == "the end effector moves, mostly towards -z"
    path = np.random.default_rng(2).normal(0, 0.0005, (60, 5))
    path[20:40, 2] -= np.linspace(0, 0.1, 20)
    path[40:, 2] -= 0.1
    assert [n for n, _, _ in vector_primitives(cart, path).runs()] == ["still", "ee z-", "still"]
    # joints commanded, the pose measured: the state's x, y, z
    text = spec_text("mixed", 10, ["a", "b"], action=spec.action_vector,
                     state=replace(spec.state, names=("x", "y", "z", "gripper.pos"), units=("m",) * 3 + ("percent",)))
    assert parse_task(text, "mixed.toml").vocabulary.groups[0].source == "state"
    # two arms, two grippers, one group each
    dual = parse_task(pick_and_place_spec(6, 2), "dual.toml")
    assert dual.action_vector.grippers == ("left_gripper", "right_gripper")
    assert "right_gripper open" in dual.vocabulary.names and "left shoulder_pan+" in dual.vocabulary.names
    # the spec text round-trips what it declares
    again = parse_task(spec_text("again", 30, ["a", "b"], action=dual.action_vector, state=dual.state), "again.toml")
    assert again.action_vector == dual.action_vector and again.vocabulary.names == dual.vocabulary.names


def test_rules_over_primitives_label_a_continuous_dataset_through_the_cli(arm_ds, capsys):
    assert main(["label", "rules", str(arm_ds.root), "--episode", "pick-0", "--episode", "pick-1",
                 "--episode", "pick-2"]) == 0
    assert "3 episodes, 3 new revisions" in capsys.readouterr().out
    r = evaluate(arm_ds, "rule", "truth")
    assert r["episodes"] == 3 and r["accuracy"] >= 0.9 and r["worst_boundary_error"] <= 16, r
    rev = arm_ds.catalog.newest("pick-0", "rule")
    assert rev.author == "rules:pick" and len(rev.info["boundaries"]) == 3
    # the target the labellers share carries the primitives the rules read
    t = load_target(arm_ds, arm_ds.catalog.episode("pick-0"))
    assert t.actions is None and t.primitives.names == t.spec.vocabulary.names
    assert rule_labels(t.spec, t.primitives).boundaries == rev.info["boundaries"]
    # the known trajectory: the first stop after the lift (60), after the close (95), the gripper opening (165)
    assert main(["label", "rules", str(arm_ds.root), "--episode", "known"]) == 0
    assert "no transition found" not in capsys.readouterr().out
    got = arm_ds.catalog.newest("known", "rule").info["boundaries"]
    assert np.abs(np.array(got) - [60, 95, 165]).max() <= 8, got


@pytest.mark.parametrize("old, new, field, needle", [
    ('primitives = ["gripper open"]', 'primitives = ["gripper squeeze"]', "rules.pick.boundaries[2].primitives",
     "unknown primitive 'gripper squeeze' (known: still, gripper close, gripper open, arm shoulder_pan+"),
    ('after = ["arm"]', 'after = ["hand *"]', "rules.pick.boundaries[0].after", "unknown primitive 'hand *'"),
    ('primitives = ["gripper open"]', 'actions = ["gripper open"]', "rules.pick.boundaries[2].actions",
     "this task has no named actions"),
])
def test_a_bad_rule_pattern_is_one_line_naming_the_field(arm_ds, tmp_path, capsys, old, new, field, needle):
    (tmp_path / "bad.toml").write_text(SO101.read_text().replace(old, new))
    before = len(arm_ds.catalog.revisions("pick-0"))
    assert main(["label", "rules", str(arm_ds.root), "--task", str(tmp_path / "bad.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"bad.toml: field '{field}': {needle}" in err[0], err
    assert len(arm_ds.catalog.revisions("pick-0")) == before          # nothing labelled


def test_bad_groups_are_one_line():
    for groups, needle in [('{ arm = ["shoulder_pan"] }', "'shoulder_lift.pos' is in no group"),
                           ('{ arm = ["elbow"] }', "'elbow' is not one of the vector's names"),
                           ('{ arm = ["gripper.pos"] }', "'gripper.pos' is the gripper"),
                           ('{ still = ["shoulder_pan"] }', "'still' is not a group name")]:
        with pytest.raises(SpecError, match="field 'action.groups") as e:
            parse_task(SO101.read_text().replace('mode = "position"\n', f'mode = "position"\ngroups = {groups}\n', 1))
        assert needle in str(e.value), str(e.value)


def test_named_actions_are_their_own_primitives_and_rules_read_them_unchanged(dataset, pouring):
    t = load_target(dataset, dataset.catalog.episode("pour-0"))
    assert np.array_equal(t.primitives.ids, t.actions) and t.actions.tolist() == ids(pouring, POURING)
    assert t.primitives.names == tuple(a.name for a in pouring.actions)
    assert t.primitives.descriptions == tuple(a.description for a in pouring.actions)
    assert rule_boundaries(pouring, t.primitives, "paper") == rule_boundaries(pouring, t.actions, "paper") == \
        ([11, 17, 29], [], 0)
    # a discrete spec's rules may name its actions as primitives too, globs included
    spec = parse_task(pouring.source.replace('actions = ["phi-"] },\n  { enters = "holding_still"',
                                             'primitives = ["phi-*"] },\n  { enters = "holding_still"', 1))
    assert rule_boundaries(spec, t.actions, "paper") == ([11, 17, 29], [], 0)
