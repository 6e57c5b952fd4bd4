"""The training loop (stage tokens after warm-up, exact resume, DDP path, CLI) and streaming inference."""
import json
import socket

import numpy as np
import pytest
import torch
from trainer_testkit import tiny

from collector import Dataset
from collector.cli import main as msbot
from trainer.infer import Policy, replay
from trainer.model import prepare
from trainer.config import load_run
from trainer.train import stage_sample, train
from trainer.trainset import TrainSet


@pytest.mark.parametrize("per_stage", [None, 5])
def test_stage_tokens_equal_the_per_stage_mean_after_warmup(pouring_ts, tmp_path, per_stage):
    """After warm-up each stage token is the mean state token of that stage's training samples: all of them, or at
    most `per_stage`, evenly spread over the stage (fp32 here, so the mean is exact)."""
    train(pouring_ts / "ts", tmp_path / "run", tiny(train__epochs=1, train__precision="fp32",
                                                    train__stage_samples=per_stage), quiet=True)
    model, _, _, info, pre = load_run(tmp_path / "run", "last")
    assert bool(model.stage_ready) and pre.downsample == 2   # the small configuration's input size, kept by the run
    ts = TrainSet(pouring_ts / "ts")
    idx = ts.indices("train")
    stages = np.asarray(ts.a["stage"])
    chosen = stage_sample(stages, idx, per_stage)
    counts = np.bincount(stages[chosen], minlength=model.S)
    if per_stage is None:
        assert np.array_equal(chosen, idx)
    else:
        full = np.bincount(stages[idx], minlength=model.S)
        assert np.array_equal(counts, np.minimum(full, per_stage)) and full.max() > per_stage
        for s in range(model.S):   # spread from the stage's first sample to its last
            of_s = idx[stages[idx] == s]
            if len(of_s) > per_stage:
                assert chosen[stages[chosen] == s][[0, -1]].tolist() == [of_s[0], of_s[-1]]
    with torch.no_grad():
        batch = prepare(ts.batch(chosen), info, pre, False)
        z = model(batch)["state"]
    for s in range(model.S):
        assert torch.allclose(model.stage_tokens[s], z[batch["stage"] == s].mean(0), atol=1e-5)
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 1 and {"train_loss", "train_acc", "train_stage_acc", "val_acc", "val_recall", "val_balanced_acc",
                                 "val_onset_err"} <= json.loads(lines[0]).keys()


def test_a_spec_fixed_camera_is_neither_cropped_nor_jittered(pouring_ts, tmp_path):
    """The pouring spec names the gel in fixed_cameras: it trains as --fixed-view trains it, with no random crop and
    no colour jitter (the gel's intensities are its signal); the colour camera keeps both."""
    assert json.loads((pouring_ts / "ts" / "manifest.json").read_text())["info"]["fixed_cameras"] == ["tactile"]
    train(pouring_ts / "ts", tmp_path / "run", tiny(train__epochs=1), quiet=True)
    aug = json.loads((tmp_path / "run" / "config.json").read_text())["augment"]
    assert aug["fixed"] == ["tactile"] and aug["jitter"]["tactile"] == [0.0, 0.0, 0.0]
    assert aug["jitter"]["rgb"] == [0.2, 0.02, 0.02]


def test_resume_reaches_the_same_loss(pouring_ts, tmp_path, monkeypatch):
    import trainer.train as tt
    full = train(pouring_ts / "ts", tmp_path / "full", tiny(train__epochs=2), quiet=True)
    train(pouring_ts / "ts", tmp_path / "part", tiny(train__epochs=1), quiet=True)
    steps = []
    run_batch = tt.run_batch
    monkeypatch.setattr(tt, "run_batch", lambda *a, **k: (steps.append(a[5]), run_batch(*a, **k))[1])
    resumed = train(pouring_ts / "ts", tmp_path / "part", tiny(train__epochs=2), resume=True, quiet=True)
    assert steps.count(True) == 2            # only the second epoch ran (max_batches=2)
    assert resumed == full
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert len((tmp_path / "part" / "metrics.jsonl").read_text().splitlines()) == 2


