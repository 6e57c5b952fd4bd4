"""`msbot label ...` end to end through the real command, plus the change-point labeler."""
import json

import numpy as np
import pytest
from labeler_testkit import ids, seq

from collector import Dataset, load_task
from collector.cli import main
from collector.record.synthetic import make_episode


def run(capsys, *argv):
    code = main(["label", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_rules_then_eval_json(dataset, capsys):
    code, out, _ = run(capsys, "rules", dataset.root, "--rules", "code")
    assert code == 0 and "3 new revisions" in out
    code, out, _ = run(capsys, "eval", dataset.root, "--source", "rule", "--against", "truth", "--json")
    r = json.loads(out)
    assert code == 0 and r["accuracy"] == 1.0 and len(r["rows"]) == 3
    assert {"episode", "accuracy", "mean_boundary_error", "worst_boundary_error"} <= r["rows"][0].keys()


def test_prompt_prints_the_exact_messages(dataset, capsys):
    run(capsys, "rules", dataset.root)
    code, out, _ = run(capsys, "prompt", dataset.root, "pour-1", "--json")
    doc = json.loads(out)
    user = doc["messages"][1]["content"]
    assert code == 0 and "[x-*4, phi-*3, hold*5, phi+*3]" in user
    assert "rotate the gripper by -0.2 deg" in user and "3. end_pouring" in user
    assert doc["schema"]["properties"]["boundaries"]["minItems"] == 3
    code, out, _ = run(capsys, "prompt", dataset.root / "episodes" / "pour-1.mcap", "--no-compress", "--numbered")
    assert code == 0 and "[0:x-, 1:x-, 2:x-, 3:x-, 4:phi-" in out and "### user" in out


@pytest.mark.parametrize("argv, needle", [
    (["rules", "{missing}"], "no such dataset"),
    (["rules", "{ds}", "--rules", "nope"], "no rule set 'nope'"),
    (["rules", "{ds}", "--episode", "ghost"], "no episode 'ghost'"),
    (["llm", "{ds}", "--backend", "openai"], "--model is required"),
    (["llm", "{ds}", "--backend", "openai", "--model", "gpt-4o"], "OPENAI_API_KEY"),
    (["llm", "{ds}", "--backend", "anthropic", "--model", "claude-3-5-sonnet"], "ANTHROPIC_API_KEY"),
    (["llm", "{ds}", "--jobs", "0"], "--jobs"),
    (["llm", "{ds}", "--backend", "local", "--model", "/nonexistent.gguf"], "no such model file"),
    (["llm", "{ds}", "--price", "cheap"], "--price"),
    (["prompt", "{ds}"], "give the episode id"),
    (["prompt", "{missing}"], "no such episode file"),
    (["eval", "{ds}", "--source", "llm", "--against", "truth"], "no episode has both"),
])
def test_error_paths_exit_2_with_one_line(dataset, capsys, monkeypatch, tmp_path, argv, needle):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.delenv("ANTHROPIC_API_KEY", raising=False)
    argv = [a.format(ds=dataset.root, missing=tmp_path / "nope") for a in argv]
    code, out, err = run(capsys, *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("msbot: error: ") and needle in lines[0], err


def test_llm_without_any_example_episode_says_what_to_do(tmp_path, capsys):
    spec = load_task("pouring")
    ds = Dataset(tmp_path / "one", create=True)
    make_episode(ds, spec, ids(spec, seq(("x+", 2), ("phi-", 2), ("hold", 2), ("phi+", 2))), size=(16, 12))
    ds.close()
    code, _, err = run(capsys, "llm", tmp_path / "one", "--backend", "openai", "--model", "m",
                       "--base-url", "http://127.0.0.1:9/v1")
    assert code == 2 and "--example" in err and len(err.strip().splitlines()) == 1


def test_changepoint_segments_in_order_and_stores(dataset, capsys):
    code, out, _ = run(capsys, "changepoint", dataset.root)
    assert code == 0 and "3 new revisions" in out
    rev = dataset.catalog.newest("pour-0", "changepoint")
    assert rev.author == "changepoint:dp-categorical" and len(rev.info["boundaries"]) == 3
    assert np.all(np.diff(rev.labels) >= 0) and rev.labels[-1] == 3
    code, out, _ = run(capsys, "changepoint", dataset.root, "--sensors")
    assert code == 0
    assert dataset.catalog.newest("pour-0", "changepoint").info["features"][0] == "actions"
    assert {"rgb_change", "audio_rms", "tactile_change"} <= set(dataset.catalog.newest("pour-0", "changepoint")
                                                                .info["features"])
    code, out, _ = run(capsys, "eval", dataset.root, "--source", "changepoint", "--against", "truth")
    assert code == 0 and "frame accuracy" in out

