"""The action frequencies a policy's logits are adjusted by (post-hoc logit adjustment): those of the training
samples as demonstrated, and as the loss weights made them, over all samples and per stage. train.py records them
in a run's config.json; infer.py acts on them (EvalConfig.prior_correction, prior_by)."""
from __future__ import annotations

import numpy as np
import torch

from .config import RunConfig
from .trainset import TrainSet


def log_prior(ts: TrainSet, idx, num_actions: int) -> torch.Tensor:
    """log of the training set's action frequencies (add-one smoothed), for logit adjustment."""
    counts = np.bincount(np.asarray(ts.a["action"][idx], np.int64), minlength=num_actions) + 1.0
    return torch.from_numpy(np.log(counts / counts.sum())).float()


def action_priors(ts: TrainSet, idx, cfg: RunConfig) -> dict:
    """log frequencies of the actions in the training samples idx, as they occur ("raw") and as the loss weighs
    them ("trained": the onset and stop weights). A policy's probabilities learn the weighted frequencies, so a
    stage-ending action drawn from them comes early; EvalConfig.prior_correction moves them back (post-hoc logit
    adjustment, Menon et al. 2021). The balanced drawing (train.balance) is left in: undone as well, it made the
    pouring's rare x+ corrections rarer and the aligning worse (docs/policy-log.md, "Drawn too early").
    "by_stage": the same per stage the decision is taken in (the previous step's stage), S rows of A: the weight
    falls on one action per stage (pouring's first phi- while aligning, first hold while tilting, first phi+ while
    holding), which the frequencies over all samples dilute (phi+ 2.6x) or miss (phi- ~1x)."""
    lc, A, S = cfg.loss, ts.info.num_actions, ts.info.num_stages
    idx = np.asarray(idx, np.int64)
    action = np.asarray(ts.a["action"][idx], np.int64)
    prior = log_prior(ts, idx, A)
    onset = (np.asarray(ts.a["since_start"][idx]) == 0) & (np.asarray(ts.a["stage_prev"][idx]) >= 0)
    w = np.where(onset, lc.onset_weight, 1.0)
    w = np.where(ts.stop[idx], np.maximum(w, lc.stop_weight), w)   # as loss_fn: the stop weight is a floor
    context = np.where(onset, ts.a["stage_prev"][idx], ts.a["stage"][idx]).astype(np.int64)

    def log_freq(m, weights=None):   # add-one smoothed (one mean weight per action), as log_prior
        c = np.bincount(action[m], weights=None if weights is None else weights[m], minlength=A)
        c = c + (1.0 if weights is None else (weights[m].mean() if m.any() else 1.0))
        return np.log(c / c.sum()).tolist()

    every = np.ones(len(idx), bool)
    return {"raw": prior.tolist(), "trained": log_freq(every, w),
            "by_stage": {"raw": [log_freq(context == s) for s in range(S)],
                         "trained": [log_freq(context == s, w) for s in range(S)]}}
