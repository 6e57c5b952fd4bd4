"""The joint-space chain on an imported LeRobot dataset: import with no hand-written spec, take the printed starting
spec, append a `[rules.pick]` table over motion primitives, label by those rules and by change points, and score both
against the stages the dataset carries.

The SO-101 samples lerobot itself wrote (tests/data/lerobot-v*-lerobot-*-so101/) carry no stage truth and no subtask
annotation (tests/data/SOURCES.md), so nothing there can be scored. The scored chain runs on demonstrations whose
stages are known (collector.record.synthetic.pick_and_place, the SO-101's joints under lerobot's names) exported with
`msbot export lerobot --labels truth`: the import reads the truth back as the dataset's own stage annotation (a human
revision by `lerobot:so101_pick`) and its stage names from the subtask rows. The printed specs of the lerobot-written
samples name the same elements (with placeholder stages: a spec of four would need the import again with
`--task`)."""
import contextlib
import io
import json
from pathlib import Path

import pytest

from collector import Dataset, load_task, parse_task
from collector.cli import main
from collector.record.synthetic import make_episode, pick_and_place

DATA = Path(__file__).resolve().parents[1] / "data"
SO101 = DATA / "specs" / "so101_pick.toml"
LEROBOT_WRITTEN = [DATA / "lerobot-v30-lerobot-0.7.1-so101", DATA / "lerobot-v21-lerobot-0.3.3-so101"]
EPISODES = 3


def msbot(*argv) -> tuple[int, str]:
    """`msbot ARGV` in process: exit code and what it printed."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue()


def rules_table() -> str:
    """so101_pick's `[rules.pick]` table and its comment, as a user copies it into a starting spec."""
    text = SO101.read_text()
    return text[text.index("# Rules over the motion primitives"):]


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """Known-stage SO-101 demonstrations, exported to LeRobot as `so101_pick/` and imported back with no spec."""
    tmp = tmp_path_factory.mktemp("chain")
    spec = load_task(SO101)
    truth = {}
    with Dataset(tmp / "recorded", create=True) as ds:
        for seed in range(EPISODES):
            actions, states, stages = pick_and_place(seed, spec.control_hz)
            make_episode(ds, spec, actions, truth=stages, states=states, episode_id=f"pick-{seed}", seed=seed,
                         size=(16, 12), rates={"front": 1.0, "wrist": 1.0})
            truth[f"pick-{seed}"] = stages.tolist()
    exported, imported = tmp / "so101_pick", tmp / "imported"
    assert msbot("export", "lerobot", tmp / "recorded", exported, "--labels", "truth")[0] == 0
    rc, printed = msbot("import", "lerobot", exported, "--print-spec")
    assert rc == 0
    assert msbot("import", "lerobot", exported, imported)[0] == 0
    (tmp / "so101_pick_rules.toml").write_text(printed + "\n" + rules_table())
    return {"tmp": tmp, "exported": exported, "imported": imported, "printed": printed, "truth": truth,
            "rules_spec": tmp / "so101_pick_rules.toml"}


def test_the_printed_spec_names_the_elements_lerobot_writes(chain):
    imported = parse_task(chain["printed"], "<printed>")
    assert imported.stages == ("reach", "grasp", "transport", "release")   # from the subtask rows
    assert imported.action_vector.gripper == imported.state.gripper == "gripper.pos"
    for sample in LEROBOT_WRITTEN:
        rc, text = msbot("import", "lerobot", sample, "--print-spec")
        assert rc == 0
        theirs = parse_task(text, str(sample))
        assert theirs.action_vector.names == imported.action_vector.names == load_task(SO101).action_vector.names
        assert theirs.state.names == imported.state.names
        assert theirs.stages == ("stage_1", "stage_2", "stage_3")   # no annotations: placeholders to rename
    # the rules table appended to the printed spec is a valid spec over the imported elements
    spec = load_task(chain["rules_spec"])
    assert list(spec.rules) == ["pick"] and "gripper close" in spec.vocabulary.names


def test_the_imported_stages_are_the_truth_exported(chain):
    with Dataset(chain["imported"]) as ds:
        rows = ds.catalog.episodes()
        assert [r.id for r in rows] == [f"so101_pick-{k:06d}" for k in range(EPISODES)]
        carried = {}
        for r in rows:
            rev = ds.catalog.newest(r.id, "human")
            assert rev.author == "lerobot:so101_pick"
            carried[r.id] = rev.labels
    assert sorted(map(list, carried.values())) == sorted(chain["truth"].values())


def test_rules_from_the_printed_spec_and_change_points_score_against_the_carried_stages(chain):
    ds = chain["imported"]
    rc, out = msbot("label", "rules", ds)          # the starting spec has no rules: one line says what to add
    assert rc == 2
    rc, out = msbot("label", "rules", ds, "--task", chain["rules_spec"])
    assert rc == 0 and f"{EPISODES} episodes, {EPISODES} new revisions" in out and "no transition" not in out
    assert msbot("label", "changepoint", ds)[0] == 0
    scores = {}
    for source in ("rule", "changepoint"):
        rc, out = msbot("label", "eval", ds, "--source", source, "--against", "human", "--json")
        assert rc == 0
        scores[source] = json.loads(out)
    rule, cp = scores["rule"], scores["changepoint"]
    assert rule["episodes"] == cp["episodes"] == EPISODES
    assert rule["accuracy"] >= 0.9 and rule["f1"]["25"] == 100 and rule["edit"] == 100, rule
    assert cp["accuracy"] >= 0.85 and cp["f1"]["25"] >= 90, cp
    with Dataset(ds) as d:
        assert d.catalog.newest("so101_pick-000000", "rule").author == "rules:pick"


# The third labeller of the chain: the LLM reads the imported joint-space episodes as their motion primitives.
def test_the_llm_labels_the_imported_dataset_over_its_primitives(chain):
    pytest.importorskip("llama_cpp", reason="llama-cpp-python is not installed")
    # the documented path for a spec with rules: import with it, so the LLM's rule fallback has its rules
    ds = chain["tmp"] / "imported_with_rules"
    assert msbot("import", "lerobot", chain["exported"], ds, "--task", chain["rules_spec"])[0] == 0
    one = "so101_pick-000001"
    rc, out = msbot("label", "llm", ds, "--backend", "local", "--episode", one, "--jobs", "1", "--retries", "1")
    assert rc == 0, out
    rc, out = msbot("label", "eval", ds, "--source", "llm", "--against", "human", "--json")
    assert rc == 0
    r = json.loads(out)
    assert r["episodes"] == 1 and 0 <= r["accuracy"] <= 1   # a 135M model says nothing about accuracy
    # the prompt shows the primitives, not joint values, and the stored revision says how it came about
    rc, out = msbot("label", "prompt", ds, one)
    assert rc == 0 and "gripper close" in out and "shoulder" in out, out[-500:]
    with Dataset(ds) as d:
        rev = d.catalog.newest(one, "llm")
    assert rev.info["backend"].startswith("local:") and rev.info["items"] > 3
    assert rev.info["fallback"] or len(rev.info["boundaries"]) == 3
