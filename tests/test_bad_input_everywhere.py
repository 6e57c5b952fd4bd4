"""Every command answers bad input with one line naming the file and exit code 2, never a traceback."""
import subprocess
import sys

import pytest

MSBOT = [sys.executable, "-m", "collector.cli"]


def run(*args):
    return subprocess.run([*MSBOT, *map(str, args)], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def bad(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    (d / "empty.mcap").write_bytes(b"")
    (d / "text.mcap").write_text("this is not an episode\n")
    (d / "header-only.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(64))
    (d / "not-a-dataset").mkdir()
    (d / "not-a-dataset" / "readme.txt").write_text("hello")
    return d


EPISODE_COMMANDS = [
    ["info", "{f}"],
    ["recover", "{f}", "-o", "{d}/out.mcap"],
    ["label", "prompt", "{f}"],
    ["export", "rrd", "{f}", "{d}/out.rrd"],
]
DATASET_COMMANDS = [
    ["info", "{ds}"],
    ["catalog", "rebuild", "{ds}"],
    ["review", "{ds}", "ep", "accepted"],
    ["label", "rules", "{ds}"],
    ["label", "changepoint", "{ds}"],
    ["label", "eval", "{ds}", "--source", "rule", "--against", "truth"],
    ["label", "llm", "{ds}", "--backend", "openai", "--model", "m", "--base-url", "http://127.0.0.1:9/v1"],
    ["view", "{ds}", "--port", "0"],
    ["trainset", "build", "{ds}", "{d}/ts"],
    ["train", "{ds}", "{d}/run"],
    ["eval", "{ds}", "--episodes", "1"],
    ["export", "lerobot", "{ds}", "{d}/lerobot"],
    ["export", "mcap", "{ds}", "{d}/mcap"],
    ["stages", "show", "{ds}"],
    ["stages", "rename", "{ds}", "a", "b"],
    ["stages", "merge", "{ds}", "a", "b", "--into", "c"],
    ["stages", "propose", "{ds}", "--backend", "openai", "--model", "m", "--base-url", "http://127.0.0.1:9/v1"],
]


def check(r, name):
    assert r.returncode == 2, (r.args, r.stdout[-500:], r.stderr[-2000:])
    assert "Traceback" not in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert name in r.stderr, r.stderr


@pytest.mark.parametrize("cmd", EPISODE_COMMANDS, ids=lambda c: " ".join(c[:2]))
@pytest.mark.parametrize("name", ["empty.mcap", "text.mcap", "header-only.mcap"])
def test_bad_episode_files(bad, cmd, name):
    f = bad / name
    check(run(*[a.format(f=f, d=bad) for a in cmd]), name)


@pytest.mark.parametrize("cmd", DATASET_COMMANDS, ids=lambda c: " ".join(c[:2]))
def test_not_a_dataset(bad, cmd):
    ds = bad / "not-a-dataset"
    check(run(*[a.format(ds=ds, d=bad) for a in cmd]), "not-a-dataset")
    assert sorted(p.name for p in ds.iterdir()) == ["readme.txt"]   # nothing was created in it


@pytest.mark.parametrize("enc, needle", [
    ("rgb=h266", "--encode rgb: unknown encoding 'h266'"),
    ("rgb=h264:crf=80", "--encode rgb: crf=80 is outside 0..51"),
    ("rgb=raw", "--encode rgb: raw encodes depth streams, not image"),
    ("depth=jpeg", "--encode depth=...: no such stream here"),        # pouring records no depth
    ("rgb", "--encode 'rgb': expected KEY=VALUE"),
])
def test_bad_encoding_is_one_line_before_anything_is_recorded(tmp_path, enc, needle):
    r = run("collect", tmp_path / "ds", "--encode", enc, "--max-seconds", "2")
    check(r, needle)
    assert not list((tmp_path / "ds").glob("episodes/*.mcap*"))


# ---------------------------------------------------------------- a robot without named actions

@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    """A dataset of a joint-space arm (continuous action and state vectors), with truth labels."""
    import numpy as np

    from collector import Dataset, load_task
    from collector.record.synthetic import make_episode
    spec = load_task("tests/data/specs/so101_pick.toml")
    root = tmp_path_factory.mktemp("arm") / "ds"
    with Dataset(root, create=True) as ds:
        for j in range(2):
            make_episode(ds, spec, np.cumsum(np.ones((40, 6)), axis=0), truth=[k // 10 for k in range(40)],
                         episode_id=f"arm-{j}", size=(16, 12), rates={"front": 5.0, "wrist": 5.0})
    return root


ARM_REFUSALS = [
    (["label", "llm", "{ds}", "--mode", "candidates", "--backend", "openai", "--model", "m", "--base-url",
      "http://127.0.0.1:9/v1"], "candidates mode needs named actions for now"),
    (["label", "prompt", "{ds}", "arm-0", "--mode", "candidates"], "candidates mode needs named actions for now"),
    (["trainset", "build", "{ds}", "{ds}-ts"], "msbot train needs named discrete actions: task so101_pick's "
                                               "actions are continuous vectors (shoulder_pan.pos"),
    (["train", "{ds}", "{ds}-run"], "msbot train needs named discrete actions"),
]


@pytest.mark.parametrize("cmd, needle", ARM_REFUSALS, ids=["llm-candidates", "prompt-candidates", "trainset", "train"])
def test_what_needs_named_actions_refuses_a_continuous_task(arm, cmd, needle):
    from collector import Dataset
    with Dataset(arm) as ds:
        before = [(r.id, len(ds.catalog.revisions(r.id))) for r in ds.catalog.episodes()]
    r = run(*[a.format(ds=arm) for a in cmd])
    check(r, needle)
    with Dataset(arm) as ds:                                  # nothing written
        assert [(r.id, len(ds.catalog.revisions(r.id))) for r in ds.catalog.episodes()] == before
    assert not any(p.name.startswith(("ds-", "ds.")) for p in arm.parent.iterdir())
    assert not (arm / "labels" / "llm-cache").exists()
