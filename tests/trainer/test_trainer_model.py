"""Models: every method trains and overfits, the gate penalty reaches only the gate, blur, stage tokens."""
import numpy as np
import pytest
import torch
from trainer_testkit import tiny

from collector.errors import UserError
from trainer.model import Augment, LossConfig, ResNet18, build_model, loss_fn, penalty_weights, prepare
from trainer.trainset import TrainSet

VARIANTS = [("msbot", None), ("msbot", "no_blur"), ("msbot", "no_stage"), ("msbot", "no_state"),
            ("concat", None), ("du", None), ("mulsa", None)]


def fixed_batch(ts, n=8):
    idx = ts.indices("train")[np.linspace(0, len(ts.indices("train")) - 1, n).astype(int)]
    return prepare(ts.batch(idx), ts.info, ts.pre, False)


@pytest.mark.parametrize("method,ablate", VARIANTS)
def test_each_method_overfits_a_tiny_batch(pouring_ts, method, ablate):
    ts = TrainSet(pouring_ts / "ts")
    torch.manual_seed(0)
    model = build_model(ts.info, tiny(method, ablate).model, ts.pre.frames)
    batch = fixed_batch(ts)
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    first = None
    for step in range(1, 151):
        model.train()
        loss, parts = loss_fn(model(batch), batch, LossConfig())
        first = first if first is not None else float(parts["ce"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 10 == 0:
            model.eval()
            with torch.no_grad():
                out = model(batch)
            if (out["logits"].argmax(1) == batch["action"]).all():
                break
    assert (out["logits"].argmax(1) == batch["action"]).all(), f"not overfit after {step} steps"
    assert float(torch.nn.functional.cross_entropy(out["logits"], batch["action"])) < 0.5 * first
    assert (out["gate"] is not None) == (method == "msbot" and ablate not in ("no_stage", "no_state"))


def test_gate_penalty_gradient_reaches_only_the_gate(pouring_ts):
    ts = TrainSet(pouring_ts / "ts")
    model = build_model(ts.info, tiny().model, ts.pre.frames)
    model.set_stage_tokens(torch.randn(model.S, model.D), torch.ones(model.S, dtype=torch.bool))
    batch = fixed_batch(ts)
    out = model(batch)
    pen = (out["gate"] * penalty_weights(batch, model.S, LossConfig())).mean()
    named = list(model.named_parameters())
    grads = torch.autograd.grad(pen, [p for _, p in named], allow_unused=True)
    touched = {n for (n, _), g in zip(named, grads) if g is not None and g.abs().sum() > 0}
    assert touched == {"gate.weight", "gate.bias"}
    # the action loss, in contrast, reaches the state tokenizer and the encoders
    ce = torch.nn.functional.cross_entropy(model(batch)["logits"], batch["action"])
    grads = torch.autograd.grad(ce, [p for _, p in named], allow_unused=True)
    touched = {n for (n, _), g in zip(named, grads) if g is not None and g.abs().sum() > 0}
    assert "state_proj.weight" in touched and any(n.startswith("encoders.") for n in touched)


def test_blur_replaces_attention_with_uniform_at_rate_p(pouring_ts):
    ts = TrainSet(pouring_ts / "ts")
    torch.manual_seed(1)
    cfg = tiny().model
    model = build_model(ts.info, cfg, ts.pre.frames)
    B, M, T = 2000, model.M, model.T
    tok = torch.randn(B, M, T, model.D)
    batch = {"history": torch.randint(-1, model.A, (B, ts.pre.history)), "params": torch.zeros(B, len(ts.info.conditioned), dtype=torch.long)}
    with torch.no_grad():
        model.train()
        attn = model.fuse(tok, batch)["attn"]
        uniform = torch.isclose(attn, torch.full_like(attn, 1 / (M * T)), atol=1e-7).all(-1).all(-1)
        assert abs(uniform.float().mean().item() - cfg.blur_p) < 0.04
        assert not torch.isclose(attn[~uniform], torch.full_like(attn[~uniform], 1 / (M * T)), atol=1e-7).all()
        model.eval()
        attn = model.fuse(tok, batch)["attn"]
        assert not torch.isclose(attn, torch.full_like(attn, 1 / (M * T)), atol=1e-7).all(-1).all(-1).any()
    no_blur = build_model(ts.info, tiny(ablate="no_blur").model, ts.pre.frames).train()
    with torch.no_grad():
        attn = no_blur.fuse(tok, batch)["attn"]
    assert not torch.isclose(attn, torch.full_like(attn, 1 / (M * T)), atol=1e-7).all(-1).all(-1).any()


def test_history_dropout_hides_the_history_of_its_share_of_training_samples_only(pouring_ts):
    """A sample whose history is hidden gets the state token of an episode's start (all padding); at inference
    the history is always read."""
    ts = TrainSet(pouring_ts / "ts")
    torch.manual_seed(2)
    cfg = tiny(ablate="no_blur").model
    cfg.history_dropout = 0.3
    model = build_model(ts.info, cfg, ts.pre.frames)
    B = 2000
    tok = torch.randn(B, model.M, model.T, model.D)
    params = torch.zeros(B, len(ts.info.conditioned), dtype=torch.long)
    history = torch.randint(0, model.A, (B, ts.pre.history))
    with torch.no_grad():
        cond = model.cond({"params": params}, B, "cpu")
        model.eval()
        empty = model.state_token(tok, {"history": torch.full_like(history, -1)}, cond)
        given = model.state_token(tok, {"history": history}, cond)
        model.train()
        trained = model.state_token(tok, {"history": history}, cond)
    hidden = torch.isclose(trained, empty, atol=1e-6).all(1)
    assert abs(hidden.float().mean().item() - 0.3) < 0.04
    assert torch.allclose(trained[~hidden], given[~hidden], atol=1e-6)
    assert not torch.isclose(given, empty, atol=1e-6).all(1).any()
    for bad in ({"history_dropout": 1.0}, {"history_dropout": 0.5, "ablate": "no_state"},
                {"history_dropout": 0.5, "method": "mulsa"}):
        c = tiny().model
        for k, v in bad.items():
            setattr(c, k, v)
        with pytest.raises(UserError, match="model.history_dropout"):
            c.check()


def test_residual_gives_the_head_the_state_token_itself(pouring_ts):
    """With the residual the head reads the query (z*: history, newest tokens) beside what it attends to: with the
    attention's values zeroed, the history still moves the logits; without the residual it cannot."""
    ts = TrainSet(pouring_ts / "ts")
    B = 16
    batch = {"params": torch.zeros(B, len(ts.info.conditioned), dtype=torch.long)}
    moved = {}
    for residual in (False, True):
        torch.manual_seed(3)
        cfg = tiny().model
        cfg.residual = residual
        model = build_model(ts.info, cfg, ts.pre.frames).eval()
        tok = torch.randn(B, model.M, model.T, model.D)
        with torch.no_grad():
            model.v.weight.zero_()
            model.v.bias.zero_()
            a = model.fuse(tok, {**batch, "history": torch.full((B, ts.pre.history), -1)})["logits"]
            b = model.fuse(tok, {**batch, "history": torch.randint(0, model.A, (B, ts.pre.history))})["logits"]
        moved[residual] = float((a - b).abs().max())
    assert moved[False] < 1e-6 < 1e-3 < moved[True]
    bad = tiny("mulsa").model
    bad.residual = True
    with pytest.raises(UserError, match="residual"):
        bad.check()


def test_state_window_gives_the_state_token_the_newest_k_frames_only(pouring_ts):
    """state_window K: the state token reads each modality's newest K tokens; an older frame moves it only when
    it is within the window (the paper's 1: the newest alone)."""
    ts = TrainSet(pouring_ts / "ts")
    B = 4
    batch = {"params": torch.zeros(B, len(ts.info.conditioned), dtype=torch.long),
             "history": torch.randint(0, ts.info.num_actions, (B, ts.pre.history))}
    moved = {}
    for window in (1, 2):
        torch.manual_seed(4)
        cfg = tiny().model
        cfg.state_window = window
        model = build_model(ts.info, cfg, ts.pre.frames).eval()
        assert model.T >= 2
        tok = torch.randn(B, model.M, model.T, model.D)
        older = tok.clone()
        older[:, :, -2] += 1.0   # the frame before the newest
        with torch.no_grad():
            cond = model.cond(batch, B, "cpu")
            moved[window] = float((model.state_token(tok, batch, cond) - model.state_token(older, batch, cond))
                                  .abs().max())
    assert moved[1] == 0 < 1e-3 < moved[2]
    for bad in ({"state_window": 0}, {"state_window": 2, "method": "concat"}, {"state_window": 2, "ablate": "no_state"}):
        c = tiny().model
        for k, v in bad.items():
            setattr(c, k, v)
        with pytest.raises(UserError, match="state_window"):
            c.check()


def test_penalty_weights_soft_window():
    S = 3
    # steps 0..39: stage 0 until 20, then stage 1; sample at 10 steps before and 3 after the boundary, and far away
    batch = {"stage": torch.tensor([0, 1, 0, 1]), "stage_prev": torch.tensor([-1, 0, -1, 0]),
             "stage_next": torch.tensor([1, -1, 1, -1]), "since_start": torch.tensor([10, 3, 0, 40]),
             "until_next": torch.tensor([10, 1 << 30, 30, 1 << 30])}
    w = penalty_weights(batch, S, LossConfig(gamma_before=15, gamma_after=5))
    assert w.tolist() == [[0, 0, 1], [0, 0, 1], [0, 1, 1], [1, 0, 1]]
    w = penalty_weights(batch, S, LossConfig(gamma_before=5, gamma_after=2))
    assert w.tolist() == [[0, 1, 1], [1, 0, 1], [0, 1, 1], [1, 0, 1]]


def test_resnet18_loads_a_torchvision_state_dict(tmp_path):
    src = ResNet18(3)
    state = {k: torch.randn_like(v) if v.is_floating_point() else v for k, v in src.state_dict().items()}
    state["fc.weight"], state["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)   # as torchvision ships it
    torch.save(state, tmp_path / "resnet18.pth")
    rgb, audio = ResNet18(3), ResNet18(1)
    rgb.load_torchvision(str(tmp_path / "resnet18.pth"))
    audio.load_torchvision(str(tmp_path / "resnet18.pth"))
    assert torch.equal(rgb.layer3[1].conv2.weight, state["layer3.1.conv2.weight"])
    assert torch.allclose(audio.conv1.weight, state["conv1.weight"].sum(1, keepdim=True))


def test_inference_encoder_folds_batchnorm_and_leaves_the_model_alone():
    from trainer.model import Encoder, InferenceEncoder, ModelConfig
    torch.manual_seed(0)
    enc = Encoder(3, ModelConfig(encoder="resnet18"))
    for m in enc.modules():   # trained-looking statistics, so a wrong fold shows
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5), m.bias.data.uniform_(-0.2, 0.2)
    enc.eval()
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    x = torch.randn(2, 3, 96, 128)
    with torch.no_grad():
        ref = enc(x)
        fp32, bf16 = InferenceEncoder(enc, torch.float32), InferenceEncoder(enc, torch.bfloat16)
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fp32.modules())
        assert torch.allclose(fp32(x), ref, rtol=1e-4, atol=1e-4)
        out = bf16(x)
        assert out.dtype == torch.float32 and (out - ref).norm() / ref.norm() < 0.03
    assert all(torch.equal(before[k], v) for k, v in enc.state_dict().items())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in enc.modules())


