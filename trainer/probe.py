"""Linear-readout probes: can a small model recover a hidden quantity from what the policy sees?

    probe_pose(trainset, modality, axis) -> {"rmse", "std", "n_train", "n_val"}
    probe(trainset, modality, target) -> the same, for any per-sample value (e.g. the simulator's held mass)

Trains a small CNN (the small configuration's encoder and a linear readout) to regress one value per sample (e.g.
the peg's lateral offset, pose axis 1) from the newest frame of one modality, prepared exactly as the policy's input
(crop, downsampling, depth window), on the training split, and reports the root-mean-square error on the validation
split beside the value's own spread (a probe that learned nothing scores about `std`). Used by the peg observability
test, research/peg_probe.py and research/pour_probe.py.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from torch import nn

from .model import Augment, SmallCNN, prepare_frames
from .trainset import TrainSet


def probe_pose(trainset, modality: str, axis: int, **kw) -> dict:
    ts = trainset if isinstance(trainset, TrainSet) else TrainSet(trainset)
    return probe(ts, modality, np.asarray(ts.a["pose"])[:, axis], **kw)


def probe(trainset, modality: str, target, steps: int = 300, downsample: int = 2, window=None, seed: int = 0,
          width: int = 8, keypoints: bool = True, rows=None, augmented: bool = False) -> dict:
    """`target`: one value per sample of the training set; `rows`: only these samples (both splits), e.g. where the
    value varies at all; `augmented`: train on frames randomly cropped and colour-jittered as the policy's training
    does by default (trainer/model.py Augment), validate on the centre crop."""
    ts = trainset if isinstance(trainset, TrainSet) else TrainSet(trainset)
    kinds = {m: k for m, k, _ in ts.info.modalities}
    kind, channels = kinds[modality], next(c for m, _, c in ts.info.modalities if m == modality)
    pre = replace(ts.pre, downsample=downsample)
    info = replace(ts.info, depth_range_mm=list(window)) if window is not None else ts.info
    newest = np.asarray(ts.a["frame_index"])[:, -1]                # each sample's newest frame
    frames = np.asarray(ts.a[f"frames_{modality}"])[newest]
    target = np.array(target, dtype=np.float32)                    # a writable copy
    split = np.asarray(ts.a["split"]).copy()
    if rows is not None:
        keep = np.zeros(len(split), bool)
        keep[rows] = True
        split[~keep] = 255                                          # in neither split
    # one writable copy of the memory map (torch warns on read-only memory); depth widened to a type torch has
    raw = torch.from_numpy(frames.astype(np.int32 if frames.dtype == np.uint16 else frames.dtype))
    x = prepare_frames(kind, raw, info, pre)                        # [N, C, h, w], centre crop
    jitter = Augment().of(modality) if kind == "image" else None
    y = torch.from_numpy(target)
    tr, va = np.flatnonzero(split == 0), np.flatnonzero(split == 1)
    mu, sd = float(y[tr].mean()), float(y[tr].std()) or 1.0
    torch.manual_seed(seed)
    cnn = SmallCNN(channels, width, keypoints)
    net = nn.Sequential(cnn, nn.Linear(cnn.out_dim, 1))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(seed)
    net.train()
    for _ in range(steps):
        b = torch.from_numpy(tr)[torch.randint(len(tr), (64,), generator=gen)]
        xb = prepare_frames(kind, raw[b], info, pre, True, jitter, gen) if augmented else x[b]
        loss = ((net(xb).squeeze(1) - (y[b] - mu) / sd) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()

    def rmse(rows):
        with torch.no_grad():
            pred = torch.cat([net(x[rows[i:i + 256]]).squeeze(1) for i in range(0, len(rows), 256)]) * sd + mu
        return float((pred - y[rows]).pow(2).mean().sqrt())
    return {"rmse": rmse(va), "std": float(y[va].std()), "train_rmse": rmse(tr), "n_train": len(tr), "n_val": len(va)}
