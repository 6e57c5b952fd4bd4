"""Training sets: strictly earlier history and frames, manifest, depth in millimetres, reading through collector."""
import ast
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from trainer_testkit import SMALL_IMAGES

from collector import Dataset, UserError, load_task
from collector.record.synthetic import make_episode
from trainer.trainset import BuildOptions, Preprocess, TrainSet, build, log_mel, mel_filterbank


def test_no_sample_history_contains_its_own_action(pouring_ts):
    ts = TrainSet(pouring_ts / "ts")
    for e in ts.manifest["episodes"]:
        sl = slice(e["first_sample"], e["first_sample"] + e["n_steps"])
        acts = np.asarray(ts.a["action"][sl], np.int64)
        hist = np.asarray(ts.a["history"][sl], np.int64)
        for i in range(len(acts)):
            earlier = acts[:i][-ts.pre.history:]
            expect = np.concatenate([np.full(ts.pre.history - len(earlier), -1), earlier])
            assert (hist[i] == expect).all(), f"step {i}"
            assert (hist[i] >= 0).sum() == min(i, ts.pre.history)   # step i's own action is never in its history


def test_frames_are_strictly_before_the_action_and_stored_once(pouring_ts):
    ts = TrainSet(pouring_ts / "ts")
    t = np.asarray(ts.a["t_ns"])
    fi = np.asarray(ts.a["frame_index"])
    steps = np.asarray(ts.a["step"])
    for m in ("rgb", "tactile"):
        ft = np.asarray(ts.a[f"frame_t_{m}"])
        assert ts.a[f"frames_{m}"].shape[0] == len(ts)          # one frame per step, not T per sample
        own = ft[np.arange(len(ts))]
        assert ((own < t) | (steps == 0)).all()                    # the newest frame precedes the action
        assert (ft[fi] <= t[:, None]).all()
    assert (np.diff(fi, axis=1) >= 0).all() and (fi[:, -1] == np.arange(len(ts))).all()
    assert ts.a["audio_audio"].shape[1:] == (6, 64, 48)


def test_manifest_names_episodes_revisions_and_checksums(pouring_ts):
    m = json.loads((pouring_ts / "ts" / "manifest.json").read_text())
    with Dataset(pouring_ts / "ds") as ds:
        rows = {r.id: r for r in ds.catalog.episodes()}
        for e in m["episodes"]:
            assert e["checksum"] == rows[e["id"]].checksum
            assert e["label_revision"] == ds.catalog.current(e["id"]).id
    assert {e["split"] for e in m["episodes"]} == {"train", "val"}
    assert m["counts"]["train"] + m["counts"]["val"] == m["samples"]
    assert all(len(a["sha256"]) == 64 for a in m["arrays"].values())
    assert not (pouring_ts / "ts.tmp").exists()
    with pytest.raises(UserError, match="already exists"):
        build(pouring_ts / "ds", pouring_ts / "ts")


def test_depth_stays_in_millimetres(tmp_path):
    spec = load_task("peg_insertion")
    with Dataset(tmp_path / "ds", create=True) as ds:
        make_episode(ds, spec, [0, 1, 4, 5, 6] * 4, [0] * 8 + [1] * 6 + [2] * 6, size=(80, 60))
    m = build(tmp_path / "ds", tmp_path / "ts", BuildOptions(split=None, pre=SMALL_IMAGES))
    ts = TrainSet(tmp_path / "ts")
    depth = np.asarray(ts.a["frames_depth"])
    assert depth.dtype == np.uint16 and depth.max() > 255          # 500 + frame number mm, never wrapped to uint8
    assert m["info"]["conditioned"] == [] and ts.batch([0, 1])["params"].shape == (2, 0)


def test_selection_errors_are_one_line(tmp_path):
    with Dataset(tmp_path / "ds", create=True):
        pass
    with pytest.raises(UserError, match="no episodes"):
        build(tmp_path / "ds", tmp_path / "ts")
    with pytest.raises(UserError, match="not a dataset|no such dataset"):
        build(tmp_path / "missing", tmp_path / "ts2")


def test_log_mel_matches_torch_stft():
    pre = Preprocess()
    x = np.random.default_rng(0).normal(0, 0.1, 8000).astype(np.float32)
    ours = log_mel(x, pre)
    assert ours.shape == (64, 48)
    spec = torch.stft(torch.from_numpy(x), pre.n_fft, pre.hop, window=torch.hann_window(pre.n_fft), center=False,
                      return_complex=True).abs() ** 2
    ref = torch.log(torch.from_numpy(mel_filterbank(pre.n_fft, pre.n_mels, pre.audio_rate)).T @ spec + 1e-8)
    assert np.allclose(ours, ref.numpy(), atol=1e-3)


def test_trainer_reads_data_only_through_collector():
    forbidden = {"mcap", "mcap_protobuf", "sqlite3", "foxglove_schemas_protobuf", "sim", "labeler", "viewer"}
    for path in Path(__file__).resolve().parents[2].joinpath("trainer").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            for n in names:
                assert n.split(".")[0] not in forbidden, f"{path.name} imports {n}"


def test_log_mel_runs_numpy_blas_on_one_thread_and_gives_the_same_pieces():
    """OpenBLAS splits even a log-mel piece's small product over every core (and its threads spin after it);
    audio_pieces limits it to one thread for the call and restores it after, with identical pieces."""
    from threadpoolctl import threadpool_info

    from trainer.trainset import Preprocess, audio_pieces, log_mel, one_blas_thread

    def blas_threads():
        return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    before = blas_threads()
    with one_blas_thread():
        assert blas_threads() and set(blas_threads()) == {1}
    assert blas_threads() == before
    pre = Preprocess()
    rng = np.random.default_rng(0)
    pcm = (rng.standard_normal(16000 * 4) * 3000).astype(np.int16)
    pieces = audio_pieces([(0, pcm)], 16000, 3_500_000_000, pre)
    x = pcm[8000:8000 + 48000] / 32768.0
    expected = np.stack([log_mel(p, pre) for p in np.split(x.astype(np.float32), pre.frames)]).astype(np.float16)
    np.testing.assert_array_equal(pieces, expected)
