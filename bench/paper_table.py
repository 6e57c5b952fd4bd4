"""The paper's Tables 1-3 on the simulator: collect, label, build, train the four methods (and MS-Bot's three
ablations) on both tasks with several seeds, evaluate them in closed loop, in distribution, on the test range and with
visual distractors.

    python bench/paper_table.py [--out DIR] [--quick] [--plan]

Phases, each skipping what exists (run the same command again to continue an interrupted run):
  collect   scripted demonstrations per setting: pouring 30 (initial 90/120 g x target 40/60 g), peg 130 (one setting),
            sensors rendered at 160x120, 10 Hz (the training set keeps 140x105 frames, one per 0.2 s step)
  label     the spec's rule labels (labeler.rules.label_dataset)
  build     one training set per task, split per setting: pouring 20 train / 10 validation, peg 110 / 20
  first     seed 0 of every method (and, on pouring, of each ablation): train, then evaluate 10 episodes per setting
            in distribution and (where the spec has a test distribution: pouring, target 0-6 cm off) on the test range
  seeds     seeds 1.. of MS-Bot and of the best baseline of each task (by seed 0's in-distribution score), and
            of each ablation on pouring (in distribution)
  distractors  every method's trained seeds again in distribution, with a visual distractor no demonstration shows
            (paper Table 3: pouring's cups red; the peg's base green, or clutter by it)
Output: DIR/table.md, DIR/results.json, DIR/phases.json (wall time per phase, written every minute: a run killed
with -9 keeps its time) beside data/, trainsets/, runs/.
The small configuration must finish on this 2-core CPU within 90 minutes; the plan below is sized for that and
printed, with a per-phase time estimate scaled to the machine it runs on (calibration_s), before anything runs.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector import Dataset, UserError, load_task  # noqa: E402
from collector.format.atomic import write_text  # noqa: E402
from collector.progress import progress  # noqa: E402

TASKS = ("pouring", "peg_insertion")
WORKERS = 2                                          # trainings and evaluations side by side (run_jobs)
METHODS = ("concat", "du", "mulsa", "msbot")          # the paper's row order
BASELINES = ("concat", "du", "mulsa")
LABELS = {"concat": "Concat", "du": "Du et al.", "mulsa": "MULSA", "msbot": "MS-Bot",
          "no_blur": "MS-Bot w/o random attention blur", "no_stage": "MS-Bot w/o stage comprehension",
          "no_state": "MS-Bot w/o state tokenizer"}
# Table 1 of the paper (real robot): pouring error in grams, mean ± std, by initial mass and by target mass;
# insertion successes out of 10. Table 2: the ablations on pouring (initial 90/120 g, target 40/60 g).
PAPER = {"concat": ((4.80, 1.14), (8.72, 2.39), (8.40, 2.21), (6.54, 2.14), 5),
         "du": ((4.32, 1.22), (7.79, 2.11), (8.54, 2.04), (6.26, 2.01), 5),
         "mulsa": ((3.05, 1.01), (6.42, 1.98), (7.12, 1.66), (4.19, 1.24), 6),
         "msbot": ((1.60, 1.10), (5.58, 1.79), (6.48, 1.55), (1.80, 0.95), 8),
         "no_blur": ((2.13, 1.04), (5.99, 1.85), (6.73, 1.66), (2.85, 1.24), None),
         "no_stage": ((2.79, 1.06), (6.32, 1.97), (7.01, 1.70), (3.57, 1.22), None),
         "no_state": ((3.22, 1.27), (6.82, 2.08), (7.35, 1.81), (4.32, 1.40), None)}
# Table 3 (real robot, visual distractors only at test): pouring error over every setting, g (red cylinder), and
# insertion successes of 10 with the base green ("Color") and with clutter by it ("Mess")
PAPER_DISTRACTORS = {"concat": {"pouring/color": 8.75, "peg_insertion/color": 2, "peg_insertion/clutter": 3},
                     "du": {"pouring/color": 8.04, "peg_insertion/color": 3, "peg_insertion/clutter": 3},
                     "mulsa": {"pouring/color": 5.56, "peg_insertion/color": 4, "peg_insertion/clutter": 5},
                     "msbot": {"pouring/color": 2.41, "peg_insertion/color": 6, "peg_insertion/clutter": 6}}
COLUMNS = (("initial_mass_g", 90), ("initial_mass_g", 120), ("target_mass_g", 40), ("target_mass_g", 60))
SENSORS = {"rgb_size": [160, 120], "depth_size": [160, 120], "tactile_size": [160, 120],
           "rgb_hz": 10, "depth_hz": 10, "tactile_hz": 10}

# Costs measured on this 2-core machine (seconds); they size the plan. Trainings and evaluations run WORKERS side
# by side, so their costs are those of one of two one-thread processes sharing the two cores.
COST = {"record": {"pouring": 6.1, "peg_insertion": 1.3},     # per scripted episode (pouring: 120 in 12.2 min)
        "steps": {"pouring": 145, "peg_insertion": 150},       # control steps per demonstration
        "build": 0.008,                                        # per sample (decode, resize, log-mel)
        # per training batch of 32 (bench/train_speed.py's step, two processes at once, 2026-12-21: MS-Bot 74
        # samples a second each, Concat 134, MULSA 128)
        "batch": {"msbot": 0.43, "concat": 0.24, "du": 0.25, "mulsa": 0.25},
        "val": 0.008,                                          # per validation sample (forward only)
        # per closed-loop step (sim, policy, recording) of one of the two evaluations that run side by side
        # (runs/t23, 2026-12-21: pouring 50 ms, 40 episodes of ~153 steps in ~310 s; peg 23 ms)
        "eval_step": {"pouring": 0.050, "peg_insertion": 0.023},
        # what the machine the costs above were measured on would take for calibration_s()'s workload, derived: the
        # machine of 2026-12-24 took 0.058 s and ran runs/t34 from nothing in 0.33 of their estimate (65.5 min)
        "calibration_s": 0.058 / 0.33}


# what a plan.json written before a field of Plan existed did in that field's place (a plan.json of before the
# configurations were files, which names them as fields: see legacy_view)
LEGACY = {"rollouts": {t: 0 for t in TASKS}, "checkpoint": {t: "best" for t in TASKS}}


@dataclass
class Plan:
    """What the table runs. How each run trains and acts is not here but in files, so one command repeats any run
    (commands(); `--commands` prints them): the training configuration per task, trainer/configs/NAME.toml (every
    choice there is commented with what it measured), and the decoding, trainer/configs/decoding/NAME.toml."""
    # demonstrations per setting, (train, validation): the paper's 20 / 10 for pouring, whose model pools its four
    # settings (80 / 40); the peg's one setting gets 110 / 20 (over 15 epochs MS-Bot inserted 4/10 with 20 training
    # demonstrations, 8/10 with 110)
    split: dict = field(default_factory=lambda: {"pouring": (20, 10), "peg_insertion": (110, 20)})
    # msbot train --config, per task
    configs: dict = field(default_factory=lambda: {t: f"paper-table-{t}" for t in TASKS})
    # msbot train --set, over every task's configuration: --quick's, --epochs', --rollouts' (with --rollouts the
    # runs also take the decoding below for their rollouts, train.rollout_decoding: they act as evaluated)
    sets: tuple = ()
    decoding: str = "table"               # msbot eval --decoding: how each method acts on each task
    # the weights each task's runs are evaluated with: best.pt (chosen by the configuration's train.select) or the
    # last epoch's. Pouring takes the last: best.pt came from the onset error of 12 noisy validation episodes, and
    # over ten training seeds on the table's episodes MS-Bot poured 5.33 +- 0.79 g with it against 3.92 +- 0.25 with
    # the last epoch (the weight average of the longest training; seeds 4, 7, 9: 7.28, 6.60, 11.32 -> 2.64, 4.26,
    # 4.74), the model without stage comprehension 5.99 +- 1.29 against 5.03 +- 0.99 (seed 7 13.38 -> 4.04; seed 9
    # fails at every epoch); best.pt by closed-loop rollouts (8 an epoch) scored MS-Bot 4.41 +- 0.37 in 1.6x the time
    # (docs/policy-log.md, "2026-12-24: the last epoch, not the noisy validation's choice")
    checkpoint: dict = field(default_factory=lambda: {"pouring": "last", "peg_insertion": "best"})
    eval_episodes: int = 10               # per setting and distribution
    seeds: int = 3                        # MS-Bot and the best baseline of each task; the others get seed 0
    ablations: tuple = ("no_blur", "no_stage", "no_state")   # on pouring, in distribution
    # training seeds per ablation: with one, an ablation is compared with the full model's mean over its seeds
    # across one seed's spread (runs/t30: MS-Bot's seeds 5.20, 3.16, 4.08 g; w/o stage comprehension, seed 0, 3.60)
    ablation_seeds: int = 3
    eval_max_seconds: float | None = None  # None: 1.5 x the longest demonstration
    # paper Table 3: every method's trained seeds evaluated again in distribution with a visual distractor that no
    # demonstration shows (the simulators' `distractor`: pouring's cups red; the peg's base green, or clutter by it)
    distractors: dict = field(default_factory=lambda: {"pouring": ("color",), "peg_insertion": ("color", "clutter")})
    tasks: tuple = TASKS                  # --tasks: one task alone (its columns; the other's are "-")

    @classmethod
    def quick(cls) -> "Plan":
        return cls(split={t: (2, 1) for t in TASKS}, sets=("train.epochs=1", "train.max_batches=3"), eval_episodes=1,
                   seeds=2, ablations=("no_state",), ablation_seeds=1, eval_max_seconds=10.0)

    @classmethod
    def from_dict(cls, d: dict) -> "Plan":
        """The plan as plan.json (asdict through JSON) holds it: lists back to tuples."""
        d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k != "resolved"}
        d = {**LEGACY, **d}   # a plan from before a field existed did what LEGACY says
        d = {k: v for k, v in d.items() if k in {f.name for f in fields(cls)}}
        return cls(**dict(d, split={t: tuple(v) for t, v in d["split"].items()},
                          distractors={t: tuple(v) for t, v in d["distractors"].items()}))

    def decoding_of(self, task: str, method: str) -> dict:
        """How a method acts on a task, as EvalConfig fields (the decoding file's, for a run of that method)."""
        from trainer.evaluate import read_decoding
        return read_decoding(self.decoding, task, method)[0]

    def demos(self, task: str) -> int:
        return sum(self.split[task])


@dataclass(frozen=True)
class Job:
    task: str
    method: str
    ablate: str | None
    seed: int

    @property
    def name(self) -> str:
        return "-".join([self.task, self.method] + ([self.ablate] if self.ablate else []) + [f"s{self.seed}"])

    @property
    def row(self) -> str:
        return self.ablate or self.method


def eval_seed(seed: int) -> int:
    """The first closed-loop episode's seed for a training seed: every table and variant of that seed meets the
    same episodes, away from the demonstrations' small seeds."""
    return 10_000 + 100 * seed


def settings(spec) -> list[dict]:
    from trainer.evaluate import parameter_settings
    return parameter_settings(spec, {})


def distributions(task: str, job: Job) -> list[str]:
    """in: as demonstrated; test: the spec's test distribution (where it has one; ablations: in distribution)."""
    return ["in"] + (["test"] if load_task(task).test_sim and not job.ablate else [])


def distractor_runs(plan: Plan, task: str, job: Job) -> list[str]:
    """The distractors phase's evaluations of a job: in distribution, one per distractor (none for ablations)."""
    return [] if job.ablate else list(plan.distractors.get(task, ()))


def first_jobs(plan: Plan) -> list[Job]:
    return ([Job(t, m, None, 0) for t in plan.tasks for m in METHODS]
            + [Job("pouring", "msbot", a, 0) for a in plan.ablations if "pouring" in plan.tasks])


def seed_jobs(plan: Plan, best: dict) -> list[Job]:
    return ([Job(t, m, None, s) for t in plan.tasks for m in ("msbot", best[t]) for s in range(1, plan.seeds)]
            + [Job("pouring", "msbot", a, s) for a in plan.ablations if "pouring" in plan.tasks
               for s in range(1, plan.ablation_seeds)])


def calibration_s() -> float:
    """Seconds this machine takes for a fixed one-thread workload like one worker's training (a small CNN's forward
    and backward on a batch of 32 at 64x48, 10 times), the median of 5 repeats after a warm-up. The machines these
    runs get differ 2-5x in speed (docs/policy-log.md, "2026-12-24: both tasks from nothing"); every phase's cost
    scales alike (runs/t34: collect, build, trainings and evaluations all ran in 0.25-0.35 of their estimate), so
    one factor corrects them all."""
    import torch
    from torch import nn
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        net = nn.Sequential(nn.Conv2d(3, 16, 3, 2, 1), nn.ReLU(), nn.Conv2d(16, 32, 3, 2, 1), nn.ReLU(),
                            nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten(),
                            nn.Linear(64, 7))
        x = torch.randn(32, 3, 48, 64)
        times = []
        for _ in range(6):
            t0 = time.perf_counter()
            for _ in range(10):
                net.zero_grad()
                net(x).square().mean().backward()
            times.append(time.perf_counter() - t0)
        return sorted(times[1:])[2]
    finally:
        torch.set_num_threads(threads)


def estimate(plan: Plan, speed: float = 1.0) -> dict:
    """Seconds per phase, from COST, times `speed`: this machine's calibration_s() over COST's."""
    est = {"collect": 0.0, "label": 0.0, "build": 0.0, "first": 0.0, "seeds": 0.0, "distractors": 0.0}
    per_job = {}
    for task in plan.tasks:
        n_set = len(settings(load_task(task)))
        demos = n_set * plan.demos(task)
        steps = COST["steps"][task]
        est["collect"] += demos * COST["record"][task]
        est["label"] += demos * 0.05
        est["build"] += demos * steps * COST["build"]
        eval_steps = steps * 1.2 if plan.eval_max_seconds is None else plan.eval_max_seconds * 5
        stage_tokens = n_set * plan.split[task][0] * steps   # every training sample (TrainConfig.stage_samples)
        for m in METHODS:
            tc = run_config(plan, Job(task, m, None, 0), 1).train
            val = min(tc.val_episodes or math.inf, n_set * plan.split[task][1]) * steps
            train_s = tc.epochs * (tc.max_batches * COST["batch"][m] + val * COST["val"])
            if m == "msbot":
                train_s += stage_tokens * COST["val"]   # the stage tokens
            eval_s = n_set * plan.eval_episodes * eval_steps * COST["eval_step"][task]
            epochs_rolled = max(tc.epochs - 1, 1)   # every epoch past the warm-up
            train_s += epochs_rolled * n_set * tc.rollouts * eval_steps * COST["eval_step"][task]
            per_job[(task, m)] = (train_s, eval_s)
    for phase, jobs in (("first", first_jobs(plan)), ("seeds", seed_jobs(plan, {t: "mulsa" for t in plan.tasks}))):
        for j in jobs:   # WORKERS at a time
            tr, ev = per_job[(j.task, j.method)]
            est[phase] += (tr + ev * len(distributions(j.task, j))) / WORKERS
            est["distractors"] += ev * len(distractor_runs(plan, j.task, j)) / WORKERS
    return {k: v * speed for k, v in est.items()}


def fmt_s(s: float) -> str:
    return f"{s / 60:5.1f} min" if s >= 60 else f"{s:5.0f} s  "


# ---------------------------------------------------------------- phases

def collect(out: Path, plan: Plan):
    from collector.record.scripted import record_scripted
    for task in plan.tasks:
        spec = load_task(task)
        with Dataset(out / "data" / task, create=True) as ds:
            rows = ds.catalog.episodes(task=task)
            for r in rows:   # a take cut short by an earlier interruption: kept, but not trained on
                if r.recording_status != "complete" and r.status != "rejected":
                    ds.catalog.review(r.id, "rejected", "paper_table", "recording interrupted; re-recorded")
            todo = []
            for s_idx, params in enumerate(settings(spec)):
                have = sum(1 for r in rows if r.parameters == params and r.recording_status == "complete")
                todo += [(params, 1000 * s_idx + k) for k in range(have, plan.demos(task))]
            if not todo:
                continue
            with progress() as bar:
                t = bar.add_task(f"demonstrations {task}", total=len(todo), status="")
                for params, seed in todo:
                    row = record_scripted(ds, spec, params, seed, sim_params={"sensors": SENSORS})
                    bar.update(t, advance=1, status=f"{row.id} {row.n_steps} steps")


def label(out: Path, plan: Plan):
    from labeler.rules import label_dataset
    for task in plan.tasks:
        with Dataset(out / "data" / task) as ds:
            s = label_dataset(ds)
            print(f"  {task}: rule labels for {s['episodes']} episodes ({s['stored']} new)")


def build(out: Path, plan: Plan):
    from trainer.trainset import BuildOptions
    from trainer.trainset import build as build_trainset
    for task in plan.tasks:
        ts = out / "trainsets" / task
        if not (ts / "manifest.json").exists():
            m = build_trainset(out / "data" / task, ts, BuildOptions(split=tuple(plan.split[task]), seed=0))
            print(f"  {task}: {m['samples']} samples (train {m['counts']['train']}, val {m['counts']['val']})")


def run_dir(out: Path, job: Job) -> Path:
    return out / "runs" / job.name


def trained(out: Path, plan: Plan, job: Job) -> bool:
    m = run_dir(out, job) / "metrics.jsonl"
    epochs = run_config(plan, job, 1).train.epochs
    return m.exists() and any(json.loads(x)["epoch"] >= epochs for x in m.read_text().splitlines() if x.strip())


def results(out: Path, job: Job, dist: str) -> dict | None:
    f = run_dir(out, job) / "eval" / dist / "results.json"
    return json.loads(f.read_text()) if f.exists() else None


def train_sets(plan: Plan, job: Job) -> list[str]:
    """The `msbot train --set` texts of a job over its task's configuration: the plan's; with rollouts, they act
    as the job's evaluation will (the decoding for its task and method)."""
    from trainer.config import make_config, toml_value
    sets = list(plan.sets)
    if make_config(job.method, job.ablate, plan.configs[job.task], sets).train.rollouts:
        sets.append(f"train.rollout_decoding={toml_value(plan.decoding_of(job.task, job.method))}")
    return sets


def run_config(plan: Plan, job: Job, threads: int):
    """The RunConfig a job trains with: `msbot train --config` its task's file, as commands() prints it."""
    from trainer.config import make_config
    return make_config(job.method, job.ablate, plan.configs[job.task], train_sets(plan, job), train__seed=job.seed,
                       train__threads=threads)


def commands(out: Path, plan: Plan, job: Job, threads: int | None = None) -> list[str]:
    """The commands that repeat a job: its training, then each of its evaluations (as its phases run them, on the
    training set the build phase wrote)."""
    import shlex
    threads = threads or worker_threads()
    q = shlex.quote
    run = run_dir(out, job)
    train = (f"msbot train {q(str(out / 'trainsets' / job.task))} {q(str(run))} --method {job.method}"
             + (f" --ablate {job.ablate}" if job.ablate else "")
             + f" --config {plan.configs[job.task]} --seed {job.seed} --threads {threads}"
             + "".join(f" --set {q(t)}" for t in train_sets(plan, job)))
    evals = []
    for dist in distributions(job.task, job) + distractor_runs(plan, job.task, job):
        cfg = eval_config(plan, job, dist)
        evals.append(f"msbot eval {q(str(run))} --decoding {plan.decoding} --checkpoint {cfg.checkpoint} "
                     f"--episodes {cfg.episodes} --seed {cfg.seed}" + (" --test-range" if cfg.test_range else "")
                     + (f" --distractor {cfg.distractor}" if cfg.distractor else "")
                     + (f" --set max_seconds={cfg.max_seconds:g}" if cfg.max_seconds else "") + f" --name {cfg.name}")
    return [train, *evals]


def worker_threads() -> int:
    """Each worker's share of the cores' torch threads (run_jobs)."""
    import os
    return max(1, len(os.sched_getaffinity(0)) // WORKERS)


def train_job(out: Path, plan: Plan, job: Job, threads: int) -> str:
    """One training (resumed from its last epoch where one was cut short); returns its summary line."""
    import torch
    torch.set_num_threads(threads)
    from trainer.train import train as train_run
    run = run_dir(out, job)
    cfg = run_config(plan, job, threads)
    t0 = time.perf_counter()
    m = train_run(out / "trainsets" / job.task, run, cfg, resume=(run / "checkpoint.pt").exists(), quiet=True)
    return (f"  trained {job.name} in {fmt_s(time.perf_counter() - t0).strip()}: epoch {m['epoch']}, train acc "
            f"{m['train_acc']:.2f}" + (f", val acc {m['val_acc']:.2f}, onset error {m['val_onset_err']:.1f} steps"
                                       if "val_acc" in m else ""))


def train_one(out: str, plan_d: dict, job: Job, threads: int) -> str:
    """train_job in a worker process of its own."""
    return train_job(Path(out), Plan.from_dict(plan_d), job, threads)


def eval_config(plan: Plan, job: Job, dist: str):
    """The EvalConfig of a job's evaluation: dist "in", "test" or a distractor (in distribution); the task's
    checkpoint and the method's decoding, on the episodes of the job's seed."""
    from trainer.evaluate import EvalConfig
    return EvalConfig(episodes=plan.eval_episodes, test_range=dist == "test", name=dist,
                      distractor=dist if dist not in ("in", "test") else None, max_seconds=plan.eval_max_seconds,
                      seed=eval_seed(job.seed), checkpoint=plan.checkpoint[job.task],
                      decoding=plan.decoding, **plan.decoding_of(job.task, job.method))


def eval_one(out: str, plan_d: dict, job: Job, dist: str, threads: int) -> str:
    """One evaluation, in a worker process of its own: dist "in", "test" or a distractor (in distribution)."""
    import torch
    torch.set_num_threads(threads)
    from trainer.evaluate import evaluate as eval_run
    plan = Plan.from_dict(plan_d)
    t0 = time.perf_counter()
    r = eval_run(run_dir(Path(out), job), eval_config(plan, job, dist), quiet=True)
    o = r["overall"]
    scores = ", ".join(f"{k} {v['mean']:.2f} ± {v['std']:.2f}" for k, v in o["scores"].items())
    return f"  evaluated {job.name} ({dist}) in {fmt_s(time.perf_counter() - t0).strip()}: {scores}"


def die_with_parent():
    """A worker's initializer: the kernel kills it when the table's process dies, even by kill -9, so a run started
    again never shares a training or an evaluation directory with an orphan still writing there (Linux; elsewhere
    an orphan ends with its task)."""
    import ctypes
    import signal
    try:
        ctypes.CDLL(None).prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_jobs(out: Path, plan: Plan, jobs: list[Job], dists=distributions):
    """Train and evaluate the jobs on WORKERS processes side by side, each with its share of the cores' torch
    threads: these small models scale poorly across threads, so two one-thread trainings on two cores do 1.31x the
    work of one two-thread training (MS-Bot; Concat 1.55x, MULSA 1.17x). Every training is queued first and a job's
    evaluations (dists(task, job)) when its training ends, so the last tasks are evaluations, which share out
    evenly."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    threads = worker_threads()
    to_train = [j for j in jobs if not trained(out, plan, j)]
    to_eval = [(j, d) for j in jobs for d in dists(j.task, j) if results(out, j, d) is None]
    if not to_train and not to_eval:
        return
    plan_d = asdict(plan)
    with progress() as bar, ProcessPoolExecutor(WORKERS, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=die_with_parent) as pool:
        t = bar.add_task("trainings and closed-loop evaluations", total=len(to_train) + len(to_eval), status="")
        pending = {pool.submit(train_one, str(out), plan_d, j, threads): j for j in to_train}

        def evaluations(of):
            for j, d in to_eval:
                if j in of:
                    pending[pool.submit(eval_one, str(out), plan_d, j, d, threads)] = None
        evaluations(set(jobs) - set(to_train))
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    job = pending.pop(f)
                    line = f.result()
                    print(line, flush=True)
                    bar.update(t, advance=1, status=line.split(" in ")[0].strip())
                    if job is not None:
                        evaluations({job})
        except BaseException:   # a failed task: the queued ones are dropped, the running ones finish or fail
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def first(out: Path, plan: Plan):
    run_jobs(out, plan, first_jobs(plan))


def score(out: Path, job: Job, dist: str = "in") -> float:
    """Lower is better: mean pouring error (g), or minus the insertion successes."""
    o = results(out, job, dist)["overall"]
    return o["scores"]["error_g"]["mean"] if "error_g" in o["scores"] else -o["successes"]


def best_baselines(out: Path, plan: Plan) -> dict:
    return {t: min(BASELINES, key=lambda m: score(out, Job(t, m, None, 0))) for t in plan.tasks}


def seeds(out: Path, plan: Plan):
    best = best_baselines(out, plan)
    print("  best baselines (seed 0, in distribution): " + ", ".join(f"{t} {LABELS[m]}" for t, m in best.items()))
    run_jobs(out, plan, seed_jobs(plan, best))


def distractors(out: Path, plan: Plan):
    run_jobs(out, plan, method_jobs(out, plan), functools.partial(distractor_runs, plan))


def method_jobs(out: Path, plan: Plan) -> list[Job]:
    """Every trained seed of the four methods (the ablations left out)."""
    return [j for j in first_jobs(plan) + seed_jobs(plan, best_baselines(out, plan)) if not j.ablate]


PHASES = (("collect", collect), ("label", label), ("build", build), ("first", first), ("seeds", seeds),
          ("distractors", distractors))


# ---------------------------------------------------------------- the table

def se(values) -> float:
    import numpy as np
    v = np.asarray(values, float)
    return float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan


def cell_stats(out: Path, jobs: list[Job], dist: str) -> dict:
    """Per pouring column and for insertion: the mean over seeds of each seed's mean, ± the standard error over
    seeds (with one seed: over that seed's episodes)."""
    import numpy as np
    runs = [results(out, j, dist) for j in jobs]
    runs = [r for r in runs if r is not None]
    doc = {"seeds": len(runs)}
    if not runs:
        return doc
    if runs[0]["task"] == "pouring":
        def over_seeds(keep) -> dict:   # the errors of the episodes `keep` takes, per seed
            per = [np.array([e["scores"]["error_g"] for e in r["episodes"] if keep(e["setting"])]) for r in runs]
            means = [float(x.mean()) for x in per]
            return {"mean": float(np.mean(means)), "se": se(means) if len(runs) > 1 else se(per[0]),
                    "std": float(np.concatenate(per).std()), "seed_means": means,
                    "episodes": int(sum(len(x) for x in per))}
        # the paper's columns: episodes of every setting with this mass; and all settings pooled (Table 3)
        doc["pouring"] = [over_seeds(lambda s, k=key, v=value: s[k] == v) for key, value in COLUMNS]
        doc["pouring_all"] = over_seeds(lambda s: True)
    else:
        succ = [r["overall"]["successes"] for r in runs]
        eps = runs[0]["overall"]["episodes"]
        one = [float(bool(e["scores"].get("success"))) * eps for e in runs[0]["episodes"]]
        doc["insertion"] = {"mean": float(np.mean(succ)), "se": se(succ) if len(runs) > 1 else se(one),
                            "per_seed": succ, "episodes": eps}
    return doc


def fmt(c: dict) -> str:
    return f"{c['mean']:.2f} ± {c['se']:.2f}" if not math.isnan(c["se"]) else f"{c['mean']:.2f}"


def table(out: Path, plan: Plan, phases: dict) -> tuple[str, dict]:
    best = best_baselines(out, plan)
    doc = {"plan": asdict(plan), "phases": phases, "best_baselines": best, "rows": {}}
    all_jobs = first_jobs(plan) + seed_jobs(plan, best)
    stats = {}
    for row in list(METHODS) + list(plan.ablations):
        for task in plan.tasks:
            jobs = [j for j in all_jobs if j.task == task and j.row == row]
            for dist in (distributions(task, jobs[0]) + distractor_runs(plan, task, jobs[0])) if jobs else ():
                stats[(row, task, dist)] = cell_stats(out, jobs, dist)
        doc["rows"][row] = {f"{t}/{d}": v for (r, t, d), v in stats.items() if r == row}

    def pour_cells(row, dist, paper=True):
        c = stats.get((row, "pouring", dist), {}).get("pouring")
        if not c:
            return ["-"] * 4
        p = PAPER[row]
        return [fmt(x) + (f" ({pm:.2f})" if paper else "") for x, (pm, _) in zip(c, p[:4])]

    def seeds_of(row, task):
        return stats.get((row, task, "in"), {}).get("seeds", 0)
    cfg = {t: run_config(plan, Job(t, "msbot", None, 0), 1) for t in plan.tasks}   # MS-Bot's, seed 0
    how = {t: {m: plan.decoding_of(t, m) for m in METHODS} for t in plan.tasks}
    lines = ["# MS-Bot's Tables 1-3 on the simulator", "",
             "Small configuration (" + ", ".join(f"`--config {plan.configs[t]}`" for t in plan.tasks)
             + "".join(f", `--set {x}`" for x in plan.sets) + f"; `msbot eval --decoding {plan.decoding}`): "
             + ", ".join(f"{t} {cfg[t].train.epochs}" for t in plan.tasks)
             + " epochs x " + ", ".join(sorted({f"{cfg[t].train.max_batches}" for t in plan.tasks}))
             + " batches of 32 (lr " + ", ".join(sorted({f"{cfg[t].train.lr:g}" for t in plan.tasks}))
             + ", stage-ending decisions weighted x" + ", ".join(sorted({f"{cfg[t].loss.onset_weight:g}"
                                                                         for t in plan.tasks}))
             + "), demonstrations per setting (train/validation) "
             + ", ".join(f"{t} {plan.split[t][0]}/{plan.split[t][1]}" for t in plan.tasks)
             + ", evaluated with " + ", ".join(f"{t} the last epoch's weights" if plan.checkpoint[t] == "last"
                                               else f"{t} best.pt (by {cfg[t].train.select})" for t in plan.tasks)
             + "".join(f", {t}: MS-Bot's history hidden from {cfg[t].model.history_dropout:g} of its samples"
                       for t in plan.tasks if cfg[t].model.history_dropout)
             + "".join(f", {t}: every method acts with its weights' moving average ({cfg[t].train.ema:g})"
                       for t in plan.tasks if cfg[t].train.ema)
             + "".join(f", {t}: MS-Bot's fused output adds its query" for t in plan.tasks if cfg[t].model.residual)
             + "".join(f", {t}: every method regresses the steps until its stage ends (progress head)"
                       for t in plan.tasks if cfg[t].model.progress)
             + "".join(f", {t}: actions drawn from softmax(logits / {T:g}), not the argmax"
                       for t in plan.tasks for T in sorted({d["temperature"] for d in how[t].values()}) if T)
             + "".join(f", {t}: the loss weights' share taken out of the logits (prior correction "
                       + ", ".join(f"{LABELS[m]} {d['prior_correction']:g}"
                                   + (" per stage" if d["prior_by"] == "stage" else "")
                                   for m, d in how[t].items() if d["prior_correction"]) + ")"
                       for t in plan.tasks if any(d["prior_correction"] for d in how[t].values()))
             + "".join(f", {t}: {LABELS[m]} acts " + ", ".join(
                 f"by {f'softmax(logits / {v:g})' if v else 'argmax'} while {s}"
                 for s, v in d["stage_temperature"].items())
                       for t in plan.tasks for m, d in how[t].items() if d["stage_temperature"])
             + "".join(f", {t}: {LABELS[m]} takes no prior correction while " + ", ".join(
                 s for s, v in d["stage_prior"].items() if not v) for t in plan.tasks
                       for m, d in how[t].items() if any(not v for v in d["stage_prior"].values()))
             + f", {plan.eval_episodes} closed-loop episodes per setting. "
             "Pouring: error in grams, each column pooling the two settings with that mass; insertion: successes "
             f"of {plan.eval_episodes}. Cells: mean ± standard error over training seeds (one seed: over its "
             "episodes); the paper's real-robot means in parentheses.", "", machine_line(out, all_jobs), ""]
    for dist, title in (("in", "In distribution (as demonstrated: pouring target 0-3 cm off)"),
                        ("test", "Test range (pouring target 0-6 cm off; the peg task has no other range)")):
        lines += [f"## {title}", "",
                  "| Method | seeds (pour/peg) | initial 90 g | initial 120 g | target 40 g | target 60 g "
                  "| Insertion |",
                  "|---|---|---|---|---|---|---|"]
        for row in METHODS:
            peg = stats.get((row, "peg_insertion", "in"), {}).get("insertion")
            pc = f"{fmt(peg)} ({PAPER[row][4]}/10)" if peg else "-"
            lines.append(f"| {LABELS[row]} | {seeds_of(row, 'pouring')}/{seeds_of(row, 'peg_insertion')} | "
                         + " | ".join(pour_cells(row, dist)) + f" | {pc} |")
        if dist == "in":
            lines.append(expert_row(out, plan))
        lines.append("")
    if plan.ablations and "pouring" in plan.tasks:
        lines += ["## Ablations on pouring, in distribution (paper Table 2)", "",
                  "| Model | seeds | initial 90 g | initial 120 g | target 40 g | target 60 g | mean |",
                  "|---|---|---|---|---|---|---|"]
        for row in ("msbot",) + tuple(plan.ablations):
            c = stats.get((row, "pouring", "in"), {}).get("pouring")
            m = f"{sum(x['mean'] for x in c) / 4:.2f}" if c else "-"
            lines.append(f"| {LABELS[row]} | {seeds_of(row, 'pouring')} | " + " | ".join(pour_cells(row, "in"))
                         + f" | {m} |")
        lines.append("")
    lines += distractor_lines(stats, plan)
    lines += ["## Repeat a run", "",
              "Each row's seed 0, as its phases ran it (another seed: `--seed S` and the evaluation's "
              "`--seed 10000 + 100 x S`; `python bench/paper_table.py --commands` prints every run's):", "", "```"]
    for job in first_jobs(plan):
        lines += [" \\\n  && ".join(commands(out, plan, job))]
    lines += ["```", ""]
    doc["commands"] = {j.name: commands(out, plan, j) for j in all_jobs}
    doc["targets"] = targets(stats, plan)
    lines += ["## Targets (in distribution)", "", *[f"- {t}" for t in doc["targets"]], "",
              "| phase | wall time |", "|---|---|",
              *[f"| {k} | {fmt_s(v['wall_s']).strip()}{' (over several runs)' if v.get('resumed') else ''} |"
                for k, v in phases.items()],
              f"| total | {fmt_s(sum(v['wall_s'] for v in phases.values())).strip()} |", ""]
    return "\n".join(lines), doc


def machine_line(out: Path, jobs) -> str:
    """Where the table's runs computed and in what arithmetic, from their records (config.json's and the
    evaluations' "machine"): bf16 and fp32 train the same plan to different weights, so a reader elsewhere needs it."""
    train, infer = set(), set()
    for job in jobs:
        run = run_dir(out, job)
        with contextlib.suppress(OSError, ValueError, KeyError):
            m = json.loads((run / "config.json").read_text())["machine"]
            train.add((m["processor"], m["precision"]))
        for results in run.glob("eval/*/results.json"):
            with contextlib.suppress(OSError, ValueError, KeyError):
                m = json.loads(results.read_text())["machine"]
                infer.add((m["processor"], m["precision"]))
    if not train:
        return "Machine and arithmetic: not recorded by these runs."

    def say(pairs):
        return "; ".join(f"{p} on {cpu}" for cpu, p in sorted(pairs)) or "not recorded"
    return (f"Machine and arithmetic (`train.precision` and `msbot eval`'s precision, auto: bf16 where the processor "
            f"computes it natively): training {say(train)}; evaluation {say(infer)}.")


def distractor_lines(stats: dict, plan: Plan) -> list[str]:
    """Paper Table 3: each method in distribution with a distractor; the undisturbed figure beside it."""
    cols = [(t, d) for t in plan.tasks for d in plan.distractors.get(t, ())]
    if not any(stats.get((m, t, d), {}).get("seeds") for m in METHODS for t, d in cols):
        return []
    names = {"pouring": "Pouring", "peg_insertion": "Insertion"}

    def cell(row, task, dist):
        c = stats.get((row, task, dist), {})
        c = c.get("pouring_all") if task == "pouring" else c.get("insertion")
        return fmt(c) if c else "-"
    lines = ["## Visual distractors, in distribution (paper Table 3)", "",
             "Distractors no demonstration shows: pouring's cups red (`color`); the peg's base green (`color`) or "
             "clutter by it (`clutter`). Pouring: error in grams over every setting; insertion: successes of "
             f"{plan.eval_episodes}. Cells: mean ± standard error over training seeds; in brackets the same models "
             "without the distractor; the paper's real-robot figures in parentheses.", "",
             "| Method | seeds (pour/peg) | " + " | ".join(f"{names[t]}, {d}" for t, d in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for row in METHODS:
        seeds = "/".join(str(stats.get((row, t, "in"), {}).get("seeds", 0)) for t in plan.tasks)
        lines.append(f"| {LABELS[row]} | {seeds} | " + " | ".join(
            f"{cell(row, t, d)} [{cell(row, t, 'in')}] ({PAPER_DISTRACTORS[row][f'{t}/{d}']})" for t, d in cols)
            + " |")
    return lines + [""]


def targets(stats: dict, plan: Plan) -> list[str]:
    out = []

    def pour(row):
        return stats.get((row, "pouring", "in"), {}).get("pouring")

    def peg(row):
        c = stats.get((row, "peg_insertion", "in"), {}).get("insertion")
        return c["mean"] if c else math.nan
    ms = pour("msbot")
    if ms:
        worst = max(c["mean"] for c in ms)
        out.append(f"MS-Bot pouring error <= 5 g in every column: {'met' if worst <= 5 else 'NOT met'} "
                   f"(worst column {worst:.2f} g)")
        # strictly lower than every baseline trained: a tie is not the lowest (as with the insertion count)
        lowest = sum(all(c["mean"] < pour(b)[i]["mean"] for b in BASELINES if pour(b)) for i, c in enumerate(ms))
        out.append(f"MS-Bot lowest error of the four in >= 3 of 4 columns: {'met' if lowest >= 3 else 'NOT met'} "
                   f"({lowest} of 4)")
        for a in plan.ablations:
            ab = pour(a)
            if ab:
                worse = sum(x["mean"] for x in ab) > sum(x["mean"] for x in ms)
                out.append(f"{LABELS[a]} worse than the full model (mean over columns): "
                           f"{'met' if worse else 'NOT met'} ({sum(x['mean'] for x in ab) / 4:.2f} vs "
                           f"{sum(x['mean'] for x in ms) / 4:.2f} g)")
    n = peg("msbot")
    if math.isnan(n):   # a run without the peg task
        return out
    out.append(f"MS-Bot insertion >= 80 % (8 of 10): {'met' if n >= 0.8 * plan.eval_episodes else 'NOT met'} "
               f"({n:.1f} of {plan.eval_episodes})")
    top = max(peg(b) for b in BASELINES)
    verdict = "met" if n > top else "NOT met, tied" if n == top else "NOT met"   # a tie is not the highest
    out.append(f"MS-Bot insertion count highest: {verdict} ({n:.2f} vs best baseline {top:.2f})")
    return out


def expert_row(out: Path, plan: Plan) -> str:
    """The scripted expert on its own demonstrations (target 0-3 cm off): what the policies imitate."""
    import numpy as np
    scores = {}
    for task in plan.tasks:
        with Dataset(out / "data" / task) as ds:
            rows = [r for r in ds.catalog.episodes(task=task) if r.status != "rejected"]
            scores[task] = []
            for r in rows:
                with ds.open(r.id) as ep:
                    scores[task].append((r.parameters, ep.recording.get("result", {})))
    cells = []
    for key, value in COLUMNS:
        err = np.array([res["error_g"] for p, res in scores.get("pouring", []) if p[key] == value and "error_g" in res])
        cells.append(f"{err.mean():.2f} ± {err.std():.2f}" if len(err) else "-")
    peg = [bool(res.get("success")) for _, res in scores.get("peg_insertion", [])]
    return ("| scripted expert (its demos; ± std) | - | " + " | ".join(cells)
            + (f" | {sum(peg)}/{len(peg)} |" if peg else " | - |"))


def print_commands(out: Path, plan: Plan):
    """Every run's commands; the seeds phase's once seed 0 has chosen each task's best baseline."""
    jobs = first_jobs(plan)
    try:
        jobs += seed_jobs(plan, best_baselines(out, plan))
    except (TypeError, KeyError, FileNotFoundError):   # seed 0 not evaluated yet
        print(f"# the seeds phase's runs follow once seed 0 is evaluated in {out}")
    for job in jobs:
        print(f"# {job.name}")
        print(" \\\n  && ".join(commands(out, plan, job)))


# ---------------------------------------------------------------- plan.json: the same plan, or another

def plan_json(plan: Plan) -> dict:
    """What plan.json holds: the plan, and every row's configuration and decoding as its files give them (a file
    changed between two runs into one --out is another plan)."""
    return json.loads(json.dumps({**asdict(plan), "resolved": resolved(plan)}))


def resolved(plan: Plan) -> dict:
    rows = [(t, m, None) for t in TASKS for m in METHODS] + [("pouring", "msbot", a) for a in plan.ablations]
    return {f"{t}/{a or m}": {**run_config(plan, Job(t, m, a, 0), 1).to_dict(), "decoding": plan.decoding_of(t, m)}
            for t, m, a in rows}


def same_plan(saved: dict, plan: Plan) -> bool:
    """Whether plan.json says the run in its directory was made with this plan. A plan.json from before a field
    existed reads as LEGACY says; from before the configurations were files, in its own vocabulary (legacy_view);
    a configuration field it lacks must be at its default today (a field added since changed nothing)."""
    from trainer.config import RunConfig
    as_json = lambda x: json.loads(json.dumps(x))   # noqa: E731 (tuples and lists alike)
    if "lr" in saved:
        return as_json({**LEGACY, **saved}) == as_json(legacy_view(plan))
    if as_json(asdict(Plan.from_dict(saved))) != as_json(asdict(plan)):
        return False
    default = flat(RunConfig().to_dict())
    then = saved.get("resolved", {})
    for row, now in resolved(plan).items():
        was, now = flat(then.get(row, {})), flat(as_json(now))
        if any(was.get(k, default.get(k)) != v for k, v in now.items()):
            return False
    return True


def flat(d: dict, prefix: str = "") -> dict:
    """{"train": {"epochs": 5}} -> {"train.epochs": 5} (a table field, such as train.rollout_decoding, kept whole)."""
    return {f"{prefix}{s}.{k}": v for s, part in d.items() if isinstance(part, dict) and s != "decoding"
            for k, v in part.items()} | ({f"{prefix}decoding": d["decoding"]} if "decoding" in d else {})


def legacy_view(plan: Plan) -> dict:
    """The plan as plan.json said it before the configurations were files: the files' values under the fields
    that held them then (MS-Bot's configuration for its history dropout and residual, each method's decoding)."""
    cfg = {t: run_config(plan, Job(t, "msbot", None, 0), 1) for t in TASKS}
    how = {t: {m: plan.decoding_of(t, m) for m in METHODS} for t in TASKS}
    batches = {cfg[t].train.max_batches for t in TASKS}
    same = lambda values: values.pop() if len(values) == 1 else None   # noqa: E731 (one value then for both)
    return {"split": plan.split, "select": {t: cfg[t].train.select for t in TASKS},
            "rollouts": {t: cfg[t].train.rollouts for t in TASKS}, "checkpoint": plan.checkpoint,
            "epochs": {t: cfg[t].train.epochs for t in TASKS}, "batches": same(batches),
            "lr": same({cfg[t].train.lr for t in TASKS}), "onset_weight": same({cfg[t].loss.onset_weight for t in TASKS}),
            "balance": same({cfg[t].train.balance for t in TASKS}),
            "history_dropout": {t: cfg[t].model.history_dropout for t in TASKS},
            "ema": {t: cfg[t].train.ema for t in TASKS}, "residual": {t: cfg[t].model.residual for t in TASKS},
            "progress": {t: cfg[t].model.progress for t in TASKS},
            "temperature": {t: same({d["temperature"] for d in how[t].values()}) for t in TASKS},
            "prior": {t: {m: (d["prior_correction"], d["prior_by"]) for m, d in how[t].items()
                          if d["prior_correction"] or d["prior_by"] != "all"} for t in TASKS},
            "stage_temperature": {t: {m: d["stage_temperature"] for m, d in how[t].items() if d["stage_temperature"]}
                                  for t in TASKS},
            "stage_prior": {t: {m: d["stage_prior"] for m, d in how[t].items() if d["stage_prior"]} for t in TASKS},
            "val_episodes": same({cfg[t].train.val_episodes for t in TASKS}), "eval_episodes": plan.eval_episodes,
            "seeds": plan.seeds, "ablations": plan.ablations, "ablation_seeds": plan.ablation_seeds,
            "eval_max_seconds": plan.eval_max_seconds, "distractors": plan.distractors, "config": "small",
            "tasks": plan.tasks}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/paper_table", help="output directory (default runs/paper_table)")
    ap.add_argument("--quick", action="store_true", help="a tiny end-to-end check: 3 demos per setting, 1 epoch "
                                                        "of 3 batches, 1 evaluation episode per setting")
    ap.add_argument("--plan", action="store_true", help="print the plan and the time estimate, run nothing")
    ap.add_argument("--episodes", type=int, help="closed-loop episodes per setting (default 10)")
    ap.add_argument("--seeds", type=int, help="training seeds of MS-Bot and the best baseline (default 3)")
    ap.add_argument("--epochs", type=int, help="training epochs of every task (default: pouring 5, peg 10)")
    ap.add_argument("--rollouts", type=int, metavar="N",
                    help="best.pt by N closed-loop rollouts per setting after every epoch past the warm-up, acting "
                         "as the evaluation does (default: by the validation metrics, no rollouts)")
    ap.add_argument("--tasks", help=f"comma-separated subset of {','.join(TASKS)} (default both)")
    ap.add_argument("--commands", action="store_true",
                    help="print the msbot commands that repeat each run (its training, then its evaluations), run "
                         "nothing")
    a = ap.parse_args(argv)
    plan = Plan.quick() if a.quick else Plan()
    for k, v in (("eval_episodes", a.episodes), ("seeds", a.seeds), ("epochs", a.epochs)):
        if v is not None:
            if v < 1:
                print(f"paper_table: error: --{k.split('_')[-1]} must be at least 1", file=sys.stderr)
                return 2
            if k == "epochs":
                plan.sets += (f"train.epochs={v}",)
            else:
                setattr(plan, k, v)
    if a.rollouts is not None:
        if a.rollouts < 1:
            print("paper_table: error: --rollouts must be at least 1", file=sys.stderr)
            return 2
        plan.sets += (f"train.rollouts={a.rollouts}", "train.select=rollout")
    if a.tasks:
        tasks = tuple(t.strip() for t in a.tasks.split(",") if t.strip())
        bad = [t for t in tasks if t not in TASKS]
        if bad or not tasks:
            print(f"paper_table: error: --tasks {a.tasks!r}: choose from {', '.join(TASKS)}", file=sys.stderr)
            return 2
        plan.tasks = tuple(t for t in TASKS if t in tasks)
    out = Path(a.out)
    saved = out / "plan.json"
    try:
        if a.commands:
            print_commands(out, plan)
            return 0
        if saved.exists() and not same_plan(json.loads(saved.read_text()), plan):
            print(f"paper_table: error: {out} holds a run with another plan ({saved}); choose another --out",
                  file=sys.stderr)
            return 2
    except UserError as e:   # a configuration file that does not read
        print(f"paper_table: error: {e}", file=sys.stderr)
        return 2
    here = calibration_s()
    est = estimate(plan, here / COST["calibration_s"])
    print(f"plan: {json.dumps(asdict(plan))}")
    print(f"estimated wall time per phase (this machine: the calibration workload in {here * 1000:.0f} ms, against "
          f"{COST['calibration_s'] * 1000:.0f} ms where the costs were measured):")
    for k, v in est.items():
        print(f"  {k:12s} {fmt_s(v)}")
    print(f"  {'total':12s} {fmt_s(sum(est.values()))}")
    if a.plan:
        return 0
    out.mkdir(parents=True, exist_ok=True)
    write_text(saved, json.dumps(plan_json(plan), indent=1))
    phases_path = out / "phases.json"
    phases = json.loads(phases_path.read_text()) if phases_path.exists() else {}
    try:
        for name, fn in PHASES:   # every phase skips the parts whose outputs exist
            before = phases.get(name, {})
            print(f"[{name}] estimated {fmt_s(est[name]).strip()}"
                  + (f", {fmt_s(before['wall_s']).strip()} spent in earlier runs" if before else ""), flush=True)
            t0, done = time.perf_counter(), False

            def record(done: bool):   # an interrupted phase keeps the time it has spent; the next run adds to it
                spent = time.perf_counter() - t0
                # "resumed": the phase's work was split over several runs (a finished phase only checked again is not)
                resumed = before.get("resumed", False) or (bool(before) and not before.get("done") and spent > 1.0)
                phases[name] = {"wall_s": spent + before.get("wall_s", 0.0), "estimate_s": est[name], "done": done,
                                "resumed": resumed}
                write_text(phases_path, json.dumps(phases, indent=1))
                return phases[name]["wall_s"]
            stop = threading.Event()

            def heartbeat():   # kill -9 skips `finally`: the time spent so far is written every minute
                while not stop.wait(60):
                    record(False)
            beat = threading.Thread(target=heartbeat, daemon=True)
            beat.start()
            try:
                fn(out, plan)
                done = True
            finally:
                stop.set()
                beat.join()
                wall = record(done)
            print(f"[{name}] {fmt_s(wall).strip()}", flush=True)
    except UserError as e:
        print(f"paper_table: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"paper_table: interrupted; run the same command again to continue from {out}", file=sys.stderr)
        return 130
    md, doc = table(out, plan, phases)
    write_text(out / "table.md", md)
    write_text(out / "results.json", json.dumps(doc, indent=1))
    print()
    print(md)
    print(f"written: {out / 'table.md'}, {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
