"""Training options side by side, in closed loop: what each one makes MS-Bot do, not only how well it scores.

    python bench/variants.py --task pouring|peg_insertion [--out DIR] [--episodes N] [--quick] [VARIANT ...]

Uses bench/paper_table.py's data for the task (collect, label, build into DIR, skipped where they exist), trains
MS-Bot small (or the method a variant names) once per variant with one torch thread, two variants side by side, and
evaluates each in distribution (the episodes of bench/paper_table.py for the variant's seed). Prints per variant its
scores and, per episode, the score and the action sequence run-length compressed ("x-x15 phi-x82 holdx20 phi+x5"),
which shows whether a pour tilts back too early or never, or whether a peg cycles over the hole.

A variant is NAME:key=value,... over the paper table's run of the task: its configuration
(trainer/configs/paper-table-TASK.toml) and its decoding (`msbot eval --decoding table`, the method's). Keys:
method (msbot, concat, du, mulsa), ablate (no_blur, no_stage, no_state), seed, precision (fp32 or bf16, of the
training and of the evaluation both, where auto picks by the machine), and any config field as
section.field, as `msbot train --set` takes it (model.downsample=1, model.blur_p=0.5, train.stage_samples=null;
train.rollouts=2,train.select=rollout: best.pt by closed-loop rollouts after every epoch, which act as the
variant's evaluation does; a field that does not exist, or a value of another type, stops the run before it
trains), with the shorthands epochs, batches, balance, onset (loss.onset_weight) and fixed (a modality trained
without crop or jitter, as tactile or tactile+depth: augment.fixed). Evaluation only (a variant already trained is
only evaluated again): temperature (draw each action from softmax(logits / T)), prior and prior_by
(prior_correction, prior_by), stage_temperature and stage_prior (per stage, as aligning:0+holding_still:0.5), each
the table's for the method unless given, and eval_seed (evaluate on other episodes than the table's, e.g. to choose
T). Target: the paper table's for MS-Bot, in distribution (pouring error <= 5 g over the four settings; peg
insertion >= 80 %), printed beside each variant's figure, and for variants named alike but for a trailing number
(the seeds of one setting, f0 f1 f2) over the group too. Each variant's result comes with the two commands that repeat it (`msbot train ... --config ... --set ...`,
`msbot eval ... --decoding table --set ...`). Default variants: pouring, the table's setting, without its history
dropout, without its progress head, and without its weighting (balance 0, onset weight 1); peg, the table's setting
and no_state.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import paper_table as pt  # noqa: E402
from collector import UserError  # noqa: E402

DEFAULT = {
    "pouring": ["table", "no-dropout:model.history_dropout=0", "no-progress:model.progress=false",
                "unweighted:balance=0,onset=1"],
    "peg_insertion": ["table", "no_state:ablate=no_state"],
}
EPISODES = {"pouring": 3, "peg_insertion": 10}   # per setting (pouring has four settings, ~10 s an episode)


def parse(variant: str) -> tuple[str, dict]:
    name, _, rest = variant.partition(":")
    return name, dict(kv.split("=", 1) for kv in rest.split(",") if kv)


def configure(task: str, variant: str, quick: bool):
    """(name, RunConfig, how it is evaluated) of a variant: a bad key is a UserError before anything trains. The
    variant is its task's paper-table configuration with `msbot train --set`s and the table's decoding with
    `msbot eval --set`s, so commands() can print the two commands that repeat it."""
    from trainer.config import make_config, toml_value
    from trainer.evaluate import parse_per_stage, per_stage
    name, o = parse(variant)
    plan = pt.Plan.quick() if quick else pt.Plan()
    seed = int(o.pop("seed", 0))
    method, ablate = o.pop("method", "msbot"), o.pop("ablate", None)
    sets = list(plan.sets)
    # the arithmetic of training and of acting together, as --precision auto picks both on one machine
    precision = o.pop("precision", None)
    if precision is not None:
        sets.append(f"train.precision={precision}")
    for key, where in (("epochs", "train.epochs"), ("batches", "train.max_batches"), ("balance", "train.balance"),
                       ("onset", "loss.onset_weight")):   # shorthands
        if key in o:
            v = o.pop(key)
            sets.append(f"{where}={min(int(v), 2) if quick and key == 'epochs' else v}")
    if "fixed" in o:   # trained without crop or jitter, as "tactile" or "tactile+depth"
        sets.append(f"augment.fixed={toml_value(o.pop('fixed').split('+'))}")
    # evaluation only: how the policy acts, the table's decoding for the method unless the variant says otherwise
    table = plan.decoding_of(task, method)
    decode = dict(table)
    decode["temperature"] = float(o.pop("temperature", decode["temperature"]))   # draw from softmax(logits / T)
    decode["prior_correction"] = float(o.pop("prior", decode["prior_correction"]))
    decode["prior_by"] = o.pop("prior_by", decode["prior_by"])                   # all | stage
    for key in ("stage_temperature", "stage_prior"):   # per stage, as "aligning:0+holding_still:0.5"
        if key in o:
            decode[key] = parse_per_stage(o.pop(key), key)
        per_stage(pt.load_task(task), decode[key], key)   # a stage the task lacks, or no number: not after training
        decode[key] = {k: float(v) for k, v in decode[key].items()}
    # other episodes than the paper table's: to choose an evaluation setting on episodes the table does not report
    ev = {"decoding": decode, "seed": int(o.pop("eval_seed", pt.eval_seed(seed))), "default_seed": pt.eval_seed(seed),
          "eval_sets": [f"{k}={toml_value(v)}" for k, v in decode.items() if v != table[k]]
          + ([f"precision={precision}"] if precision else []), "precision": precision or "auto",
          "method": method, "ablate": ablate, "train_seed": seed}
    sets += [f"{k}={v}" for k, v in o.items()]   # any config field as section.field, the variant's last
    cfg = make_config(method, ablate, plan.configs[task], sets, train__seed=seed, train__threads=1)
    if cfg.train.rollouts and "train.rollout_decoding" not in o:   # rollouts act as the evaluation will
        sets.append(f"train.rollout_decoding={toml_value(decode)}")
        cfg = make_config(method, ablate, plan.configs[task], sets, train__seed=seed, train__threads=1)
    ev["train_sets"] = sets
    return name, cfg, ev


def eval_name(how: dict) -> str:
    """A variant's evaluation directory: its decoding and episodes where they are not the table's."""
    d, prior = how["decoding"], how["decoding"]["prior_correction"]
    return (f"in-t{d['temperature']:g}" if d["temperature"] else "in") + (
        f"-e{how['seed']}" if how["seed"] != how["default_seed"] else "") + (f"-p{prior:g}" if prior else "") + (
        "-by-stage" if prior and d["prior_by"] == "stage" else "") + "".join(
        f"-{s}{letter}{v:g}" for key, letter in (("stage_temperature", "T"), ("stage_prior", "P"))
        for s, v in sorted(d[key].items()))


def commands(out: str, task: str, variant: str, episodes: int, quick: bool) -> list[str]:
    """The two commands that repeat a variant: its training and its evaluation."""
    import shlex
    q = shlex.quote
    plan = pt.Plan.quick() if quick else pt.Plan()
    name, _, how = configure(task, variant, quick)
    run_dir = Path(out) / "variants" / task / name
    train = (f"msbot train {q(str(Path(out) / 'trainsets' / task))} {q(str(run_dir))} --method {how['method']}"
             + (f" --ablate {how['ablate']}" if how["ablate"] else "")
             + f" --config {plan.configs[task]} --seed {how['train_seed']} --threads 1"
             + "".join(f" --set {q(t)}" for t in how["train_sets"]))
    evaluate = (f"msbot eval {q(str(run_dir))} --decoding {plan.decoding}"
                + "".join(f" --set {q(t)}" for t in how["eval_sets"])
                + (f" --set max_seconds={plan.eval_max_seconds:g}" if plan.eval_max_seconds else "")
                + f" --episodes {plan.eval_episodes if quick else episodes} --seed {how['seed']} "
                  f"--name {eval_name(how)}")
    return [train, evaluate]


def run(out: str, task: str, variant: str, episodes: int, quick: bool) -> dict:
    import torch
    torch.set_num_threads(1)
    from collector.format.episode import Episode
    from trainer.evaluate import EvalConfig, evaluate
    from trainer.train import train
    plan = pt.Plan.quick() if quick else pt.Plan()
    name, cfg, how = configure(task, variant, quick)
    run_dir = Path(out) / "variants" / task / name
    train(Path(out) / "trainsets" / task, run_dir, cfg, resume=(run_dir / "checkpoint.pt").exists(), quiet=True)
    ev = eval_name(how)
    done = run_dir / "eval" / ev / "results.json"     # a variant run again: its evaluation is reused
    r = json.loads(done.read_text()) if done.exists() else evaluate(
        run_dir, EvalConfig(episodes=plan.eval_episodes if quick else episodes, name=ev, seed=how["seed"],
                            max_seconds=plan.eval_max_seconds, precision=how["precision"],
                            decoding=plan.decoding + "".join(f" --set {t}" for t in how["eval_sets"]),
                            **how["decoding"]), quiet=True)
    names = [a.name for a in pt.load_task(task).actions]
    rows = []
    for e in r["episodes"]:
        with Episode(run_dir / "eval" / ev / "dataset" / "episodes" / f"{e['episode_id']}.mcap") as ep:
            acts = ep.actions()
        rows.append({"setting": e["setting"], "scores": e["scores"],
                     "actions": " ".join(f"{names[k]}x{len(list(g))}" for k, g in itertools.groupby(acts))})
    return {"variant": variant, "scores": {k: v["mean"] for k, v in r["overall"]["scores"].items()}, "episodes": rows,
            "commands": commands(out, task, variant, episodes, quick)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variants", nargs="*")
    ap.add_argument("--task", choices=pt.TASKS, default="pouring")
    ap.add_argument("--out", help="the data and runs (default runs/variants-TASK)")
    ap.add_argument("--episodes", type=int, help="closed-loop episodes per setting (pouring 3, peg 10)")
    ap.add_argument("--quick", action="store_true",
                    help="a smoke test: 3 demonstrations per setting, at most 2 epochs of 3 batches, 1 short episode")
    args = ap.parse_args()
    task, variants = args.task, args.variants or DEFAULT[args.task]
    out = Path(args.out or f"runs/variants-{task}")
    plan = pt.Plan.quick() if args.quick else pt.Plan()
    plan.tasks = (task,)
    try:
        for v in variants:
            configure(task, v, args.quick)
    except (UserError, ValueError) as e:
        print(f"variants: error: variant {v!r}: {e}", file=sys.stderr)
        return 2
    for _, phase in pt.PHASES[:3]:   # collect, label, build
        phase(out, plan)
    import multiprocessing
    n = len(variants)
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn"),
                             initializer=pt.die_with_parent) as pool:   # no orphan outlives a killed run
        results = list(pool.map(run, [str(out)] * n, [task] * n, variants, [args.episodes or EPISODES[task]] * n,
                                [args.quick] * n))
    for r in results:
        print(f"\n{r['variant']}: " + ", ".join(f"{k} {v:.2f}" for k, v in r["scores"].items()))
        print("  repeat: " + " \\\n    && ".join(r["commands"]))
        for e in r["episodes"]:
            setting = " ".join(f"{k}={v}" for k, v in e["setting"].items())
            scores = " ".join(f"{k} {v:.2f}" for k, v in e["scores"].items())
            print(f"  {setting}  {scores}  {e['actions'][:240]}")
    print()
    for line in target_lines(task, results):
        print(line)
    (out / f"variants-{task}.json").write_text(json.dumps(results, indent=1))
    return 0


# the paper table's targets for MS-Bot, in distribution: pouring error (grams, over the four settings) and the
# peg's insertion rate
TARGETS = {"pouring": ("error_g", 5.0, "<="), "peg_insertion": ("success", 0.8, ">=")}


def target_lines(task: str, results: list[dict]) -> list[str]:
    """Each variant against the paper table's target; variants named alike but for a trailing number (the seeds
    of one setting: s0 s1 s2) are summed up too: mean, standard error, median and how many seeds meet it."""
    import statistics
    key, bound, how = TARGETS[task]
    meets = (lambda v: v <= bound) if how == "<=" else (lambda v: v >= bound)
    lines, groups = [], {}
    for r in results:
        name, v = r["variant"].partition(":")[0], r["scores"][key]
        lines.append(f"{name}: {key} {v:.2f}, target {how} {bound:g}: {'met' if meets(v) else 'NOT met'}")
        groups.setdefault(name.rstrip("0123456789"), []).append(v)
    for group, vs in groups.items():
        if len(vs) > 1:
            se = statistics.stdev(vs) / len(vs) ** 0.5
            lines.append(f"{group}*: {len(vs)} runs, {key} {statistics.mean(vs):.2f} ± {se:.2f} "
                         f"(median {statistics.median(vs):.2f}), target {how} {bound:g} met by {sum(map(meets, vs))} "
                         f"of {len(vs)}, by the mean: {'met' if meets(statistics.mean(vs)) else 'NOT met'}")
    return lines


if __name__ == "__main__":
    sys.exit(main())