def test_weight_average_is_what_inference_loads_and_resumes_exactly(pouring_ts, tmp_path):
    from trainer.train import WeightAverage
    lin = torch.nn.Linear(2, 1)
    w0 = lin.weight.detach().clone()
    avg = WeightAverage(lin, 0.5)
    with torch.no_grad():
        lin.weight.fill_(1.0)
    avg.update()                                   # first update: decay (1 + 1) / (10 + 1), not 0.5
    assert torch.allclose(avg.model.weight, w0 * 2 / 11 + 9 / 11)
    with pytest.raises(Exception, match="train.ema 1.0"):
        WeightAverage(lin, 1.0)
    full = train(pouring_ts / "ts", tmp_path / "full", tiny(train__epochs=2, train__ema=0.9), quiet=True)
    train(pouring_ts / "ts", tmp_path / "part", tiny(train__epochs=1, train__ema=0.9), quiet=True)
    resumed = train(pouring_ts / "ts", tmp_path / "part", tiny(train__epochs=2, train__ema=0.9), resume=True,
                    quiet=True)
    assert resumed == full
    a, b = (torch.load(tmp_path / r / "checkpoint.pt", weights_only=False) for r in ("full", "part"))
    assert all(torch.equal(a["ema"]["model"][k], b["ema"]["model"][k]) for k in a["model"])
    assert not all(torch.equal(a["ema"]["model"][k], a["model"][k]) for k in a["model"])   # it is an average
    assert bool(a["ema"]["model"]["stage_ready"])
    model = load_run(tmp_path / "full", "last")[0]
    assert all(torch.equal(v, a["ema"]["model"][k]) for k, v in model.state_dict().items())


def test_ddp_world_size_one_gloo(pouring_ts, tmp_path, monkeypatch):
    import torch.distributed as dist
    if not dist.is_available():
        pytest.skip("torch.distributed is not available in this build")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for k, v in {"WORLD_SIZE": "1", "RANK": "0", "LOCAL_RANK": "0", "MASTER_ADDR": "127.0.0.1",
                 "MASTER_PORT": str(port)}.items():
        monkeypatch.setenv(k, v)
    m = train(pouring_ts / "ts", tmp_path / "ddp", tiny("mulsa", train__epochs=1, train__max_batches=1), quiet=True)
    assert m["epoch"] == 1 and not dist.is_initialized()
    assert (tmp_path / "ddp" / "checkpoint.pt").exists()


@pytest.mark.parametrize("method", ["msbot", "du"])
def test_bf16_trains_on_any_cpu(pouring_ts, tmp_path, method):
    """--precision bf16 trains where the CPU has no native bf16 too (oneDNN has no bf16 LSTM there: the two methods
    with an LSTM run ATen's), and its losses are bf16's, not fp32's."""
    losses = {}
    for precision in ("fp32", "bf16"):
        m = train(pouring_ts / "ts", tmp_path / precision, tiny(method, train__epochs=1, train__max_batches=2,
                                                                  train__precision=precision), quiet=True)
        losses[precision] = m["train_loss"]
        run = json.loads((tmp_path / precision / "config.json").read_text())
        assert run["train"]["precision"] == run["machine"]["precision"] == precision   # what it computed in
    assert np.isfinite(losses["bf16"]) and losses["bf16"] != losses["fp32"]


