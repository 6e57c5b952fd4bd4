"""Labelling reads each episode's steps file (collector.format.steps), never its media: the same views the episode
file gives, the same labels, and a steps file that is missing, stale, torn or killed mid-write is made again from
the episode file, which nothing touches."""
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from labeler_testkit import record_sim_takes

from collector import Dataset, Episode, EpisodeError, load_task
from collector.format import episode as episode_format
from collector.format.dataset import checksum
from collector.format.primitives import vector_primitives
from collector.format.stages import labels_from_boundaries
from collector.format.steps import STEPS_DIR, read_file, steps_file
from collector.record.synthetic import make_episode, pick_and_place
from labeler import changepoint, rules
from labeler.changepoint import ChangepointConfig, segment

pytest.importorskip("sim", reason="the simulator package is not importable")

SO101 = "tests/data/specs/so101_pick.toml"
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def sim_ds(tmp_path_factory):
    """A simulated pouring take and a peg insertion, and a continuous-vector pick-and-place with a state."""
    ds = Dataset(tmp_path_factory.mktemp("steps") / "ds", create=True)
    record_sim_takes(ds)
    arm = load_task(SO101)
    actions, states, truth = pick_and_place(0, arm.control_hz)
    make_episode(ds, arm, actions, truth=truth, states=states, episode_id="pick-0", size=(16, 12),
                 rates={"front": 1.0, "wrist": 1.0})
    yield ds
    ds.close()


def no_media(monkeypatch):
    """Any read of an episode's chunks fails from here on."""
    def refuse(self, ci):
        raise AssertionError(f"{self.path}: a chunk was decompressed")
    monkeypatch.setattr(episode_format.Episode, "_chunk_records", refuse)


def labels_of(ds, source):
    return {r.episode_id: r.labels for r in ds.catalog.revisions(source=source)}


def test_steps_file_holds_what_the_episode_file_gives(sim_ds):
    for row in sim_ds.catalog.episodes():
        assert steps_file(sim_ds.root, row.path).is_file()   # written at registration
        steps = sim_ds.control_steps(row)
        with Episode(sim_ds.path_of(row)) as ep:
            assert steps.spec_text == ep.meta["spec"] and steps.spec.path == ep.spec.path
            assert np.array_equal(steps.times(), ep.times("action").astype(np.int64)) and len(steps) == row.n_steps
            assert np.array_equal(steps.action_values(), ep.action_values())
            if ep.spec.discrete:
                assert np.array_equal(steps.actions(), ep.actions())
                moves = np.array([s.message["move"] for s in ep.read("action")])
                assert np.array_equal(steps.moves(), moves) and steps.state() is None
            else:   # no ids: the Episode's own error, naming the file
                with pytest.raises(EpisodeError, match="continuous vectors") as got:
                    steps.actions()
                with pytest.raises(EpisodeError) as want:
                    ep.actions()
                assert str(got.value) == str(want.value)
                assert np.array_equal(steps.state(), state_at_steps(ep))


def state_at_steps(ep):
    """The /state vector in force at each control step, read from the episode file as the labellers did."""
    t_state, states = ep.vectors("state")
    return states[np.maximum(np.searchsorted(t_state, ep.times("action").astype(np.int64), side="right") - 1, 0)]


