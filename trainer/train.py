"""Training: one loop for every method, seeded, checkpointed every epoch, resumable, DDP under torchrun.

A run directory holds
  config.json      everything needed to rebuild the model and its inputs (configs, TaskInfo, preprocessing, spec)
  checkpoint.pt    the last finished epoch: model, optimizer, scheduler, RNG states (written atomically)
  best.pt          the weights with the best validation score (`select`: the stage-ending decisions' onset error
                   by default, trainer/metrics.py; the last epoch's when there is no val split)
  metrics.jsonl    one line per epoch: train and validation loss, action accuracy, stage accuracy, lr; validation
                   per-action recall, balanced accuracy, onset errors
Randomness (shuffling, crops, jitter, blur) is drawn from generators seeded by (seed, epoch), so a resumed run repeats
exactly what an uninterrupted one does.
"""
from __future__ import annotations

import io
import json
import math
import os
import random
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from collector import UserError
from collector.format.atomic import write_bytes, write_text
from collector.progress import progress

from .config import RunConfig, TrainConfig, check, check_device
from .model import arithmetic, build_model, cpu_bf16_native, loss_fn, prepare, progress_error, resolve_precision
from .priors import action_priors, log_prior
from .trainset import TrainSet


# ---------------------------------------------------------------- distributed

class Dist:
    """torch.distributed when launched by torchrun (WORLD_SIZE set), else a single process."""

    def __init__(self, device: str):
        self.enabled = "WORLD_SIZE" in os.environ
        self.rank, self.world = 0, 1
        self.device = device
        if not self.enabled:
            return
        import torch.distributed as dist
        self.rank, self.world = int(os.environ.get("RANK", 0)), int(os.environ["WORLD_SIZE"])
        if device.startswith("cuda"):
            self.device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
            torch.cuda.set_device(self.device)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.enabled:
            import torch.distributed as dist
            t = t.to(self.device)
            dist.all_reduce(t)
        return t

    def barrier(self):
        if self.enabled:
            import torch.distributed as dist
            dist.barrier()

    def close(self):
        if self.enabled:
            import torch.distributed as dist
            if dist.is_initialized():
                dist.destroy_process_group()


# ---------------------------------------------------------------- the loop

def epoch_generator(seed: int, epoch: int) -> torch.Generator:
    """Seeds everything random in an epoch from (seed, epoch), so resuming repeats it exactly."""
    s = seed * 1_000_003 + epoch
    torch.manual_seed(s)
    np.random.seed(s % (1 << 32))
    random.seed(s)
    return torch.Generator().manual_seed(s)