@pytest.mark.parametrize("trainset,new_audio", [("ts", 6), ("ts_anchored", 1)])
def test_streaming_gives_the_same_actions_as_full_reencoding(pouring_ts, tmp_path, trainset, new_audio):
    train(pouring_ts / trainset, tmp_path / "run", tiny(train__epochs=1, train__max_batches=1), quiet=True)
    ts = TrainSet(pouring_ts / trainset)
    e = ts.manifest["episodes"][-1]
    idx = np.arange(e["first_sample"], e["first_sample"] + e["n_steps"])
    model, *_ = load_run(tmp_path / "run")
    with torch.no_grad():   # the training-set path: every frame of every stack encoded in one batch
        offline = torch.softmax(model(prepare(ts.batch(idx), ts.info, ts.pre, False))["logits"], 1)
    runs = {}
    with Dataset(pouring_ts / "ds") as ds:
        for cache in (True, False):
            for precision in ("fp32", "bf16"):
                policy = Policy.load(tmp_path / "run", cache=cache, precision=precision)
                with ds.open(e["id"]) as ep:
                    runs[cache, precision] = (replay(policy, ep), policy.analysis)
    assert runs[True, "fp32"][0] == runs[False, "fp32"][0] == offline.argmax(1).tolist()
    assert runs[True, "bf16"][0] == runs[False, "bf16"][0]
    probs = {k: torch.tensor([s.probs for s in a]) for k, (_, a) in runs.items()}
    assert torch.allclose(probs[True, "fp32"], offline, atol=1e-5)
    assert torch.allclose(probs[True, "bf16"], probs[False, "bf16"], atol=1e-5)
    runs = {cache: runs[cache, "fp32"] for cache in (True, False)}
    # streaming encodes only the newest frame of each visual modality (and the moving audio pieces)
    assert [s.encoded for s in runs[True][1][1:]] == [2 + new_audio] * (e["n_steps"] - 1)
    assert max(s.encoded for s in runs[False][1]) == 2 * 6 + 6
    step = runs[True][1][-1]
    assert set(step.modality_attention) == {"rgb", "audio", "tactile"}
    assert abs(sum(step.modality_attention.values()) - 1) < 1e-5 and len(step.gate) == 4
    assert json.loads(policy.analysis_json())["stages"][0] == "aligning"


def test_policy_needs_the_conditioned_parameter_values_it_knows(pouring_ts, tmp_path):
    train(pouring_ts / "ts", tmp_path / "run", tiny("concat", train__epochs=1, train__max_batches=1), quiet=True)
    policy = Policy.load(tmp_path / "run")
    policy.reset({"target_mass_g": 60})   # both varying parameters are conditioned; the initial mass's default
    assert policy.info.conditioned == [["initial_mass_g", [90, 120]], ["target_mass_g", [40, 60]]]
    assert policy.param_idx == [0, 1]
    policy.reset({"initial_mass_g": 120, "target_mass_g": 40})
    assert policy.param_idx == [1, 0]
    with pytest.raises(Exception, match="target_mass_g"):
        policy.reset({"target_mass_g": 50})


def test_cli_trains_and_bad_input_is_one_line(pouring_ts, tmp_path, capsys):
    assert msbot(["train", str(pouring_ts / "ts"), str(tmp_path / "r"), "--method", "du", "--epochs", "1",
                  "--set", "train.max_batches=1", "--set", "train.batch_size=4", "--threads", "1"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["epoch"] == 1
    ts, x = str(pouring_ts / "ts"), str(tmp_path / "x")
    for argv in (["train", ts, str(tmp_path / "r")],                      # run exists
                 ["train", ts, x, "--method", "lstm"],
                 ["train", ts, x, "--method", "concat", "--ablate", "no_blur"],
                 ["train", ts, x, "--device", "cuda:7"],
                 ["train", ts, x, "--set", 'augment.fixed=["tactle"]'],
                 ["train", ts, x, "--set", 'augment.fixed=["audio"]'],   # not a camera
                 ["train", ts, x, "--config", "nonesuch"],
                 ["train", ts],                                            # no OUT
                 ["train", str(tmp_path / "nothing"), x],
                 ["trainset", "build", str(pouring_ts / "ds"), str(tmp_path / "t"), "--labels", "human,magic"],
                 ["trainset", "build", str(pouring_ts / "ds"), str(tmp_path / "t"), "--frames", "0"],
                 ["trainset", "build", str(tmp_path / "nothing"), str(tmp_path / "t")]):
        assert msbot(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("msbot: error: "), err
    assert not (tmp_path / "x").exists()


def test_trainset_frames_come_from_the_spec_unless_given(pouring_ts, tmp_path, capsys):
    """The brief history T: --frames, else the task spec's `frames`, else the paper's 6 (pouring sets none)."""
    assert TrainSet(pouring_ts / "ts").pre.frames == 6
    assert msbot(["trainset", "build", str(pouring_ts / "ds"), str(tmp_path / "t2"), "--frames", "2",
                  "--labels", "truth"]) == 0
    ts = TrainSet(tmp_path / "t2")
    assert ts.pre.frames == 2 and ts.a["frame_index"].shape[1] == 2
