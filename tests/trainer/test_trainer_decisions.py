"""What makes policies learn the task: stage-ending decision metrics, their loss weight and balanced sampling,
the fused colour jitter, the depth window, live frames through the recording codec, and the small configuration."""
import json

import numpy as np
import pytest
import torch
from trainer_testkit import tiny

from collector.format.episode import as_stored, encode_image
from trainer.metrics import decision_metrics, run_stops, stop_flags
from trainer.model import LossConfig, _gray, color_jitter, loss_fn
from trainer.config import load_run
from trainer.train import train
from trainer.trainset import TrainSet, depth_extent, depth_window

ACTIONS = ["a", "b", "c"]
STAGES = ["s0", "s1"]


def _episode(pred):
    """One episode of 10 steps: stage s1 begins at step 6 with action c (a rare, stage-ending action)."""
    action = np.array([0, 0, 1, 0, 0, 0, 2, 2, 2, 2])
    stage = np.array([0] * 6 + [1] * 4)
    return action, stage, np.zeros(10, int), np.arange(10), np.asarray(pred)


def test_onset_error_on_time_early_and_missed():
    on_time = decision_metrics(*_episode([0, 0, 1, 0, 0, 0, 2, 2, 2, 2]), ACTIONS, STAGES)
    assert on_time["onset"] == {"s1": 0.0} and on_time["onset_misses"] == 0 and on_time["balanced_acc"] == 1.0
    early = decision_metrics(*_episode([0, 0, 1, 0, 2, 0, 0, 2, 2, 2]), ACTIONS, STAGES)
    assert early["onset"] == {"s1": 2.0}                           # c first predicted at step 4, two steps early
    # "repeat the previous action": 90 % frame accuracy, yet the stage never ends
    repeat = decision_metrics(*_episode([0, 0, 0, 1, 0, 0, 0, 2, 2, 2]), ACTIONS, STAGES)
    assert repeat["onset_misses"] == 1 and repeat["onset_err"] == 6.0 and repeat["recall"]["c"] == 0.75
    assert repeat["recall"]["b"] == 0.0


def test_stage_recall_shows_a_rare_action_within_one_stage():
    """Action a in stage s1 (a nudge, as pouring's phi- while holding) is missed although a's overall recall is
    high: only the per-stage recall shows it."""
    action = np.array([0, 0, 0, 0, 0, 1, 1, 0, 1, 1])
    stage = np.array([0] * 5 + [1] * 5)
    pred = np.array([0, 0, 0, 0, 0, 1, 1, 1, 1, 1])
    m = decision_metrics(action, stage, np.zeros(10, int), np.arange(10), pred, ACTIONS, STAGES)
    assert m["recall"]["a"] == 5 / 6
    assert m["stage_recall"] == {"s0": {"a": 1.0}, "s1": {"a": 0.0, "b": 1.0}}


def test_stop_error_of_moves_that_the_next_move_ends():
    """The x run that should end over the hole: stopped on time, early or never; a run cut by a pause after which
    the same move resumes (the demonstrator's chance hesitation) is not a decision."""
    names = ["x+", "z-", "hold"]
    action = np.array([0, 0, 0, 0, 1, 1, 2, 0, 0, 1])   # x+ x4 -> z- x2 (stop at 4), hold, x+ x2 -> z- (stop at 9)
    ep = (action, np.zeros(10, int), np.zeros(10, int), np.arange(10))
    on_time = decision_metrics(*ep, np.array([0, 0, 0, 0, 1, 1, 2, 0, 0, 1]), names, ["s0"], idle=2)
    # z- x2 ends at a pause, then x+: stopped on purpose, as predicted (the hold at 6)
    assert on_time["stop"] == {"x+": 0.0, "z-": 0.0} and on_time["stop_runs"] == 3
    late = decision_metrics(*ep, np.array([0, 0, 0, 0, 0, 1, 2, 0, 0, 0]), names, ["s0"], idle=2)
    # teacher-forced, the step after the run already holds the true stop: late is a miss, counted as the run's length
    assert late["stop"] == {"x+": (4 + 2) / 2, "z-": 0.0} and late["stop_runs"] == 3
    early = decision_metrics(*ep, np.array([0, 0, 1, 1, 1, 1, 2, 0, 0, 1]), names, ["s0"], idle=2)
    assert early["stop"]["x+"] == 1.0                                     # z- predicted at step 2: two early