def to_device(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def batches(idx: np.ndarray, size: int, limit: int | None = None):
    out = [idx[i:i + size] for i in range(0, len(idx), size)]
    return out[:limit] if limit else out


def run_batch(model, ts: TrainSet, idx, cfg: RunConfig, device, train: bool, gen=None, log_prior=None,
              preds: list | None = None):
    batch = prepare(to_device(ts.batch(idx), device), ts.info, ts.pre, train, cfg.augment if train else None, gen)
    dtype = resolve_precision(cfg.train.precision, torch.device(device))
    with torch.autocast(torch.device(device).type, dtype=dtype, enabled=dtype != torch.float32):
        out = model(batch)
        loss, parts = loss_fn(out, batch, cfg.loss, log_prior)
    out = {k: v.float() if torch.is_tensor(v) else v for k, v in out.items()}
    pred = out["logits"].argmax(1)
    stats = {"n": len(idx), "loss": float(loss.detach()) * len(idx), "acc": int((pred == batch["action"]).sum())}
    if out["gate"] is not None:
        stats["stage_acc"] = int((out["gate"].argmax(1) == batch["stage"]).sum())
    if out.get("progress") is not None:   # its error in steps, over the samples with a next stage
        total, n = progress_error(out, batch, cfg.loss.progress_cap)
        stats["progress_err"] = float(total.detach()) * cfg.loss.progress_cap
        stats["progress_n"] = int(n)
    if preds is not None:
        preds.append((batch["index"].cpu().numpy(), pred.cpu().numpy()))
    return loss, stats


def summarise(total: dict) -> dict:
    n = max(1, total.get("n", 0))
    out = {"loss": total.get("loss", 0.0) / n, "acc": total.get("acc", 0) / n}
    if "stage_acc" in total:
        out["stage_acc"] = total["stage_acc"] / n
    if total.get("progress_n"):
        out["progress_err"] = total["progress_err"] / total["progress_n"]
    return out


def add(total: dict, stats: dict):
    for k, v in stats.items():
        total[k] = total.get(k, 0) + v


@torch.no_grad()
def evaluate(model, ts: TrainSet, idx, cfg: RunConfig, device) -> dict:
    """Loss and accuracies over `idx`, and the stage-ending decisions' metrics (trainer/metrics.py)."""
    from .metrics import decision_metrics
    model.eval()
    total, preds = {}, []
    for b in batches(idx, cfg.train.eval_batch_size):
        add(total, run_batch(model, ts, b, cfg, device, False, preds=preds)[1])
    rows = np.concatenate([r for r, _ in preds])
    pred = np.concatenate([p for _, p in preds])
    a = ts.a
    names = [x.name for x in ts.spec.actions]
    return {**summarise(total), **decision_metrics(a["action"][rows], a["stage"][rows], a["episode"][rows],
                                                   a["step"][rows], pred, names, list(ts.spec.stages), ts.spec.hold.id)}


def balanced_weights(ts: TrainSet, idx, prior: torch.Tensor, balance: float, by: str = "action") -> torch.Tensor:
    """Per training sample: frequency(its action)^-balance, the drawing weights of balanced sampling; by
    "stage_action", the frequency of its (stage, action) pair, so an action rare within one stage (pouring's nudge,
    one phi- while holding) is drawn as often as one rare overall."""
    action = np.asarray(ts.a["action"][idx], np.int64)
    if by == "action":
        return torch.exp(-balance * prior)[torch.from_numpy(action)].double()
    pair = np.asarray(ts.a["stage"][idx], np.int64) * ts.info.num_actions + action
    _, inverse, counts = np.unique(pair, return_inverse=True, return_counts=True)
    return torch.from_numpy((counts / counts.sum()) ** -balance)[torch.from_numpy(inverse.ravel())].double()


ROLLOUT_SEED = 50_000   # training seed s rolls out episodes 50_000 + 100 s + k: apart from the demonstrations' seeds
#   (1000 per setting) and from `msbot eval`'s (10_000 on)


def rollout_config(tc: TrainConfig, epoch: int = 0, device="cpu"):
    """The EvalConfig of an epoch's rollouts (closed_loop checks it; train() before the first epoch)."""
    from .evaluate import EvalConfig
    return EvalConfig(episodes=max(tc.rollouts, 1), seed=ROLLOUT_SEED + 100 * tc.seed, device=str(device),
                      name=f"epoch-{epoch}", max_seconds=tc.rollout_seconds, decoding="train.rollout_decoding",
                      **tc.rollout_decoding)


def rollout_scores(metrics: dict) -> dict:
    """The rollouts' mean scores in an epoch's metrics (rollout_error_g -> error_g); empty for an epoch without."""
    return {k[len("rollout_"):]: v for k, v in metrics.items() if k.startswith("rollout_")}


def rollout_score(scores: dict) -> float:
    """Higher is better: the negated mean of the simulator's error scores where it reports any (pouring: error_g),
    else the success rate (the peg)."""
    errors = [v for k, v in scores.items() if k.startswith("error")]
    return -float(np.mean(errors)) if errors else float(scores.get("success", 0.0))


def selection_score(metrics: dict, select: str) -> float:
    """Higher is better: the negated validation onset error (`decisions`: plus the stop error), the rollouts'
    score, or the validation accuracy (training accuracy without a validation split). An epoch without rollouts
    (the warm-up) never beats one with them."""
    if select == "rollout":
        scores = rollout_scores(metrics)
        return rollout_score(scores) if scores else -math.inf
    if select == "decisions" and "val_stop_err" in metrics:
        return -metrics["val_onset_err"] - metrics["val_stop_err"] + 1e-3 * metrics["val_balanced_acc"]
    if select in ("onset", "decisions") and "val_onset_err" in metrics:
        return -metrics["val_onset_err"] + 1e-3 * metrics["val_balanced_acc"]
    return metrics.get("val_acc", metrics["train_acc"])


def stage_sample(stages: np.ndarray, idx: np.ndarray, per_stage: int | None) -> np.ndarray:
    """At most `per_stage` of `idx` from each stage, evenly spread over it (deterministic: a resumed run picks the
    same ones, and no random draw is taken from training's generators)."""
    if per_stage is None:
        return idx
    parts = []
    for s in np.unique(stages[idx]):
        of_s = idx[stages[idx] == s]
        if len(of_s) > per_stage:
            of_s = of_s[np.linspace(0, len(of_s) - 1, per_stage).round().astype(int)]
        parts.append(of_s)
    return np.sort(np.concatenate(parts))


@torch.no_grad()
def stage_means(model, ts: TrainSet, idx, cfg: RunConfig, device, dist: Dist):
    """Per-stage mean of the state token over training samples (no augmentation; at most cfg.train.stage_samples
    a stage, in training's arithmetic), summed over all ranks."""
    model.eval()
    S, D = model.S, model.D
    sums = torch.zeros(S, D, dtype=torch.float64, device=device)
    counts = torch.zeros(S, dtype=torch.float64, device=device)
    idx = stage_sample(np.asarray(ts.a["stage"]), np.asarray(idx), cfg.train.stage_samples)
    dtype = resolve_precision(cfg.train.precision, torch.device(device))
    for b in batches(idx, cfg.train.eval_batch_size):
        batch = prepare(to_device(ts.batch(b), device), ts.info, ts.pre, False)
        with torch.autocast(torch.device(device).type, dtype=dtype, enabled=dtype != torch.float32):
            z = model(batch)["state"].double()
        sums.index_add_(0, batch["stage"], z)
        counts.index_add_(0, batch["stage"], torch.ones_like(batch["stage"], dtype=torch.float64))
    sums, counts = dist.sum(sums), dist.sum(counts)
    return (sums / counts.clamp(min=1).unsqueeze(1)).float(), counts > 0


class WeightAverage:
    """An exponential moving average of a model's weights (Polyak averaging, as diffusion_policy keeps one): the
    policy of the last few hundred batches, not of the last one, whose closed-loop behaviour swings from batch to
    batch. Early updates use a smaller decay, (1 + n) / (10 + n), so the average does not keep the initial weights."""

    def __init__(self, model: torch.nn.Module, decay: float):
        import copy
        if not 0 < decay < 1:
            raise UserError(f"train.ema {decay}: must be above 0 and below 1")
        self.model, self.decay, self.updates = copy.deepcopy(model).eval(), decay, 0
        # (name, average, live) once: state-dict tensors share storage with the modules, and both models are
        # only ever updated in place (optimiser steps, load_state_dict)
        live = model.state_dict()
        self.pairs = [(k, a, live[k]) for k, a in self.model.state_dict().items()]

    @torch.no_grad()
    def update(self):
        """After an optimiser step of the model it averages."""
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        for _, avg, now in self.pairs:
            if avg.is_floating_point():
                avg.lerp_(now, 1 - d)
            else:
                avg.copy_(now)      # counters and flags (BatchNorm's batches seen, MS-Bot's stage_ready)

    @torch.no_grad()
    def take(self, prefix: str):
        """Copy the weights under `prefix` as they are now (the stage tokens, set once after the warm-up)."""
        for k, avg, now in self.pairs:
            if k.startswith(prefix):
                avg.copy_(now)

    def state(self) -> dict:
        return {"model": self.model.state_dict(), "updates": self.updates}

    def load(self, state: dict):
        self.model.load_state_dict(state["model"])
        self.updates = state["updates"]


def save_torch(path: Path, obj):
    buf = io.BytesIO()
    torch.save(obj, buf)
    write_bytes(path, buf.getvalue())


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def run_config_json(cfg: RunConfig, ts: TrainSet, machine: dict) -> dict:
    return {"format": "msbot-run/1", **cfg.to_dict(), "trainset": str(ts.root.resolve()), "task": ts.info.name,
            "machine": machine,
            "info": asdict(ts.info), "preprocess": asdict(ts.pre), "spec": ts.manifest["spec"],
            "action_prior": action_priors(ts, ts.indices("train"), cfg),
            "episodes": [{k: e[k] for k in ("id", "checksum", "split", "label_revision", "label_source")}
                         for e in ts.manifest["episodes"]]}


def train(trainset: str | Path, out: str | Path, cfg: RunConfig, resume: bool = False, quiet: bool = False) -> dict:
    """Train (or resume) a run; returns the last epoch's metrics."""
    out = Path(out)
    check_device(cfg.train.device)
    check(cfg)
    ts = TrainSet(trainset)
    if cfg.train.rollouts:   # a decoding the task cannot take stops the run before it trains
        from .evaluate import check_decoding
        check_decoding(rollout_config(cfg.train), ts.spec)
    views = {m for m, kind, _ in ts.info.modalities if kind in ("image", "depth")}   # what the crop moves
    # the task's fixed cameras unless augment.fixed names others (or none, []): no crop and no colour jitter
    cfg.augment.fix(ts.info.fixed_cameras if cfg.augment.fixed is None else cfg.augment.fixed)
    for m in cfg.augment.fixed:
        if m not in views:
            raise UserError(f"augment.fixed {m!r}: not a camera modality of {ts.root} ({', '.join(sorted(views))})")
    ckpt_path = out / "checkpoint.pt"
    state = None
    if ckpt_path.exists():
        if not resume:
            raise UserError(f"{out}: holds a run already; pass --resume to continue it or choose a new directory")
        saved = RunConfig.from_dict(json.loads((out / "config.json").read_text()))
        for name in ("method", "ablate", "encoder", "dim"):
            if getattr(saved.model, name) != getattr(cfg.model, name):
                raise UserError(f"{out}: was trained with {name}={getattr(saved.model, name)!r}, "
                                f"not {getattr(cfg.model, name)!r}")
        saved.train.epochs, saved.train.device = cfg.train.epochs, cfg.train.device
        cfg = saved
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    elif out.exists() and any(out.iterdir()) and not resume:
        raise UserError(f"{out}: exists and is not empty; choose a new directory")

    ts.pre = replace(ts.pre, downsample=cfg.model.downsample)   # the run's input size, saved in its config.json
    tc = cfg.train
    torch.set_num_threads(tc.threads or max(1, len(os.sched_getaffinity(0))))
    dist = Dist(tc.device)
    device = torch.device(dist.device)
    try:
        dtype = resolve_precision(tc.precision, device)   # a bad --precision fails here, in one line
        torch.manual_seed(tc.seed)
        model = build_model(ts.info, cfg.model, ts.pre.frames).to(device)
        optim = torch.optim.Adam(model.parameters(), lr=tc.lr)
        sched = torch.optim.lr_scheduler.StepLR(optim, step_size=tc.lr_step, gamma=tc.lr_gamma)
        start, best = 0, -math.inf
        ema = WeightAverage(model, tc.ema) if tc.ema else None
        if state is not None:
            model.load_state_dict(state["model"])
            if ema is not None:
                ema.load(state["ema"])
            optim.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
            start, best = state["epoch"], state["best"]
            torch.set_rng_state(state["rng"]["torch"])
            np.random.set_state(state["rng"]["numpy"])
            random.setstate(state["rng"]["python"])
        net = model
        if dist.enabled:
            from torch.nn.parallel import DistributedDataParallel
            net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                          find_unused_parameters=True)   # stage tokens sit unused during warm-up
        if dist.main:
            out.mkdir(parents=True, exist_ok=True)
            run_json = run_config_json(cfg, ts, arithmetic(dtype, device))
            write_text(out / "config.json", json.dumps(run_json, indent=1))
            _trim_metrics(out / "metrics.jsonl", start)
        train_idx, val_idx = ts.indices("train"), ts.indices("val")
        if tc.val_episodes and len(val_idx):
            eps = np.unique(np.asarray(ts.a["episode"][val_idx]))
            keep = eps[np.linspace(0, len(eps) - 1, min(tc.val_episodes, len(eps))).round().astype(int)]
            val_idx = val_idx[np.isin(np.asarray(ts.a["episode"][val_idx]), keep)]
        if not len(train_idx):
            raise UserError(f"{ts.root}: has no training samples")
        has_stage = cfg.model.method == "msbot" and cfg.model.stage
        if dtype == torch.bfloat16 and device.type == "cpu" and not cpu_bf16_native() and dist.main and not quiet:
            print("msbot train: note: this CPU has no native bf16 (AVX512-BF16/AMX): bf16 is emulated, about 10x "
                  "slower than fp32 (research/bf16_cost.py)", file=sys.stderr)
        prior = log_prior(ts, train_idx, ts.info.num_actions).to(device)
        sample_weights = balanced_weights(ts, train_idx, prior.cpu(), tc.balance, tc.balance_by) if tc.balance else None
        metrics = {}
        with progress(enabled=dist.main and not quiet) as bar:
            task = bar.add_task("training", total=max(0, tc.epochs - start), status="")
            for epoch in range(start, tc.epochs):
                gen = epoch_generator(tc.seed, epoch)
                order = _order(train_idx, gen, dist, tc.seed, epoch, sample_weights)
                net.train()
                total = {}
                plan = batches(order, tc.batch_size, tc.max_batches)
                inner = bar.add_task(f"epoch {epoch + 1}/{tc.epochs}", total=len(plan), status="")
                for b in plan:
                    loss, stats = run_batch(net, ts, b, cfg, device, True, gen, prior)
                    optim.zero_grad(set_to_none=True)
                    loss.backward()
                    optim.step()
                    if ema is not None:
                        ema.update()
                    add(total, stats)
                    bar.update(inner, advance=1, status=_status(summarise(total)))
                bar.remove_task(inner)
                if has_stage and epoch + 1 == tc.warmup_epochs:
                    model.set_stage_tokens(*stage_means(model, ts, train_idx, cfg, device, dist))
                    if ema is not None:
                        ema.take("stage_")
                sched.step()
                train_m = summarise({k: float(dist.sum(torch.tensor(float(v))).item()) for k, v in total.items()})
                metrics = {"epoch": epoch + 1, "lr": optim.param_groups[0]["lr"],
                           **{f"train_{k}": v for k, v in train_m.items()}}
                if dist.main:
                    policy = ema.model if ema is not None else model      # what validation and inference use
                    if len(val_idx):
                        metrics.update({f"val_{k}": v for k, v in evaluate(policy, ts, val_idx, cfg, device).items()})
                    if tc.rollouts and (epoch + 1 > tc.warmup_epochs or epoch + 1 == tc.epochs):
                        bar.update(task, status=f"epoch {epoch + 1}: rollouts in the simulator")
                        metrics.update({f"rollout_{k}": v for k, v in
                                        rollouts(out, policy, ts, tc, epoch + 1, device,
                                                 run_json["action_prior"]).items()})
                    score = selection_score(metrics, tc.select)
                    with open(out / "metrics.jsonl", "a") as f:
                        f.write(json.dumps(metrics) + "\n")
                    # the warm-up's model is never best.pt when epochs follow it: MS-Bot's stage tokens are set
                    # after its training, so it is validated with a query its head never learnt from, and any
                    # method is still half-trained there (pouring, seeds 0-9: the two runs whose noisy validation
                    # chose it failed nearly every pour, 33.0 and 31.1 g; their last epochs 3.4 and 4.4 g)
                    eligible = epoch + 1 > tc.warmup_epochs or tc.epochs <= tc.warmup_epochs
                    if eligible and score >= best:
                        best = score
                        save_torch(out / "best.pt", {"model": policy.state_dict(), "epoch": epoch + 1,
                                                     "metrics": metrics})
                    save_torch(ckpt_path, {"epoch": epoch + 1, "best": best, "model": model.state_dict(),
                                           "optimizer": optim.state_dict(), "scheduler": sched.state_dict(),
                                           "rng": rng_state(), "config": cfg.to_dict(),
                                           **({"ema": ema.state()} if ema is not None else {})})
                    bar.update(task, advance=1, status=_status(metrics))
                dist.barrier()
        return metrics
    finally:
        dist.close()