def test_labellers_read_no_media_and_store_the_labels_of_the_episode_files(sim_ds, monkeypatch):
    # the labels of what the labellers read before the steps files: the episode file's actions, vectors and state
    expected_rules, expected_cuts = {}, {}
    for row in sim_ds.catalog.episodes():
        with Episode(sim_ds.path_of(row)) as ep:
            spec = ep.spec
            if spec.discrete:
                prims = ep.actions()
                cuts = segment(ep.actions(), spec)
            else:
                values, states = ep.action_values(), state_at_steps(ep)
                prims = vector_primitives(spec, values, states)
                feats, moving, _, speed = changepoint.features_of_vectors(spec, values, states)
                cuts = changepoint.segment_vectors(feats, moving, spec.num_stages, ChangepointConfig(), speed)
            expected_rules[row.id] = rules.rule_labels(spec, prims).labels.tolist()
            expected_cuts[row.id] = labels_from_boundaries(cuts, row.n_steps).tolist()
    no_media(monkeypatch)
    discrete = [r.id for r in sim_ds.catalog.episodes() if r.id != "pick-0"]
    assert rules.label_dataset(sim_ds)["stored"] == 3   # the arm's by rules over its primitives
    assert labels_of(sim_ds, "rule") == expected_rules
    s = changepoint.label_dataset(sim_ds)
    assert s["stored"] == 3 and not s["unreadable"]
    assert labels_of(sim_ds, "changepoint") == expected_cuts
    assert "state direction" in sim_ds.catalog.newest("pick-0", "changepoint").info["features"]   # the state read
    assert changepoint.label_dataset(sim_ds, ChangepointConfig(moves=True))["stored"] == 2   # the moves too
    # the sensor features are the one path that reads media
    with pytest.raises(AssertionError, match="a chunk was decompressed"):
        changepoint.label_dataset(sim_ds, ChangepointConfig(sensors=True), episodes=discrete[:1])


