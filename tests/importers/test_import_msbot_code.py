"""`msbot import msbot-code`: the official MS-Bot code's own takes (tests/data/msbot-code, frame 0 of each stream
only, no audio.wav) and synthetic takes in the code's layout (every frame, audio) come in as episodes at the code's
times, resume after a kill, refuse bad input in one line, and go on through info, labels and the LeRobot export."""
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import wave
from pathlib import Path

import cv2
import numpy as np
import pytest

from collector import Dataset, load_task
from collector.cli import main
from collector.format.episode import Episode
from collector.format.stages import boundaries_from_labels
from collector.interchange.msbot_code import import_msbot_code

DATA = Path(__file__).resolve().parents[1] / "data" / "msbot-code" / "data"
POUR, PEG = DATA / "pour" / "120-40-1", DATA / "peg" / "1"
T0 = 1_700_000_000_123_456_700          # ns; the takes' times are written as decimal seconds


def msbot(*args) -> int:
    return main([str(a) for a in args])


def secs(ns: int) -> str:
    return f"{ns // 10**9}.{ns % 10**9:09d}"


def error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("msbot: error: ") and "Traceback" not in err, err
    return err


# ---------------------------------------------------------------- a synthetic pour take in the code's layout

STEP_IDS = [0, 0, 2, 2, 2, 4, 4, 4, 0, 5, 3, 3]      # hold, x-, phi- (pour), hold, an unexecuted z move, phi+


def write_take(folder: Path, ids=STEP_IDS, rgb=40, tactile=20, audio_s=1.5, span_s=1.5, missing=(3,), empty=(4,)):
    """A pouring take: 00record.txt with poses that follow the moves (pitch turns about base y here because roll and
    yaw are 0), 01img.txt and 02tactile.txt with a `start` line, PNG frames (tactile `missing` absent and `empty`
    zero bytes), 03audio.txt and audio_s of 44.1 kHz audio. Returns what was written, for the checks."""
    rng = np.random.default_rng(len(folder.name))
    for sub in ("rgb", "tactile"):
        (folder / sub).mkdir(parents=True)
    x, pitch, lines, step_ns = 130.0, 10.0, [], []
    for k, a in enumerate(ids):
        t = T0 + 1_500_000_000 + k * 200_000_000 + int(rng.integers(0, 3_000_000))
        step_ns.append(t)
        lines.append(f"{a},{secs(t)},[{x:.6f}, -518.407166, 418.59906, 0.0, {pitch:.6f}, 0.0]")
        x -= 0.75 * (a == 2)
        pitch += {4: -0.2, 3: 0.2}.get(a, 0.0)
    (folder / "00record.txt").write_text("\n".join(lines) + "\n")
    frames = {}
    for name, n, hz, index in (("rgb", rgb, 30, "01img.txt"), ("tactile", tactile, 15, "02tactile.txt")):
        times = [T0 + 300_000_000 + int(i * 1e9 / hz) + int(rng.integers(0, 5_000_000)) for i in range(n)]
        rows = [f"{i},{secs(t)}" for i, t in enumerate(times)]
        rows.insert(5, "start")
        (folder / index).write_text("\n".join(rows) + "\n")
        frames[name] = {}
        for i, t in enumerate(times):
            path = folder / name / f"{i}.png"
            if name == "tactile" and i in missing:
                continue
            if name == "tactile" and i in empty:
                path.write_bytes(b"")
                continue
            img = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
            cv2.imwrite(str(path), img)
            frames[name][t] = img[:, :, ::-1]           # as RGB: cv2 writes BGR
    start = T0
    (folder / "03audio.txt").write_text(f"{secs(start)}\n{secs(start + int(span_s * 1e9))}\n")
    pcm = rng.integers(-3000, 3000, int(audio_s * 44100)).astype("<i2")
    with wave.open(str(folder / "audio.wav"), "wb") as w:
        w.setnchannels(1), w.setsampwidth(2), w.setframerate(44100)
        w.writeframes(pcm.tobytes())
    return {"steps": step_ns, "frames": frames, "audio_start": start, "pcm": pcm}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("code") / "data" / "pour"
    written = {name: write_take(root / name, span_s=span) for name, span in (("90-60-2", 1.5), ("120-40-3", 2.0))}
    ds = tmp_path_factory.mktemp("synth") / "ds"
    report = import_msbot_code(root, ds)
    return root, ds, written, report