def rollouts(out: Path, model, ts: TrainSet, tc: TrainConfig, epoch: int, device, action_prior: dict) -> dict:
    """The epoch's policy in closed loop (trainer/evaluate.py): `tc.rollouts` episodes per setting, the same
    episodes every epoch, recorded in RUN/rollouts/epoch-N; returns the mean of every score. action_prior: the run's
    config.json "action_prior", for a decoding with a prior correction."""
    from .evaluate import evaluate as closed_loop
    from .infer import Policy
    where = out / "rollouts" / f"epoch-{epoch}"
    if (where / "results.json").exists():   # an epoch redone after a crash: its first rollouts are kept aside
        where.rename(where.with_name(f"{where.name}.superseded-{time.strftime('%Y%m%d-%H%M%S')}"))
    policy = Policy(model, ts.info, ts.pre, ts.spec, str(device), action_prior=action_prior)
    r = closed_loop(out, rollout_config(tc, epoch, device), quiet=True, policy=policy, out=where)
    return {k: v["mean"] for k, v in r["overall"]["scores"].items()}


def _order(train_idx, gen, dist: Dist, seed: int, epoch: int, weights=None) -> np.ndarray:
    """This epoch's sample order: a permutation (split between ranks), or with weights, draws with replacement
    (each rank its own)."""
    if weights is not None:
        n = len(train_idx) // dist.world
        g = torch.Generator().manual_seed(int(gen.initial_seed()) * 131 + dist.rank)
        return train_idx[torch.multinomial(weights, n, replacement=True, generator=g).numpy()]
    if dist.enabled:
        from torch.utils.data import DistributedSampler
        sampler = DistributedSampler(range(len(train_idx)), dist.world, dist.rank, shuffle=True, seed=seed)
        sampler.set_epoch(epoch)
        return train_idx[np.fromiter(iter(sampler), np.int64)]
    return train_idx[torch.randperm(len(train_idx), generator=gen).numpy()]


def _status(m: dict) -> str:
    def get(k):
        return m.get(k, m.get(f"train_{k}"))
    s = f"loss {get('loss'):.3f} acc {get('acc'):.2f}"
    if get("stage_acc") is not None:
        s += f" stage {get('stage_acc'):.2f}"
    if "val_acc" in m:
        s += (f" | val acc {m['val_acc']:.2f} bal {m['val_balanced_acc']:.2f} onset {m['val_onset_err']:.1f}"
              f" stop {m['val_stop_err']:.1f}")
    rollout = rollout_scores(m)
    if rollout:
        s += " | rollouts " + " ".join(f"{k} {v:.2f}" for k, v in rollout.items())
    return s


def _trim_metrics(path: Path, start: int):
    """Drop lines of epochs that a resume will redo (written before a crash that lost their checkpoint)."""
    if not path.exists():
        return
    keep = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line)["epoch"] <= start]
    write_text(path, "".join(line + "\n" for line in keep))