def test_missing_stale_and_torn_steps_files_are_made_again(sim_ds):
    a, b = (next(r for r in sim_ds.catalog.episodes() if r.task == task) for task in ("pouring", "peg_insertion"))
    side = steps_file(sim_ds.root, a.path)
    want = sim_ds.control_steps(a).actions()
    for damage in (lambda: side.unlink(),                                     # missing
                   lambda: side.write_bytes(side.read_bytes()[:len(side.read_bytes()) // 2]),   # torn
                   lambda: side.write_bytes(b"\0" * 64),                      # garbage
                   lambda: flip_a_byte(side)):                                # damaged inside
        damage()
        assert np.array_equal(sim_ds.control_steps(a).actions(), want)
        assert read_file(side, sim_ds.path_of(a), stamp(sim_ds.path_of(a))) is not None   # made again
    # the episode file replaced by another one: its size and mtime change, so its steps are read again
    path = sim_ds.path_of(a)
    saved = path.read_bytes()
    try:
        path.write_bytes(sim_ds.path_of(b).read_bytes())
        assert np.array_equal(sim_ds.control_steps(a).actions(), sim_ds.control_steps(b).actions())
        os.utime(path, ns=(1, 1))   # same size, other mtime: stale as well
        assert read_file(side, path, stamp(path)) is None
    finally:
        path.write_bytes(saved)
    assert np.array_equal(sim_ds.control_steps(a).actions(), want)


def flip_a_byte(path: Path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def stamp(path: Path):
    st = path.stat()
    return st.st_size, st.st_mtime_ns


KILL_WRITER = textwrap.dedent("""
    import os, signal, sys
    import collector.format.steps as steps
    class Torn:   # writes half of the steps file, then the process is killed
        def __init__(self, path, mode): self.f = open(path, mode)
        def __enter__(self): return self
        def __exit__(self, *exc): self.f.close()
        def write(self, data):
            self.f.write(bytes(data)[:len(data) // 2]); self.f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
    steps.open = Torn
    from collector import Dataset
    ds = Dataset(sys.argv[1])
    if sys.argv[2] == "label":
        from labeler.rules import label_dataset
        label_dataset(ds)
    else:
        ds.register(sys.argv[2])
""")


def kill_mid_write(ds_root: Path, what: str):
    r = subprocess.run([sys.executable, "-c", KILL_WRITER, str(ds_root), what], cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True)
    assert r.returncode == -9, r.stderr


def test_killed_mid_write_loses_nothing(tmp_path):
    spec = load_task("pouring")
    ds = Dataset(tmp_path / "ds", create=True)
    names = [spec.action(n).id for n in ("hold", "x+", "x+", "phi-", "phi-", "hold", "hold", "phi+", "hold")]
    row = make_episode(ds, spec, names * 3, episode_id="pour-0", size=(16, 12))
    with Dataset(tmp_path / "elsewhere", create=True) as elsewhere:
        other = make_episode(elsewhere, spec, names * 2, episode_id="pour-1", size=(16, 12))
    rules.label_dataset(ds)
    before = labels_of(ds, "rule")
    sums = {row.id: checksum(ds.path_of(row))}
    # a labeller killed while it writes a missing steps file
    steps_file(ds.root, row.path).unlink()
    kill_mid_write(ds.root, "label")
    assert not steps_file(ds.root, row.path).exists() and list((ds.root / STEPS_DIR).glob(".*.tmp"))
    # registration killed while it writes the steps file of a new episode (before its catalog write)
    new = ds.episodes_dir / "pour-1.mcap"
    new.write_bytes((tmp_path / "elsewhere" / other.path).read_bytes())
    kill_mid_write(ds.root, str(new))
    ds.close()
    ds = Dataset(tmp_path / "ds")
    assert checksum(ds.path_of(row)) == sums[row.id] and [r.id for r in ds.catalog.episodes()] == ["pour-0"]
    assert labels_of(ds, "rule") == before
    report = ds.rebuild()   # registers the new file, makes every missing steps file, sweeps the torn ones
    assert [r.id for r in ds.catalog.episodes()] == ["pour-0", "pour-1"] and report["steps_made"] == 1
    assert not list((ds.root / STEPS_DIR).glob(".*.tmp"))
    for r in ds.catalog.episodes():
        assert read_file(steps_file(ds.root, r.path), ds.path_of(r), stamp(ds.path_of(r))) is not None
    rules.label_dataset(ds)
    assert labels_of(ds, "rule")["pour-0"] == before["pour-0"]
    ds.close()


def test_catalog_rebuild_makes_the_steps_files_again(tmp_path, capsys):
    from collector.cli.app import main
    spec = load_task("pouring")
    ds = Dataset(tmp_path / "ds", create=True)
    for k in range(2):
        make_episode(ds, spec, [spec.action("x+").id] * (5 + k), episode_id=f"pour-{k}", size=(16, 12))
    ds.close()
    for f in (tmp_path / "ds" / STEPS_DIR).iterdir():
        f.unlink()
    assert main(["catalog", "rebuild", str(tmp_path / "ds")]) == 0
    assert "steps files made again: 2" in capsys.readouterr().out
    assert len(list((tmp_path / "ds" / STEPS_DIR).glob("*.steps"))) == 2


def test_the_categorical_cost_is_its_definition_to_the_bit():
    """segment_costs looks its summands up in a table and computes only the segments that can be stages: the same
    bits as the cost by its definition over the whole matrix (so the same cuts, ties included)."""
    rng = np.random.default_rng(0)
    for task, n, cfg in (("pouring", 151, ChangepointConfig()), ("peg_insertion", 90, ChangepointConfig(prior=0.1)),
                         ("pouring", 1600, ChangepointConfig(within_weight=1.0))):   # past the table: computed
        spec = load_task(task)
        a = np.repeat(rng.integers(0, spec.num_actions, n), rng.integers(1, 9, n))[:n]
        grid = np.unique(np.r_[np.arange(0, n, max(1, -(-n // cfg.max_points))), n])
        prefix = np.vstack([np.zeros((1, spec.num_actions)), np.cumsum(np.eye(spec.num_actions)[a], 0)])[grid]
        counts = np.maximum(prefix[None, :, :] - prefix[:, None, :], 0)
        kind = changepoint.motion_kinds(spec)
        want = changepoint._nll(counts @ np.eye(4)[kind], cfg.prior)
        for g in np.unique(kind):
            want = want + cfg.within_weight * changepoint._nll(counts[..., kind == g], cfg.prior)
        want = np.where(grid[None, :] - grid[:, None] >= cfg.min_size, want, np.inf)
        assert np.array_equal(changepoint.segment_costs(a, spec, cfg, grid), want)
