"""Same seed, same result: training curves, and a resumed `come-train fit` equal to an uninterrupted one."""

from __future__ import annotations

import glob

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from come_distill.training.cli import DistillCLI, come_train
from come_distill.training.datamodule import CacheDataModule
from come_distill.training.module import DistillModule

from synthetic_cache import make_cache

RING_DATA = "come_distill.training.batch_ring.RingCacheDataModule"
ARGS = [
    "--data.num_workers", "2", "--data.batch_size", "3", "--data.shuffle_buffer", "8",
    "--model.latent_dim", "16", "--model.num_pairs", "1024",
    "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false",
    "--trainer.accumulate_grad_batches", "2", "--trainer.log_every_n_steps", "1",
    "--trainer.val_check_interval", "1000", "--trainer.check_val_every_n_epoch", "null", "--trainer.limit_val_batches", "0",
    "--checkpoint.monitor", "null", "--checkpoint.every_n_train_steps", "6", "--checkpoint.save_top_k", "-1",
    "--checkpoint.filename", "step{step}",
]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return make_cache(tmp_path_factory.mktemp("det") / "c", counts={"train": 30, "val": 3}, shard_bytes=120_000)


def fit(cache, root, *extra):
    run = DistillCLI(DistillModule, CacheDataModule, args=["fit", "--data.cache_dir", str(cache), *ARGS,
                                                          "--trainer.default_root_dir", str(root), *extra])
    return run.model.predictor.state_dict(), root


def fit_through_the_ring(cache, root, *extra):
    """`fit` with the opt-in ring DataModule, named as a user names it (`--data CLASS`)."""
    run = come_train(["fit", "--data", RING_DATA, "--data.cache_dir", str(cache), *ARGS,
                      "--trainer.default_root_dir", str(root), *extra])
    assert type(run.datamodule).__name__ == "RingCacheDataModule"
    return run.model.predictor.state_dict(), root


def losses(root):
    acc = EventAccumulator(glob.glob(str(root / "lightning_logs" / "version_*" / "events.out.tfevents.*"))[0])
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars("train/loss")]


@pytest.fixture(scope="module")
def uninterrupted(cache, tmp_path_factory):
    return fit(cache, tmp_path_factory.mktemp("full"), "--trainer.max_steps", "12")


def test_same_seed_gives_the_same_loss_curve_and_weights(cache, uninterrupted, tmp_path, monkeypatch):
    weights, root = uninterrupted
    again, root2 = fit(cache, tmp_path, "--trainer.max_steps", "12")
    assert losses(root) == losses(root2) and len(losses(root)) == 12
    for key in weights:
        torch.testing.assert_close(weights[key], again[key], rtol=0, atol=0)
    monkeypatch.setenv("PL_GLOBAL_SEED", "0")  # seed_everything leaves its seed here; undone after the test
    _, root3 = fit(cache, tmp_path / "seed1", "--trainer.max_steps", "12", "--seed_everything", "1", "--data.seed", "1")
    assert losses(root3) != losses(root)


def test_resumed_fit_ends_with_the_same_weights(cache, uninterrupted, tmp_path):
    weights, root = uninterrupted
    middle = glob.glob(str(root / "lightning_logs" / "version_0" / "checkpoints" / "step6.ckpt"))[0]
    resumed, _ = fit(cache, tmp_path, "--trainer.max_steps", "12", "--ckpt_path", middle)
    for key in weights:
        torch.testing.assert_close(resumed[key], weights[key], rtol=1e-5, atol=1e-6)



def test_batch_ring_trains_to_the_same_weights_and_resumes(cache, uninterrupted, tmp_path):
    weights, root = uninterrupted
    ringed, ring_root = fit_through_the_ring(cache, tmp_path / "ring", "--trainer.max_steps", "12")
    assert losses(ring_root) == losses(root)
    for key in weights:
        torch.testing.assert_close(ringed[key], weights[key], rtol=0, atol=0)
    middle = glob.glob(str(ring_root / "lightning_logs" / "version_0" / "checkpoints" / "step6.ckpt"))[0]
    resumed, _ = fit_through_the_ring(cache, tmp_path / "resumed", "--trainer.max_steps", "12", "--ckpt_path", middle)
    for key in weights:
        torch.testing.assert_close(resumed[key], weights[key], rtol=1e-5, atol=1e-6)
