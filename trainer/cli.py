"""The `msbot` subcommands of the trainer package: `trainset build`, `train` (and `eval`, in trainer/evaluate.py)."""
from __future__ import annotations

import json


def register(sub):
    """Add this package's subcommands to the msbot parser."""
    from collector.format.curation import add_curation_args

    from .cli_eval import add_decoding_args
    p = sub.add_parser("trainset", help="build a preprocessed, memory-mapped training set from curated episodes")
    tsub = p.add_subparsers(dest="trainset_action", required=True, metavar="ACTION")
    q = tsub.add_parser("build", help="preprocess the selected episodes once (images, log-mel audio, history)")
    q.add_argument("dataset", help="dataset directory")
    q.add_argument("out", help="training set directory to create (built in OUT.tmp, then renamed)")
    add_curation_args(q)
    q.add_argument("--audio", default="window", metavar="MODE",
                   help="window: six 0.5 s pieces of the last 3 s (paper, default) | anchored: the 0.5 s before each "
                        "frame's step, so streaming inference encodes one new piece per step")
    q.add_argument("--frames", type=int, metavar="T",
                   help="frames per modality in one observation, over the last 3 s (default: the task spec's "
                        "frames, else the paper's 6)")
    q.set_defaults(func=cmd_trainset_build)

    p = sub.add_parser("train", help="train MS-Bot, a baseline or an ablation on a training set")
    p.add_argument("trainset", help="directory written by 'msbot trainset build'")
    p.add_argument("out", help="run directory (config.json, checkpoint.pt, best.pt, metrics.jsonl)")
    p.add_argument("--method", default="msbot", help="msbot | concat | du | mulsa (default msbot)")
    p.add_argument("--ablate", help="MS-Bot ablation, each removing one more: no_blur | no_stage | no_state")
    p.add_argument("--config", default="small",
                   help="small (small CNN, CPU dry run) | paper (ResNet-18, 75 epochs) (default small)")
    p.add_argument("--epochs", type=int, help="number of epochs (default: the configuration's)")
    p.add_argument("--batch-size", type=int, help="samples per batch (default 32)")
    p.add_argument("--lr", type=float, help="Adam learning rate (default 1e-4)")
    p.add_argument("--gate-lambda", type=float, help="weight of the gate penalty λ (default 5)")
    p.add_argument("--gamma-before", type=int, help="soft window before a stage boundary, steps (default 15)")
    p.add_argument("--gamma-after", type=int, help="soft window after a stage boundary, steps (default 15; code: 5)")
    p.add_argument("--onset-weight", type=float,
                   help="loss weight of the samples that begin a stage, the rare stage-ending decisions "
                        "(default 1; small config 10)")
    p.add_argument("--balance", type=float, help="draw samples with probability ~ frequency(action)^-BALANCE "
                                                 "(default 0: uniform; small config 0.5)")
    p.add_argument("--balance-by", help="what balanced sampling evens out: action (default) | stage_action (each "
                                        "action within each stage, e.g. pouring's one-step nudges while holding)")
    p.add_argument("--logit-adjust", type=float, help="tau of logit-adjusted cross-entropy (default 0: off)")
    p.add_argument("--stop-weight", type=float, help="loss weight of the samples at which a move ends a run of "
                                                     "another move, e.g. the peg's x run ending over the hole "
                                                     "(default 1)")
    p.add_argument("--history-dropout", type=float,
                   help="MS-Bot: share of training samples whose action history is hidden, so the policy cannot "
                        "act by repeating its last moves (default 0; peg, in the paper table: see docs/training.md)")
    p.add_argument("--residual", action="store_true", default=None,
                   help="MS-Bot: the head reads the attention's query (state token: history and newest tokens) "
                        "beside the attended tokens, as a transformer block's residual (not in the paper)")
    p.add_argument("--progress", type=float, metavar="WEIGHT",
                   help="add a head that regresses the steps until the stage ends, with this loss weight, e.g. 1: "
                        "a dense target for the rare stage-ending decision (default: off)")
    p.add_argument("--ema", type=float, metavar="DECAY",
                   help="validate, choose best.pt and act with an exponential moving average of the weights, "
                        "updated every batch with this decay, e.g. 0.995 (default 0: off)")
    p.add_argument("--fixed-view", metavar="MODALITIES",
                   help="camera modalities (image or depth) trained without random crop or colour jitter, "
                        "comma-separated: a camera that never moves relative to what it measures, e.g. tactile "
                        "(its markers' position is the signal) or a fixed depth camera; default: the task spec's "
                        "fixed_cameras; none: every camera cropped")
    p.add_argument("--select", help="best.pt by onset (validation onset error of the stage-ending actions, "
                                    "default) | decisions (onset plus stop error) | acc (validation accuracy) | "
                                    "rollout (the closed-loop rollouts' error, or success rate; needs --rollouts)")
    p.add_argument("--rollouts", type=int, metavar="N",
                   help="after every epoch past the warm-up, run the policy for N episodes per task setting in the "
                        "simulator (the same episodes each epoch, kept in OUT/rollouts/) and log their scores "
                        "(default 0: none)")
    add_decoding_args(p, "rollout-", "the rollouts act")   # best.pt chosen by the decoding it is evaluated with
    p.add_argument("--stage-samples", type=int, metavar="N",
                   help="MS-Bot's stage tokens: the mean state token over at most N training samples a stage "
                        "(default: all)")
    p.add_argument("--precision", help="training arithmetic: auto (bf16 autocast where native, default) | fp32 | bf16")
    p.add_argument("--pretrained", help="torchvision ResNet-18 state-dict file to start the encoders from")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (default cpu); torchrun for several GPUs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, help="torch CPU threads (default: every core available)")
    p.add_argument("--max-batches", type=int, help="batches per epoch at most (quick dry runs)")
    p.add_argument("--resume", action="store_true", help="continue the run in OUT from its last checkpoint")
    p.set_defaults(func=cmd_train)