def test_a_pause_is_a_stop_when_another_move_follows_and_a_hesitation_when_the_same_resumes():
    """Pouring's aligning: x- x3, a hesitation, x- x2, then a pause before the tilt: only the second pause stops x-."""
    x, phi, hold = 0, 1, 2
    action = np.array([x, x, x, hold, x, x, hold, hold, phi, phi, hold])
    assert run_stops(action, hold) == [(4, 6), (8, 10)]                   # the tilt's run ends in the episode's pause
    flags = stop_flags(action, np.zeros(11, int), np.arange(11), hold)
    assert np.flatnonzero(flags).tolist() == [6, 10]
    # a second episode, its samples stored out of order, is read in its own steps
    order = np.r_[np.arange(11), 11 + np.arange(4)[::-1]]
    two = stop_flags(np.r_[action, [x, x, phi, phi][::-1]], np.r_[np.zeros(11, int), np.ones(4, int)], order, hold)
    assert np.flatnonzero(two).tolist() == [6, 10, 12]                    # the phi at step 2 (stored third)


def test_onset_weight_scales_the_stage_ending_samples():
    logits = torch.zeros(4, 3, requires_grad=True)
    batch = {"action": torch.tensor([0, 1, 2, 0]), "since_start": torch.tensor([3, 0, 0, 1]),
             "stage_prev": torch.tensor([0, -1, 0, 0])}                    # only sample 2 begins a later stage
    out = {"logits": logits, "gate": None}
    loss, _ = loss_fn(out, batch, LossConfig(onset_weight=10.0))
    loss.backward()
    g = logits.grad.norm(dim=1)
    assert torch.isclose(g[2], 10 * g[0]) and torch.isclose(g[1], g[0])


def test_stop_weight_scales_the_flagged_stop_decisions():
    """Only the samples TrainSet flags as stops (trainer/metrics.py stop_flags) are weighted."""
    logits = torch.zeros(4, 3, requires_grad=True)
    batch = {"action": torch.tensor([0, 1, 2, 0]), "stop": torch.tensor([False, True, True, False]),
             "since_start": torch.tensor([3, 3, 3, 3]), "stage_prev": torch.tensor([0, 0, 0, 0])}
    loss, _ = loss_fn({"logits": logits, "gate": None}, batch, LossConfig(stop_weight=5.0))
    loss.backward()
    g = logits.grad.norm(dim=1)
    assert torch.isclose(g[1], 5 * g[0]) and torch.isclose(g[2], 5 * g[0]) and torch.isclose(g[3], g[0])


def test_fused_jitter_equals_brightness_contrast_saturation_in_turn():
    torch.manual_seed(0)
    x = torch.rand(5, 2, 3, 12, 16) * 0.6 + 0.2
    got = color_jitter(x, (0.3, 0.3, 0.3), torch.Generator().manual_seed(4))
    g = torch.Generator().manual_seed(4)
    f = [1 + (torch.rand(5, generator=g) * 2 - 1) * 0.3 for _ in range(3)]
    fb, fc, fs = (v.view(5, 1, 1, 1, 1) for v in f)
    y = x * fb                                                              # brightness
    m = _gray(y).mean(dim=(-3, -2, -1), keepdim=True)
    y = (y - m) * fc + m                                                    # contrast about the frame's mean grey
    gr = _gray(y)
    y = ((y - gr) * fs + gr).clamp(0, 1)                                    # saturation about each pixel's grey
    assert torch.allclose(got, y, atol=1e-5)


