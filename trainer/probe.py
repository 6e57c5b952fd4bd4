"""Linear-readout probes: can a small model recover a hidden quantity from what the policy sees?

    probe_pose(trainset, modality, axis) -> {"rmse", "std", "n_train", "n_val"}

Trains a small CNN (the small configuration's encoder and a linear readout) to regress one proprioception axis (e.g.
the peg's lateral offset, pose axis 1) from the newest frame of one modality, prepared exactly as the policy's input
(crop, downsampling, depth window), on the training split, and reports the root-mean-square error on the validation
split beside the axis' own spread (a probe that learned nothing scores about `std`). Used by the peg observability
test and bench/peg_probe.py.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from torch import nn

from .model import SmallCNN, prepare_frames
from .trainset import TrainSet


def probe_pose(trainset, modality: str, axis: int, steps: int = 300, downsample: int = 2, window=None,
               seed: int = 0, width: int = 8, keypoints: bool = True) -> dict:
    ts = trainset if isinstance(trainset, TrainSet) else TrainSet(trainset)
    kinds = {m: k for m, k, _ in ts.info.modalities}
    kind, channels = kinds[modality], next(c for m, _, c in ts.info.modalities if m == modality)
    pre = replace(ts.pre, downsample=downsample)
    info = replace(ts.info, depth_range_mm=list(window)) if window is not None else ts.info
    frames = np.asarray(ts.a[f"frames_{modality}"])
    target = np.asarray(ts.a["pose"])[:, axis].astype(np.float32)
    split = np.asarray(ts.a["split"])
    # one writable copy of the memory map (torch warns on read-only memory); depth widened to a type torch has
    x = torch.from_numpy(frames.astype(np.int32 if frames.dtype == np.uint16 else frames.dtype))
    x = prepare_frames(kind, x, info, pre)                          # [N, C, h, w], centre crop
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
        loss = ((net(x[b]).squeeze(1) - (y[b] - mu) / sd) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()

    def rmse(rows):
        with torch.no_grad():
            pred = torch.cat([net(x[rows[i:i + 256]]).squeeze(1) for i in range(0, len(rows), 256)]) * sd + mu
        return float((pred - y[rows]).pow(2).mean().sqrt())
    return {"rmse": rmse(va), "std": float(y[va].std()), "train_rmse": rmse(tr), "n_train": len(tr), "n_val": len(va)}
