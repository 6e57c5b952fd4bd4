"""What a training run is: its configuration (TrainConfig, RunConfig, the presets) and, once trained, its directory
read back (load_run). trainer/train.py trains; trainer/infer.py and trainer/evaluate.py read runs through this
module, so the training loop may call the closed loop (its rollouts) without an import cycle."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch

from collector import UserError

from .model import Augment, LossConfig, ModelConfig, build_model

@dataclass
class TrainConfig:
    epochs: int = 75
    batch_size: int = 32
    lr: float = 1e-4
    lr_step: int = 2              # epochs between learning-rate decays (paper; the code used 3)
    lr_gamma: float = 0.9
    warmup_epochs: int = 1        # then the stage tokens are set to the per-stage mean state token
    stage_samples: int | None = None  # that mean over at most this many training samples per stage, evenly spread
    #   (None: all). 512 is within ~1 % of the full mean and 6x quicker, but pouring MS-Bot seed 1 erred 13.34 g
    #   with it against 7.70 g with all (docs/training.md, the deviations table: "stage tokens")
    seed: int = 0
    device: str = "cpu"
    threads: int = 0              # torch CPU threads; 0: all cores this process may use
    precision: str = "auto"       # autocast: auto (bf16 where native: CUDA, AVX512-BF16/AMX CPUs) | fp32 | bf16
    max_batches: int | None = None   # per epoch (dry runs, tests)
    eval_batch_size: int = 64
    val_episodes: int | None = None   # validate on this many validation episodes, evenly spread (None: all)
    select: str = "onset"         # best.pt by: onset (validation onset error, lower) | decisions (onset + stop
    #   error, lower) | acc (validation accuracy) | rollout (the closed-loop rollouts' score, needs rollouts)
    rollouts: int = 0             # closed-loop episodes per task setting in the simulator after every epoch past the
    #   warm-up (and after the last), with seeds of their own (ROLLOUT_SEED): the task done, not the next action
    #   guessed, as diffusion_policy scores its checkpoints; their scores go to metrics.jsonl as rollout_*
    rollout_seconds: float | None = None   # a rollout's time limit (None: msbot eval's, 1.5 x the longest demo)
    # how the rollouts act, as EvalConfig's fields of that name (temperature, prior_correction, prior_by,
    #   stage_temperature, stage_prior; empty: argmax, as the paper acts): a checkpoint is chosen by the decoding
    #   it will be evaluated with, since one that never tilts back by argmax may pour to the gram when drawn
    rollout_decoding: dict = field(default_factory=dict)
    balance: float = 0.0          # draw samples with probability ~ frequency(action)^-balance (0: uniform
    #   shuffling; 1: every action equally often); the rare stage-ending actions are otherwise a few per batch
    balance_by: str = "action"    # the classes balanced sampling evens out: action | stage_action
    ema: float = 0.0              # decay of an exponential moving average of the weights, updated every batch;
    #   validation, best.pt and inference use the average (0: off, the last weights)


@dataclass
class RunConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    augment: Augment = field(default_factory=Augment)

    def to_dict(self) -> dict:
        return {"model": asdict(self.model), "train": asdict(self.train), "loss": asdict(self.loss),
                "augment": asdict(self.augment)}

    @classmethod
    def from_dict(cls, d: dict) -> "RunConfig":
        def make(kind, values):
            names = {f.name for f in fields(kind)}
            return kind(**{k: tuple(v) if isinstance(v, list) and k != "jitter" else v
                           for k, v in values.items() if k in names})
        aug = d.get("augment", {})
        return cls(make(ModelConfig, d["model"]), make(TrainConfig, d["train"]), make(LossConfig, d["loss"]),
                   Augment({k: tuple(v) for k, v in aug.get("jitter", {}).items()},
                           tuple(aug.get("default", Augment().default)), tuple(aug.get("fixed") or ())))


PRESETS = {
    # paper: ResNet-18 encoders, 75 epochs (a GPU job)
    "paper": {"model": {"encoder": "resnet18"}, "train": {"epochs": 75}},
    # small: a small CNN with keypoints at half resolution, a few epochs, a faster learning rate and the rare
    # stage-ending decisions weighted and sampled more often: a CPU stand-in (docs/training.md, "Where this deviates
    # from the paper")
    "small": {"model": {"encoder": "small", "downsample": 2, "keypoints": True},
              "train": {"epochs": 8, "lr": 5e-4, "balance": 0.5}, "loss": {"onset_weight": 10.0}},
}


def make_config(method="msbot", ablate=None, preset="small", **overrides) -> RunConfig:
    """A preset with overrides given as section__field=value, e.g. train__epochs=3, model__dim=32."""
    if preset not in PRESETS:
        raise UserError(f"--config {preset!r}: choose one of {', '.join(PRESETS)}")
    cfg = RunConfig(ModelConfig(method=method, ablate=ablate))
    for section, values in PRESETS[preset].items():
        for k, v in values.items():
            setattr(getattr(cfg, section), k, v)
    for key, v in overrides.items():
        if v is not None:   # None: an option left unset (the CLI's defaults); to set a field to None use override()
            override(cfg, key.replace("__", "."), v)
    cfg.model.check()
    return cfg


def override(cfg: RunConfig, key: str, value):
    """Set one field named section.field, None included; a name that is not a field is an error, not a no-op."""
    section, _, name = key.partition(".")
    part = getattr(cfg, section, None) if section in {f.name for f in fields(RunConfig)} else None
    if part is None or name not in {f.name for f in fields(part)}:
        raise UserError(f"config field {key!r} does not exist (sections: {', '.join(f.name for f in fields(cfg))})")
    setattr(part, name, value)


def check_device(device: str):
    if device == "cpu":
        return
    if not device.startswith("cuda"):
        raise UserError(f"--device {device!r}: choose cpu or cuda")
    if not torch.cuda.is_available():
        raise UserError(f"--device {device}: no CUDA device is available here")


def load_run(run: str | Path, which: str = "best", device: str = "cpu"):
    """(model in eval mode, RunConfig, config.json dict) of a run directory."""
    from .trainset import Preprocess, TaskInfo
    run = Path(run)
    cj = run / "config.json"
    if not cj.exists():
        raise UserError(f"{run}: not a training run (no config.json)")
    d = json.loads(cj.read_text())
    cfg = RunConfig.from_dict(d)
    cfg.model.pretrained = None   # the weights come from the checkpoint
    info = TaskInfo(**d["info"])
    pre = Preprocess(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["preprocess"].items()})
    path = run / ("best.pt" if which == "best" and (run / "best.pt").exists() else "checkpoint.pt")
    if not path.exists():
        raise UserError(f"{run}: has no checkpoint yet")
    model = build_model(info, cfg.model, pre.frames)
    try:
        saved = torch.load(path, map_location="cpu", weights_only=False)
        model.load_state_dict(saved["ema"]["model"] if "ema" in saved else saved["model"])   # the policy's weights
    except RuntimeError as e:   # a checkpoint from another version of the model (torch's last line: which parameter)
        raise UserError(f"{path}: does not fit this version's {cfg.model.method} model "
                        f"({str(e).strip().splitlines()[-1].strip()})") from None
    return model.to(device).eval(), cfg, d, info, pre