def test_depth_window_covers_the_moving_foreground_not_the_background():
    frames = np.full((20, 30, 40), 1500, np.uint16)                         # far wall
    frames[:, 20:] = 700                                                    # static floor
    for i in range(20):
        frames[i, 5:15, 2 * i:2 * i + 6] = 580 + i                          # a box sliding across, nearer
    hi, fg = depth_extent(frames)
    assert hi == 1500 and fg == (580.0, 599.0)
    lo, top = depth_window([(hi, fg)])
    assert lo == pytest.approx(575.25) and top == pytest.approx(603.75)    # a quarter of its 19 mm each side
    assert depth_window([(1500.0, None)]) == [0.0, 1500.0]                  # nothing moves: the whole range


def test_live_frames_pass_through_the_recording_codec():
    rng = np.random.default_rng(0)
    img = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
    import cv2

    from collector.format.episode import CompressedImage
    msg = CompressedImage()
    msg.ParseFromString(encode_image(img, 0))
    stored = cv2.cvtColor(cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.array_equal(as_stored("image", img), stored) and not np.array_equal(stored, img)
    depth = rng.integers(0, 4000, (48, 64)).astype(np.uint16)
    assert as_stored("depth", depth) is depth


def test_balanced_sampling_draws_rare_actions_more_and_checkpoints_by_onset(pouring_ts, tmp_path):
    ts = TrainSet(pouring_ts / "ts")
    train(pouring_ts / "ts", tmp_path / "run", tiny(train__epochs=1, train__balance=1.0, train__max_batches=1),
          quiet=True)
    from trainer.train import Dist, _order, balanced_weights, epoch_generator, log_prior
    idx = ts.indices("train")
    w = balanced_weights(ts, idx, log_prior(ts, idx, ts.info.num_actions), 1.0)
    drawn = _order(idx, epoch_generator(0, 0), Dist("cpu"), 0, 0, w)
    counts = np.bincount(np.asarray(ts.a["action"])[np.resize(drawn, 20 * len(drawn))], minlength=ts.info.num_actions)
    natural = np.bincount(np.asarray(ts.a["action"])[idx], minlength=ts.info.num_actions)
    present = natural > 0
    share = counts[present] / counts.sum()
    assert share.max() / share.min() < (natural[present].max() / natural[present].min())
    # by (stage, action): each pair drawn alike at balance 1, however rare within its stage
    w = balanced_weights(ts, idx, log_prior(ts, idx, ts.info.num_actions), 1.0, "stage_action")
    pair = np.asarray(ts.a["stage"])[idx] * ts.info.num_actions + np.asarray(ts.a["action"])[idx]
    mass = {int(k): float(w[pair == k].sum()) for k in np.unique(pair)}
    assert max(mass.values()) == pytest.approx(min(mass.values()))
    m = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[-1])
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=False)
    assert best["metrics"]["val_onset_err"] == m["val_onset_err"] and m["val_boundaries"] > 0
    model, cfg, _, _, pre = load_run(tmp_path / "run")
    assert cfg.train.select == "onset" and pre.downsample == 2 and model.encoders["rgb"].backbone.keypoints


def test_best_checkpoint_is_never_the_warm_up_epoch_when_epochs_follow(pouring_ts, tmp_path, monkeypatch):
    """A validation score that ranks the warm-up first (as a noisy onset error did for two pouring seeds, whose
    warm-up models then failed nearly every pour) still leaves best.pt to a later epoch; a run of the warm-up alone
    keeps it."""
    import trainer.train as tt
    monkeypatch.setattr(tt, "selection_score", lambda metrics, select: -float(metrics["epoch"]))   # epoch 1 first
    train(pouring_ts / "ts", tmp_path / "run", tiny(train__epochs=3, train__max_batches=1), quiet=True)
    assert torch.load(tmp_path / "run" / "best.pt", weights_only=False)["epoch"] == 2
    train(pouring_ts / "ts", tmp_path / "alone", tiny(train__epochs=1, train__max_batches=1), quiet=True)
    assert torch.load(tmp_path / "alone" / "best.pt", weights_only=False)["epoch"] == 1