def test_fixed_modalities_are_centre_cropped_and_unjittered_in_training(pouring_ts):
    """A sensor's own camera never moves: named in Augment.fixed, its training input equals the test-time input,
    while the other image modalities are still cropped and jittered."""
    ts = TrainSet(pouring_ts / "ts")
    batch = ts.batch(ts.indices("train")[:4])
    test = prepare(batch, ts.info, ts.pre, False)
    aug = Augment(jitter={"rgb": (0.2, 0.02, 0.02), "tactile": (0.0, 0.0, 0.0)}, fixed=("tactile",))
    train = prepare(batch, ts.info, ts.pre, True, aug, torch.Generator().manual_seed(0))
    assert torch.equal(train["tactile"], test["tactile"])
    assert not torch.equal(train["rgb"], test["rgb"])
    moved = prepare(batch, ts.info, ts.pre, True, Augment(), torch.Generator().manual_seed(0))
    assert not torch.equal(moved["tactile"], test["tactile"])


@pytest.mark.parametrize("method", ["msbot", "du"])   # the head is the shared readout's: MS-Bot's and an LSTM's
def test_progress_head_learns_the_steps_until_the_stage_ends(pouring_ts, method):
    """With `progress`, every method also regresses the steps until the stage ends off its action head's hidden
    layer; without it the output has no such entry."""
    from trainer.model import progress_target
    ts = TrainSet(pouring_ts / "ts")
    torch.manual_seed(0)
    cfg = tiny(method).model
    assert "progress" not in build_model(ts.info, cfg, ts.pre.frames)(fixed_batch(ts))
    cfg.progress = True
    model = build_model(ts.info, cfg, ts.pre.frames)
    batch = fixed_batch(ts, 16)
    y, has_next = progress_target(batch, LossConfig().progress_cap)
    assert has_next.any() and y[has_next].std() > 0.05                 # the batch spans stages and their ends

    def err():
        model.eval()
        with torch.no_grad():
            return float((model(batch)["progress"] - y).abs()[has_next].mean())
    first = err()
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    late = []   # at lr 5e-3 the eval-mode error swings from step to step (BatchNorm's running statistics lag)
    for i in range(200):
        model.train()
        loss, parts = loss_fn(model(batch), batch, LossConfig(progress_weight=1.0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= 149 and (i + 1) % 10 == 0:
            late.append(err())
    assert "progress" in parts and np.median(late) < 0.5 * first, (first, late)


def test_config_override_sets_none_and_refuses_unknown_fields():
    """make_config skips None (the CLI's unset options); override() sets it, and a misspelt field is an error
    naming it rather than a silent no-op (bench/variants.py's train.stage_samples=null once kept the default)."""
    from trainer.config import make_config, override
    cfg = make_config("msbot", None, "small", train__stage_samples=512)
    assert make_config("msbot", None, "small", train__stage_samples=None).train.stage_samples is None
    override(cfg, "train.stage_samples", None)
    assert cfg.train.stage_samples is None
    override(cfg, "model.blur_p", 0.25)
    assert cfg.model.blur_p == 0.25
    for bad in ("train.stage_smples", "bogus.epochs", "train", "to_dict.x"):
        with pytest.raises(UserError, match=f"no config field '{bad}'"):
            override(cfg, bad, 1)
    with pytest.raises(UserError, match="model.dimm"):
        make_config("msbot", None, "small", model__dimm=8)
