"""`msbot eval RUN`: closed-loop evaluation of a trained run in the simulator (trainer/evaluate.py)."""
from __future__ import annotations

# EvalConfig's fields that `msbot eval --set` takes beside the decoding's (the others have options of their own)
SETTABLE = ("max_seconds", "precision", "history_keep")


def register(sub):
    from .evaluate import DECODING, decoding_names
    p = sub.add_parser(
        "eval", help="evaluate a trained run in closed loop in the simulator (scores, attention)",
        description="Evaluate a trained run in closed loop in the simulator. How the policy picks each action from "
                    "its logits is a decoding preset or file (--decoding); results.json records it.",
        epilog=f"--set takes the decoding's fields ({', '.join(DECODING)}) and {', '.join(SETTABLE)}, e.g. "
               "--set temperature=1 --set 'stage_temperature={aligning = 0}' --set max_seconds=30 "
               "--set precision=fp32 --set history_keep=0 (MS-Bot reads only its last K actions: does it act by "
               "repeating its own moves?). docs/training.md says what each does.")
    p.add_argument("run", help="run directory written by 'msbot train'")
    p.add_argument("--decoding", default="argmax", metavar="NAME|FILE",
                   help=f"how the policy acts: a preset, {' | '.join(decoding_names())} (argmax: the paper's, the "
                        "default; table: the paper table's, per task and method), or a TOML file of the "
                        "decoding fields (trainer/configs/decoding/*.toml show the form)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=VALUE",
                   help="one field over the decoding or the evaluation's defaults, repeatable (see below)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per setting of the task parameters (default 10)")
    p.add_argument("--seed", type=int, default=10_000,
                   help="seed of each setting's first episode, then +1 (default 10000, away from demonstrations)")
    p.add_argument("--params", nargs="+", action="extend", default=[], metavar="K=V",
                   help="task parameters to hold (default: every allowed value of each, one setting per combination)")
    p.add_argument("--test-range", action="store_true",
                   help="the test distribution of initial conditions, the spec's [test_sim] table (pouring: target "
                        "0-6 cm off, demonstrations 0-3 cm)")
    p.add_argument("--distractor", choices=["color", "clutter"], help="visual distractor in the scene")
    p.add_argument("--sim", nargs="+", action="extend", default=[], metavar="K=V",
                   help="simulator parameters (JSON values), over those the demonstrations were recorded with")
    p.add_argument("--checkpoint", choices=["best", "last"], default="best", help="weights to load (default best)")
    p.add_argument("--name", help="results go to RUN/eval/NAME (default: from the options, e.g. 'default')")
    p.add_argument("--device", default="cpu", help="cpu | cuda (default cpu)")
    p.set_defaults(func=cmd_eval)


def run_identity(run) -> tuple[str, str]:
    """(task, method) of a run directory, from its config.json: what a decoding file's tables are chosen by."""
    import json
    from pathlib import Path

    from collector import UserError
    cj = Path(run) / "config.json"
    if not cj.is_file():
        raise UserError(f"{run}: not a training run (no config.json)")
    d = json.loads(cj.read_text())
    return d.get("task", ""), d["model"]["method"]


def eval_config(args):
    """The EvalConfig of `msbot eval`'s options: the decoding, then each --set."""
    import json

    from collector.cli.parsing import parse_params

    from .config import assign, split_set
    from .evaluate import DECODING, EvalConfig, read_decoding
    task, method = run_identity(args.run)
    decoding, source = read_decoding(args.decoding, task, method)
    sim = {}
    for k, v in parse_params(args.sim, "--sim").items():
        try:
            sim[k] = json.loads(v)
        except json.JSONDecodeError:
            sim[k] = v   # a bare word, e.g. --sim distractor=clutter
    cfg = EvalConfig(episodes=args.episodes, seed=args.seed, params=parse_params(args.params, "--params"),
                     distractor=args.distractor, test_range=args.test_range, sim_params=sim, name=args.name,
                     checkpoint=args.checkpoint, device=args.device, **decoding)
    changed = []
    for text in args.sets:
        key, value = split_set(text, "FIELD=VALUE")
        assign(cfg, key, value, f"--set {text}", allowed=DECODING + SETTABLE)
        if key.partition(".")[0] in DECODING:
            changed.append(text)
    cfg.decoding = source + "".join(f" --set {t}" for t in changed)
    return cfg


def cmd_eval(args):
    from .evaluate import evaluate
    r = evaluate(args.run, eval_config(args))
    for s in r["settings"]:
        setting = ", ".join(f"{k}={v}" for k, v in s["parameters"].items()) or "(one setting)"
        scores = ", ".join(f"{k} {v['mean']:.2f} ± {v['std']:.2f}" for k, v in s["scores"].items())
        print(f"{setting}: {scores}")
    o = r["overall"]
    if "success_rate" in o:
        print(f"success {o['successes']}/{o['episodes']} ({100 * o['success_rate']:.0f}%)")
    print(f"decoding: {r['decoding']['source']}")
    print(f"results: {r['run']}/eval/{r['name']}/results.json  |  episodes + analysis: msbot view {r['dataset']}")
    return 0