def test_synthetic_takes_frames_audio_and_steps_where_the_code_logged_them(synthetic):
    root, ds, written, report = synthetic
    assert report.episodes == 2
    w = written["90-60-2"]
    with Episode(Path(ds) / "episodes" / "msbot-pour-90-60-2.mcap") as ep:
        assert ep.meta["parameters"] == {"initial_mass_g": 90, "target_mass_g": 60} and ep.meta["take"] == 2
        for name in ("rgb", "tactile"):
            got = ep.read(name)
            assert [s.t_ns for s in got] == sorted(w["frames"][name])          # each frame at its listed time
            for s in got:
                assert np.array_equal(s.value, w["frames"][name][s.t_ns])      # the PNG, lossless, RGB
            assert ep.encoding(name) == "png"
        chunks = ep.read("audio")
        assert chunks[0].t_ns == w["audio_start"]                              # the wav's first sample: the start
        assert [c.t_ns - w["audio_start"] for c in chunks] == [k * 50_000_000 for k in range(len(chunks))]
        assert np.array_equal(np.concatenate([c.value for c in chunks]), w["pcm"])
        assert {c.message.sample_rate for c in chunks} == {44100}
        actions = [s.message for s in ep.read("action")]
        assert [a["source_action"] for a in actions] == STEP_IDS
        assert [a["name"] for a in actions] == ["hold", "hold", "x-", "x-", "x-", "phi-", "phi-", "phi-", "hold",
                                                "hold", "phi+", "phi+"]
        assert list(ep.times("action")) == w["steps"] == list(ep.times("pose"))
        phi = np.degrees([s.value[3] for s in ep.read("pose")])
        assert np.allclose(phi, np.concatenate([[0], np.cumsum([{4: -0.2, 3: 0.2}.get(a, 0) for a in STEP_IDS])])[:-1],
                           atol=1e-6)
        t, arm = ep.vectors("arm_pose")
        assert ep.names("arm_pose")[:3] == ["x_mm", "y_mm", "z_mm"] and arm[3, 0] == 129.25 and arm[0, 4] == 10.0
        assert ep.meta["missing"] == {"tactile": {"listed": 20, "found": 18, "missing": 1, "unreadable": 1}}
        assert ep.meta["move_check"]["disagree"] == 0 and ep.meta["not_executed_steps"] == 1
    assert report.notes == [
        "pour/90-60-2: tactile 18 of 20 frames (1 missing, 1 unreadable), 1 steps of action id 5 (not executed by "
        "the code) kept as hold",
        "pour/120-40-3: tactile 18 of 20 frames (1 missing, 1 unreadable), audio.wav holds 1.50 s, 03audio.txt "
        "spans 2.00 s, 1 steps of action id 5 (not executed by the code) kept as hold"]


