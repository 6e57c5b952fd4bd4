"""`msbot eval RUN`: closed-loop evaluation of a trained run in the simulator (trainer/evaluate.py)."""
from __future__ import annotations


def register(sub):
    p = sub.add_parser("eval", help="evaluate a trained run in closed loop in the simulator (scores, attention)")
    p.add_argument("run", help="run directory written by 'msbot train'")
    p.add_argument("--episodes", type=int, default=10, help="episodes per setting of the task parameters (default 10)")
    p.add_argument("--distractor", choices=["color", "clutter"], help="visual distractor in the scene")
    p.add_argument("--seed", type=int, default=10_000,
                   help="seed of each setting's first episode, then +1 (default 10000, away from demonstrations)")
    p.add_argument("--params", nargs="+", action="extend", default=[], metavar="K=V",
                   help="task parameters to hold (default: every allowed value of each, one setting per combination)")
    p.add_argument("--test-range", action="store_true",
                   help="the test distribution of initial conditions, the spec's [test_sim] table (pouring: target "
                        "0-6 cm off, demonstrations 0-3 cm)")
    p.add_argument("--sim", nargs="+", action="extend", default=[], metavar="K=V",
                   help="simulator parameters (JSON values), over those the demonstrations were recorded with")
    p.add_argument("--max-seconds", type=float, help="time limit per episode (default 1.5 x the longest demo)")
    p.add_argument("--name", help="results go to RUN/eval/NAME (default: from the options, e.g. 'default')")
    p.add_argument("--checkpoint", choices=["best", "last"], default="best", help="weights to load (default best)")
    p.add_argument("--device", default="cpu", help="cpu | cuda (default cpu)")
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                   help="encoders' arithmetic in the control loop (default auto: bf16 where the CPU/GPU has it)")
    p.add_argument("--history-keep", type=int, metavar="K",
                   help="MS-Bot reads only its last K actions, the older as padding (0: none): does the policy act "
                        "by repeating its own moves? (default: the whole history, as trained)")
    add_decoding_args(p)
    p.set_defaults(func=cmd_eval)


def add_decoding_args(p, prefix: str = "", what: str = "act"):
    """How a policy picks its action from the logits (EvalConfig's decoding fields): `msbot eval`'s options, and
    `msbot train --rollout-...` for the rollouts that choose best.pt."""
    p.add_argument(f"--{prefix}temperature", type=float, default=0.0, metavar="T",
                   help=f"{what} by drawing from softmax(logits / T), seeded per episode, instead of the most likely "
                        "action (default 0: argmax, as the paper)")
    p.add_argument(f"--{prefix}stage-temperature", default="", metavar="STAGE=T,...",
                   help="per stage the decision is taken in (the spec's rules on the actions so far), a temperature "
                        f"replacing --{prefix}temperature there, e.g. aligning=0: aim by argmax, draw the rest")
    p.add_argument(f"--{prefix}stage-prior", default="", metavar="STAGE=TAU,...",
                   help=f"per stage the decision is taken in, a prior correction replacing --{prefix}prior-correction "
                        "there, e.g. aligning=0: aim on the logits as trained, correct the rest")
    p.add_argument(f"--{prefix}prior-correction", type=float, default=0.0, metavar="TAU",
                   help=f"{what} on logits - TAU * log(loss-weighted / demonstrated action frequency): takes the "
                        "onset and stop weights' share back out (default 0: the logits as trained)")
    p.add_argument(f"--{prefix}prior-by", default="all", metavar="all|stage",
                   help="those frequencies over every training sample (all, the default), or per stage the "
                        "decision is taken in (stage: the stage the spec's rules give the actions taken so far)")


def decoding_from_args(args, prefix: str = "") -> dict:
    """The options of add_decoding_args as EvalConfig fields."""
    from collector import UserError

    from .evaluate import parse_per_stage

    def get(name):
        return getattr(args, prefix.replace("-", "_") + name)

    def numbers(name):
        option = f"--{prefix}{name.replace('_', '-')}"
        out = {}
        for stage, value in parse_per_stage(get(name), option).items():
            try:
                out[stage] = float(value)
            except ValueError:
                raise UserError(f"{option} {stage}={value!r}: not a number") from None
        return out
    return {"temperature": get("temperature"), "prior_correction": get("prior_correction"),
            "prior_by": get("prior_by"), "stage_temperature": numbers("stage_temperature"),
            "stage_prior": numbers("stage_prior")}


def cmd_eval(args):
    import json

    from collector import UserError
    from collector.cli.parsing import parse_params

    from .evaluate import EvalConfig, evaluate
    if args.max_seconds is not None and args.max_seconds <= 0:
        raise UserError("--max-seconds must be positive")
    sim = {}
    for k, v in parse_params(args.sim).items():
        try:
            sim[k] = json.loads(v)
        except json.JSONDecodeError:
            sim[k] = v   # a bare word, e.g. --sim distractor=clutter
    cfg = EvalConfig(episodes=args.episodes, seed=args.seed, params=parse_params(args.params),
                     distractor=args.distractor, test_range=args.test_range, sim_params=sim,
                     max_seconds=args.max_seconds, name=args.name, checkpoint=args.checkpoint, device=args.device,
                     precision=args.precision, history_keep=args.history_keep, **decoding_from_args(args))
    r = evaluate(args.run, cfg)
    for s in r["settings"]:
        setting = ", ".join(f"{k}={v}" for k, v in s["parameters"].items()) or "(one setting)"
        scores = ", ".join(f"{k} {v['mean']:.2f} ± {v['std']:.2f}" for k, v in s["scores"].items())
        print(f"{setting}: {scores}")
    o = r["overall"]
    if "success_rate" in o:
        print(f"success {o['successes']}/{o['episodes']} ({100 * o['success_rate']:.0f}%)")
    print(f"results: {r['run']}/eval/{r['name']}/results.json  |  episodes + analysis: msbot view {r['dataset']}")
    return 0
