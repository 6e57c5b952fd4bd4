"""The `msbot` subcommands of the trainer package: `trainset build`, `train` (and `eval`, in trainer/evaluate.py)."""
from __future__ import annotations

import json


def register(sub):
    """Add this package's subcommands to the msbot parser."""
    from collector.format.curation import add_curation_args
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

    from .config import preset_names
    p = sub.add_parser(
        "train", help="train MS-Bot, a baseline or an ablation on a training set",
        description="Train MS-Bot, a baseline or an ablation on a training set. Everything but the options below "
                    "is a field of the configuration: a preset or file (--config), with single fields changed by "
                    "--set; --print-config shows every field and its value.",
        epilog="Examples: --set train.rollouts=2 --set train.select=rollout (best.pt by closed-loop rollouts); "
               "--set loss.onset_weight=3; --set 'augment.fixed=[\"tactile\"]' (trained without crop or jitter); "
               "--set 'train.rollout_decoding={temperature = 1.0}'; --set model.ablate=none. A run's "
               "OUT/config.json given to --config repeats it. docs/training.md says what the fields do; "
               "docs/policy-log.md maps the options of earlier versions to their fields.")
    p.add_argument("trainset", nargs="?", help="directory written by 'msbot trainset build'")
    p.add_argument("out", nargs="?", help="run directory (config.json, checkpoint.pt, best.pt, metrics.jsonl)")
    p.add_argument("--method", help="msbot | concat | du | mulsa (default: the configuration's, msbot)")
    p.add_argument("--ablate", help="MS-Bot ablation, each removing one more: no_blur | no_stage | no_state")
    p.add_argument("--config", default="small", metavar="NAME|FILE",
                   help=f"a preset ({' | '.join(preset_names())}; default small, a CPU stand-in; paper: ResNet-18, "
                        "75 epochs), a TOML file of the same form (trainer/configs/), or a run's config.json (or "
                        "its directory) to repeat that run")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="one field over the configuration, repeatable: a TOML value (3, 5e-4, true, "
                        "\"stage\", [1, 2], {a = 1}) or a bare word; none unsets; a field that does not exist, or "
                        "a value of another type, stops with one line")
    p.add_argument("--print-config", action="store_true",
                   help="print the effective configuration as TOML, every field, and train nothing (no TRAINSET, "
                        "OUT needed); --config reads it back")
    p.add_argument("--epochs", type=int, help="number of epochs (default: the configuration's)")
    p.add_argument("--seed", type=int, help="training seed (default: the configuration's, 0)")
    p.add_argument("--device", help="cpu | cuda | cuda:N (default: the configuration's, cpu); torchrun for several "
                                    "GPUs")
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"],
                   help="training arithmetic (default: the configuration's, auto: bf16 autocast where native)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: every core available)")
    p.add_argument("--pretrained", metavar="FILE", help="torchvision ResNet-18 state-dict file to start the "
                                                        "encoders from")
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
    for name in ("epochs", "threads"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise UserError(f"--{name} {v}: must be at least 1")
    if args.pretrained:
        from pathlib import Path
        if not Path(args.pretrained).is_file():
            raise UserError(f"--pretrained {args.pretrained}: no such file")
    if not args.print_config:
        if not (args.trainset and args.out):
            raise UserError("msbot train needs TRAINSET and OUT (or --print-config)")
        _not_a_dataset(args.trainset)   # before torch loads: a mistake is answered at once

    from .config import make_config, to_toml
    from .train import train
    options = {"epochs": args.epochs, "seed": args.seed, "device": args.device, "precision": args.precision,
               "threads": args.threads}
    cfg = make_config(args.method, args.ablate, args.config, args.sets, model__pretrained=args.pretrained,
                      **{f"train__{k}": v for k, v in options.items()})
    if args.print_config:
        import shlex
        given = [f"--{k} {shlex.quote(str(v))}" for k, v in (("method", args.method), ("ablate", args.ablate),
                                                             *options.items(), ("pretrained", args.pretrained))
                 if v is not None]
        command = " ".join(["msbot train --print-config --config", shlex.quote(args.config), *given,
                            *(f"--set {shlex.quote(t)}" for t in args.sets)])
        print(to_toml(cfg, f"{command}\n"
                           "Every field of that configuration; `msbot train TRAINSET OUT --config THIS.toml` trains "
                           "it.\nA field written '# name = none' is unset (augment.fixed: the task spec's "
                           "fixed_cameras)."), end="")
        return 0
    m = train(args.trainset, args.out, cfg, resume=args.resume)
    print(json.dumps(m))
    return 0