def test_real_pour_take(tmp_path, capsys):
    assert msbot("import", "msbot-code", POUR, tmp_path / "ds") == 0
    err = capsys.readouterr().err
    assert "note: pour/120-40-1: rgb 1 of 2258 frames (2257 missing), tactile 1 of 1222 frames (1221 missing), " \
           "audio.wav missing\n" in err
    with Episode(tmp_path / "ds" / "episodes" / "msbot-pour-120-40-1.mcap") as ep:
        assert ep.meta["parameters"] == {"initial_mass_g": 120, "target_mass_g": 40} and ep.meta["take"] == 1
        names = [s.message["name"] for s in ep.read("action")]
        assert len(names) == 356 and names[:3] == ["hold"] * 3 and names[3:95] == ["x-"] * 92
        assert names[95:157] == ["phi-"] * 62 and names[157:294] == ["hold"] * 137 and names[294:] == ["phi+"] * 62
        assert ep.times("action")[0] == 1714475277196515300 and ep.times("rgb")[0] == 1714475272956792400
        assert ep.times("tactile")[0] == 1714475274097029000 and "audio" not in ep.streams
        pose = np.array([s.value for s in ep.read("pose")])
        assert np.allclose(pose[0, :3], [0.198140747, -0.518407166, 0.41859906])
        # the reported pitch rises to 89.95 deg and folds back to 79.64 while the arm pours; phi turns steadily
        _, arm = ep.vectors("arm_pose")
        assert arm[:, 4].max() == 89.949045 and arm[157, 4] == 79.643597
        assert np.allclose(np.degrees(pose[157, 3]), -12.4, atol=1e-3) and abs(np.degrees(pose[-1, 3]) + 0.2) < 1e-3
        assert ep.meta["move_check"] == {"steps": 355, "disagree": 0, "first": []}
        assert ep.meta["missing"]["audio"] == {"missing": ["audio.wav"]}
        assert ep.meta["lacking_streams"] == ["audio"]
        assert ep.meta["missing"]["rgb"] == {"listed": 2258, "found": 1, "missing": 2257, "unreadable": 0}
        assert ep.read("rgb")[0].value.shape == (480, 640, 3)


def test_real_peg_take_keeps_the_codes_depth_pictures_apart(tmp_path, capsys):
    assert msbot("import", "msbot-code", DATA / "peg", tmp_path / "ds") == 0
    out = capsys.readouterr().err
    assert "peg_insertion's depth is not among the code's streams (sources.msbot_code.streams): the episodes have " \
           "no /depth" in out and "/depth_jet (not a modality of peg_insertion): the code's depth picture" in out
    assert "peg/1: rgb 1 of 2855 frames (2854 missing), tactile 1 of 2024 frames (2023 missing), depth_jet 1 of " \
           "2855 frames (2854 missing)" in out
    with Episode(tmp_path / "ds" / "episodes" / "msbot-peg-1.mcap") as ep:
        assert ep.meta["parameters"] == {} and ep.meta["take"] == 1 and "depth" not in ep.streams
        jet = ep.read("depth_jet")[0]
        assert ep.kind("depth_jet") == "image" and jet.value.shape == (480, 640, 3)
        ids = [s.message["source_action"] for s in ep.read("action")]
        names = [s.message["name"] for s in ep.read("action")]
        assert len(ids) == 523 and {i: n for i, n in zip(ids, names)} == \
            {0: "hold", 1: "x+", 2: "x-", 3: "y+", 5: "z-", 6: "phi+"}
        phi = np.degrees([s.value[3] for s in ep.read("pose")])
        assert phi[0] == 0 and abs(phi[-1] - 44.399989) < 1e-4         # 148 turns of +0.3 deg about base z
        assert ep.meta["move_check"]["disagree"] == 0


# ---------------------------------------------------------------- resuming, and nothing half-written