def cmd_trainset_build(args):
    from collector.format.curation import curation

    from .trainset import BuildOptions, Preprocess, build
    c = curation(args)
    opts = BuildOptions(split=c["split"] or (1, 0), only_accepted=c["only_accepted"], labels=c["prefer"],
                        task=c["task"], seed=c["seed"], pre=Preprocess(audio_mode=args.audio), frames=args.frames)
    m = build(args.dataset, args.out, opts)
    print(f"{args.out}: {m['samples']} samples from {len(m['episodes'])} {m['task']} episodes "
          f"(train {m['counts']['train']}, val {m['counts']['val']})")
    return 0


def _not_a_dataset(path: str):
    """A dataset given where a training set belongs: refused in one line (a task of continuous actions by why it
    cannot train at all)."""
    from pathlib import Path

    from collector import Dataset, UserError

    from .trainset import check_trainable
    if (Path(path) / "catalog.sqlite").is_file() and not (Path(path) / "manifest.json").exists():
        with Dataset(path) as ds:
            check_trainable(ds)
        raise UserError(f"{path}: a dataset, not a training set; build one first with "
                        f"'msbot trainset build {path} OUT'")


def cmd_train(args):
    from collector import UserError
    for name in ("epochs", "batch_size", "threads", "max_batches"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise UserError(f"--{name.replace('_', '-')} {v}: must be at least 1")
    if args.lr is not None and args.lr <= 0:
        raise UserError(f"--lr {args.lr}: must be positive")
    for name in ("onset_weight", "balance", "logit_adjust", "progress"):
        v = getattr(args, name)
        if v is not None and v < 0:
            raise UserError(f"--{name.replace('_', '-')} {v}: must not be negative")
    if args.pretrained:
        from pathlib import Path
        if not Path(args.pretrained).is_file():
            raise UserError(f"--pretrained {args.pretrained}: no such file")
    _not_a_dataset(args.trainset)   # before torch loads: a mistake is answered at once

    from .cli_eval import decoding_from_args
    from .config import make_config
    from .evaluate import EvalConfig
    from .train import train
    cfg = make_config(args.method, args.ablate, args.config, train__epochs=args.epochs,
                      train__batch_size=args.batch_size, train__lr=args.lr, train__device=args.device,
                      train__seed=args.seed, train__threads=args.threads, train__max_batches=args.max_batches,
                      loss__gate_lambda=args.gate_lambda, loss__gamma_before=args.gamma_before,
                      loss__gamma_after=args.gamma_after, model__pretrained=args.pretrained,
                      loss__onset_weight=args.onset_weight, loss__logit_adjust=args.logit_adjust,
                      loss__stop_weight=args.stop_weight, model__history_dropout=args.history_dropout,
                      train__ema=args.ema, model__residual=args.residual,
                      model__progress=None if args.progress is None else args.progress > 0,
                      loss__progress_weight=args.progress,
                      train__balance=args.balance, train__select=args.select, train__precision=args.precision,
                      train__rollouts=args.rollouts, train__balance_by=args.balance_by,
                      train__stage_samples=args.stage_samples)
    decoding = decoding_from_args(args, "rollout-")
    argmax = EvalConfig()   # only what differs from it, so config.json says what was set
    cfg.train.rollout_decoding = {k: v for k, v in decoding.items() if v != getattr(argmax, k)}
    if args.fixed_view:
        cfg.augment.fix(m.strip() for m in args.fixed_view.split(",") if m.strip() not in ("", "none"))
    m = train(args.trainset, args.out, cfg, resume=args.resume)
    print(json.dumps(m))
    return 0
