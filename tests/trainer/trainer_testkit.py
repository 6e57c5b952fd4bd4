"""Small real datasets and training sets for the trainer tests (synthetic episodes written through the collector)."""
import numpy as np
import pytest
import torch

from collector import Dataset, load_task
from collector.record.synthetic import make_episode

torch.set_num_threads(1)


def _small_images():
    from trainer.trainset import Preprocess
    return Preprocess(image_size=(70, 52), crop=(64, 48))   # a quarter of the paper's pixels: fast tests


SMALL_IMAGES = _small_images()


def staged_episode(ds, spec, n, seed, params=None):
    """An episode with random actions and monotone stage labels (as truth), so every stage occurs."""
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, spec.num_actions, n)
    cuts = np.sort(rng.choice(np.arange(3, n - 3), spec.num_stages - 1, replace=False))
    truth = np.searchsorted(cuts, np.arange(n), side="right")
    return make_episode(ds, spec, actions, truth, params=params, size=(80, 60), seed=seed)


@pytest.fixture(scope="session")
def pouring_ts(tmp_path_factory):
    """root/ds: 3 pouring episodes; root/ts: their training set; root/ts_anchored: with anchored audio pieces."""
    from dataclasses import replace

    from trainer.trainset import BuildOptions, build
    root = tmp_path_factory.mktemp("pouring")
    spec = load_task("pouring")
    with Dataset(root / "ds", create=True) as ds:
        for k in range(3):
            staged_episode(ds, spec, 36, k, {"target_mass_g": "40" if k % 2 == 0 else "60"})
    build(root / "ds", root / "ts", BuildOptions(split=(2, 1), pre=SMALL_IMAGES))
    build(root / "ds", root / "ts_anchored", BuildOptions(split=(2, 1), pre=replace(SMALL_IMAGES, audio_mode="anchored")))
    return root


def tiny(method="msbot", ablate=None, **kw):
    from trainer.config import make_config
    base = dict(model__dim=16, model__heads=2, model__small_width=4, model__param_dim=8, train__batch_size=8,
                train__threads=1, train__max_batches=2, train__epochs=2, train__eval_batch_size=64)
    base.update(kw)
    return make_config(method, ablate, "small", **base)