def test_checkpoint_choice_prefers_timely_decisions_over_frame_accuracy():
    from trainer.train import selection_score
    repeat = {"val_acc": 0.90, "val_onset_err": 40.0, "val_balanced_acc": 0.5, "train_acc": 0.9}
    decides = {"val_acc": 0.86, "val_onset_err": 2.0, "val_balanced_acc": 0.8, "train_acc": 0.9}
    assert selection_score(decides, "onset") > selection_score(repeat, "onset")
    assert selection_score(decides, "acc") < selection_score(repeat, "acc")
    # decisions: the same onset error, but one checkpoint stops its moves where the demonstrator does
    stops = {**decides, "val_stop_err": 1.0}
    runs_on = {**decides, "val_stop_err": 6.0}
    assert selection_score(stops, "decisions") > selection_score(runs_on, "decisions")
    assert selection_score(stops, "onset") == selection_score(runs_on, "onset")


def test_peg_lateral_offset_is_recoverable_from_the_depth_view(tmp_path):
    """Observability probe (trainer/probe.py): a small CNN reads the peg's lateral position y from the newest depth
    frame as the policy gets it (crop, half resolution, foreground depth window), to a fraction of its spread; with
    average pooling alone (no keypoints) the same probe does worse."""
    from collector import Dataset, load_task
    from collector.record.scripted import record_scripted
    from trainer.probe import probe_pose
    from trainer.trainset import BuildOptions, build
    spec = load_task("peg_insertion")
    # cameras at the control rate: the training set keeps one frame per step, so faster ones only cost render time
    sensors = {"rgb_size": [160, 120], "depth_size": [160, 120], "tactile_size": [100, 75],
               "rgb_hz": 5.0, "depth_hz": 5.0, "tactile_hz": 5.0}
    with Dataset(tmp_path / "peg", create=True) as ds:
        for k in range(10):   # fewer episodes and the probe tells them apart instead of reading y
            record_scripted(ds, spec, spec.resolve_params({}), seed=k, sim_params={"sensors": sensors})
    build(tmp_path / "peg", tmp_path / "ts", BuildOptions(split=(7, 3), labels=("truth",)))
    ts = TrainSet(tmp_path / "ts")
    assert ts.info.fixed_cameras == ["depth"]                      # the spec's: train() does not random-crop it
    assert ts.pre.frames == 1 and ts.a["frame_index"].shape[1] == 1   # the spec's brief history
    kp = probe_pose(ts, "depth", 1, steps=150)
    avg = probe_pose(ts, "depth", 1, steps=150, keypoints=False)
    assert kp["rmse"] < 0.3 * kp["std"], kp                      # measured: 0.23 of the spread, 0.42 cm
    assert kp["rmse"] < 0.5 * avg["rmse"], (kp, avg)             # average pooling: no better than the spread


def test_progress_loss_regresses_the_steps_until_the_stage_ends_where_one_follows():
    """L1 on min(until_next, cap) / cap, over the samples with a next stage only (the last stage never ends)."""
    pred = torch.tensor([0.0, 0.5, 0.5], requires_grad=True)
    batch = {"action": torch.tensor([0, 0, 0]), "until_next": torch.tensor([10, 7, 100]),
             "stage_next": torch.tensor([1, -1, 2])}
    cfg = LossConfig(progress_weight=2.0, progress_cap=50)
    loss, parts = loss_fn({"logits": torch.zeros(3, 2), "gate": None, "progress": pred}, batch, cfg)
    expected = (abs(0.0 - 10 / 50) + abs(0.5 - 1.0)) / 2                  # sample 1 has no next stage
    assert torch.isclose(parts["progress"], torch.tensor(expected))
    loss.backward()
    assert pred.grad[1] == 0 and pred.grad[0] < 0 and pred.grad[2] < 0
    assert torch.isclose(loss, torch.log(torch.tensor(2.0)) + 2.0 * expected)   # ce of uniform logits + weighted