KILL_IN_SECOND = """
import os, signal, sys
from collector.interchange.importing import ImportRun
tick = ImportRun.tick
def dying(self, n=1):
    tick(self, n)
    if self.report.episodes == 1:
        os.kill(os.getpid(), signal.SIGKILL)
ImportRun.tick = dying
from collector.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_killed_import_resumes_and_leaves_nothing_half_registered(tmp_path, capsys, monkeypatch):
    root = tmp_path / "data" / "pour"
    for name in ("90-40-1", "90-40-2", "90-40-3"):
        write_take(root / name, ids=STEP_IDS[:6], rgb=8, tactile=4, audio_s=0.2, span_s=0.2, missing=(), empty=())
    ds = tmp_path / "ds"
    r = subprocess.run([sys.executable, "-c", KILL_IN_SECOND, "import", "msbot-code", root, ds],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert sorted(p.name for p in (ds / "episodes").iterdir()) == ["msbot-pour-90-40-1.mcap"]
    with Dataset(ds) as d:
        assert [e.id for e in d.catalog.episodes()] == ["msbot-pour-90-40-1"]
    assert list((ds / ".importing").iterdir())                        # the dead writer's file, never registered

    from collector.interchange.importing import ImportRun
    tick = ImportRun.tick

    def interrupted(self, n=1):
        tick(self, n)
        if self.report.episodes == 1:
            raise KeyboardInterrupt
    monkeypatch.setattr(ImportRun, "tick", interrupted)
    assert msbot("import", "msbot-code", root, ds) == 130             # Ctrl-C in the next episode
    assert "imported" not in capsys.readouterr().out
    assert sorted(p.name for p in (ds / "episodes").iterdir()) == ["msbot-pour-90-40-1.mcap", "msbot-pour-90-40-2.mcap"]
    monkeypatch.undo()
    assert msbot("import", "msbot-code", root, ds) == 0
    assert "imported 1 episodes (2 already there) of task pouring" in capsys.readouterr().out
    with Dataset(ds) as d:
        assert [e.id for e in d.catalog.episodes()] == [f"msbot-pour-90-40-{k}" for k in (1, 2, 3)]
        assert all(e.n_steps == 6 for e in d.catalog.episodes())
    assert not (ds / ".importing").exists()


# ---------------------------------------------------------------- bad input

def break_record(line: int, text: str):
    def edit(take: Path):
        rows = (take / "00record.txt").read_text().splitlines()
        rows[line - 1] = text
        (take / "00record.txt").write_text("\n".join(rows) + "\n")
    return edit


def write_file(name: str, text: str):
    return lambda take: (take / name).write_text(text)


def stereo_wav(take: Path):
    with wave.open(str(take / "audio.wav"), "wb") as w:
        w.setnchannels(2), w.setsampwidth(2), w.setframerate(44100)
        w.writeframes(bytes(400))


BAD = {
    "pose": (break_record(3, "2,1700000002.0,[1.0, 2.0, 3.0]"), "00record.txt:3: field 'pose'"),
    "time": (break_record(2, "0,soon,[1, 2, 3, 4, 5, 6]"), "00record.txt:2: field 'unix time': 'soon'"),
    "time going back": (break_record(4, "0,1699999999.0,[1, 2, 3, 4, 5, 6]"), "00record.txt:4: field 'unix time'"),
    "id": (break_record(1, "x,1700000000.0,[1, 2, 3, 4, 5, 6]"), "00record.txt:1: field 'action id'"),
    "unknown id": (break_record(5, "9,1700000002.4,[1, 2, 3, 4, 5, 6]"), "00record.txt:5: action id 9 is not"),
    "short line": (break_record(2, "0"), "00record.txt:2: expected {action id},{unix time},[x, y, z"),
    "frame index": (write_file("01img.txt", "0,1700000000.1\n7x,1700000000.2\n"), "01img.txt:2: field 'frame'"),
    "audio times": (write_file("03audio.txt", "1700000000.0\n"), "03audio.txt: expected two lines"),
    "wav": (write_file("audio.wav", "RIFF, but no"), "audio.wav: not a readable WAV file"),
    "stereo": (stereo_wav, "audio.wav: 2 channels of 16 bits"),
    "not text": (lambda take: (take / "02tactile.txt").write_bytes(b"\xff\xfe\x00"), "02tactile.txt: not a text"),
}


@pytest.fixture(scope="module")
def good_take(tmp_path_factory):
    take = tmp_path_factory.mktemp("good") / "pour" / "90-40-1"
    write_take(take, rgb=6, tactile=3, audio_s=0.1, span_s=0.1, missing=(), empty=())
    return take


@pytest.mark.parametrize("case", list(BAD))
def test_bad_take_files_one_line_nothing_written(case, good_take, tmp_path, capsys):
    edit, says = BAD[case]
    take = tmp_path / "data" / "pour" / "90-40-1"
    shutil.copytree(good_take, take)
    edit(take)
    assert msbot("import", "msbot-code", take.parent, tmp_path / "ds") == 2
    assert says in error_line(capsys)
    assert not (tmp_path / "ds").exists()


def test_bad_folders_and_specs(good_take, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert msbot("import", "msbot-code", tmp_path / "empty", tmp_path / "ds") == 2
    assert "empty: not a take folder of the MS-Bot code (no 00record.txt)" in error_line(capsys)
    bad = tmp_path / "pour" / "150-40-1"
    shutil.copytree(good_take, bad)
    assert msbot("import", "msbot-code", bad, tmp_path / "ds") == 2
    assert "folder name '150-40-1': task pouring: parameter initial_mass_g=150 is not one of 90, 120" \
        in error_line(capsys)
    anon = tmp_path / "takes" / "1"                     # no pour/ or peg/ in the path, no audio or depth files
    shutil.copytree(good_take, anon, ignore=shutil.ignore_patterns("*audio*"))
    assert msbot("import", "msbot-code", anon, tmp_path / "ds") == 2
    assert "takes/1: cannot tell its task (peg_insertion: a peg/ folder in its path, or depth in it; pouring: a " \
           "pour/ folder in its path, or audio.wav or 03audio.txt in it); give --task" in error_line(capsys)
    spec = (Path(load_task("pouring").path)).read_text()
    broken = tmp_path / "broken.toml"
    broken.write_text(spec.replace('"3" = "phi+"', '"3" = "tilt"'))
    assert msbot("import", "msbot-code", good_take, tmp_path / "ds", "--task", broken) == 2
    assert "broken.toml: field 'sources.msbot_code.actions.3': 'tilt' is not an action of pouring" \
        in error_line(capsys)
    broken.write_text(spec.replace('rgb = { files = "rgb/{i}.png"', 'depth = { files = "rgb/{i}.png"')
                      .replace('modalities = ["rgb", ', 'modalities = ["depth", '))
    assert msbot("import", "msbot-code", good_take, tmp_path / "ds", "--task", broken) == 2
    assert "field 'sources.msbot_code.streams.depth': its files are pictures, but depth is a depth stream" \
        in error_line(capsys)
    other = Path(__file__).parents[1] / "data" / "specs" / "so101_pick.toml"
    assert msbot("import", "msbot-code", good_take, tmp_path / "ds", "--task", other) == 2
    assert "has no [sources.msbot_code] table" in error_line(capsys)
    assert msbot("import", "msbot-code", good_take, tmp_path / "ds", "--encode", "depth=h264") == 2
    assert "--encode depth=...: no such picture stream in the takes (streams: rgb, tactile)" in error_line(capsys)
    assert not (tmp_path / "ds").exists()


def test_read_only_dataset_refused_in_one_line(good_take, tmp_path):
    if shutil.which("setpriv") is None:
        pytest.skip("setpriv (util-linux) is not installed")
    base = Path(tempfile.mkdtemp(prefix="msbot-code-ro-"))
    try:
        take = base / "pour" / "90-40-1"
        shutil.copytree(good_take, take)
        for d, _, files in os.walk(base):
            os.chmod(d, 0o755)
            for f in files:
                os.chmod(os.path.join(d, f), 0o644)
        r = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable, "-m",
                            "collector.cli", "import", "msbot-code", str(take), str(base / "ds")],
                           capture_output=True, text=True, timeout=60, cwd=Path(__file__).parents[2])
        if "No module named" in r.stderr:
            pytest.skip("user nobody cannot run this checkout's Python")
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "read-only" in r.stderr, r.stderr
        assert not (base / "ds").exists()
    finally:
        shutil.rmtree(base, ignore_errors=True)


# ---------------------------------------------------------------- the chain: info, labels, LeRobot export

def rule_bounds(ds: Path, author: str) -> list[int]:
    with Dataset(ds) as d:
        (row,) = d.catalog.episodes()
        rev = next(r for r in d.catalog.revisions(row.id) if r.author == author)
        return boundaries_from_labels(rev.labels, row.num_stages)


def test_real_takes_through_info_labels_and_export(synthetic, tmp_path, capsys):
    pour, peg = tmp_path / "pour", tmp_path / "peg"
    assert msbot("import", "msbot-code", POUR, pour) == 0 and msbot("import", "msbot-code", PEG, peg) == 0
    for ds, bounds in ((pour, [95, 157, 294]), (peg, [299, 447])):
        assert msbot("label", "rules", ds, "--rules", "code") == 0
        assert rule_bounds(ds, "rules:code") == bounds
        assert msbot("label", "changepoint", ds) == 0
    capsys.readouterr()
    assert msbot("info", pour, "--json") == 0
    (row,) = json.loads(capsys.readouterr().out)["episodes"]
    assert set(row["label_sources"]) >= {"rule", "changepoint"}
    issues = row["quality"]["issues"]
    assert issues[:3] == ["no audio", "rgb lacks 2257 of 2258 frames", "tactile lacks 1221 of 1222 frames"]
    assert msbot("export", "lerobot", pour, tmp_path / "pour-lr", "--split", "1/0") == 0   # without its audio
    features = json.loads((tmp_path / "pour-lr" / "meta" / "info.json").read_text())["features"]
    assert "observation.images.rgb" in features and "observation.audio" not in features
    # a whole take (the synthetic ones have audio) exports
    _, synth, _, _ = synthetic
    assert msbot("label", "rules", synth, "--rules", "code") == 0
    assert msbot("export", "lerobot", synth, tmp_path / "synth-lr", "--split", "1/0") == 0
    info = json.loads((tmp_path / "synth-lr" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 2 and "observation.audio" in info["features"]


def test_the_codes_depth_pictures_as_a_modality_is_a_spec_change(tmp_path, capsys):
    """A spec that trains on the code's depth pictures, as the code did: only its modalities change."""
    text = Path(load_task("peg_insertion").path).read_text()
    text = text.replace('modalities = ["rgb", "depth", "tactile"]', 'modalities = ["rgb", "depth_jet", "tactile"]')
    text = text.replace('fixed_cameras = ["depth"]', 'fixed_cameras = ["depth_jet"]')
    spec = tmp_path / "peg_code.toml"
    spec.write_text(text + '\n[sensors.depth_jet]\nkind = "image"\n')
    assert msbot("import", "msbot-code", PEG, tmp_path / "ds", "--task", spec) == 0
    out = capsys.readouterr().err
    assert "not among the code's streams" not in out and "not a modality" not in out
    with Dataset(tmp_path / "ds") as d:
        (row,) = d.catalog.episodes()
        with Episode(d.path_of(row)) as ep:
            assert ep.spec.cameras == ("rgb", "depth_jet", "tactile") and ep.meta["lacking_streams"] == []


def test_encode_re_encodes_a_picture_stream(good_take, tmp_path):
    assert msbot("import", "msbot-code", good_take, tmp_path / "ds", "--encode", "rgb=h264:crf=18") == 0
    with Episode(tmp_path / "ds" / "episodes" / "msbot-pour-90-40-1.mcap") as ep:
        assert ep.encoding("rgb").startswith("h264:crf=18") and ep.encoding("tactile") == "png"
        frames = ep.read("rgb")
        assert len(frames) == 6 and frames[-1].value.shape == (12, 16, 3)
