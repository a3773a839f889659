"""`come-train` end to end on caches whose targets are a learnable function of the features."""

from __future__ import annotations

import copy
import glob
import json
import shutil

import h5py
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from come_distill.baselines import random_scores
from come_distill.data.cache_reader import Cache, SegmentStream
from come_distill.export import load_predictor
from come_distill.export import main as come_export
from come_distill.metrics import MergeMaskIoU
from come_distill.training.cli import DistillCLI
from come_distill.training.module import DistillModule
from come_distill.data.datamodule import CacheDataModule
from reference import reference_file
from synthetic_cache import make_cache

COMMON = [
    "--data.num_workers", "0", "--data.batch_size", "4",
    "--model.latent_dim", "32", "--model.num_pairs", "4096", "--model.lr", "3e-3",
    "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false",
    "--trainer.enable_model_summary", "false", "--trainer.check_val_every_n_epoch", "null",
]


def cli(*args: str) -> DistillCLI:
    return DistillCLI(DistillModule, CacheDataModule, args=[*args])


@pytest.fixture(scope="module")
def learnable_cache(tmp_path_factory):
    return make_cache(tmp_path_factory.mktemp("cache") / "c", "wds", counts={"train": 48, "val": 12, "test": 24})


def random_baseline(cache_dir) -> float:
    metric = MergeMaskIoU()
    gen = torch.Generator().manual_seed(0)
    for item in SegmentStream(Cache(cache_dir), "test", 4, "depth"):
        target = item["target"][None]
        metric.update(random_scores(item["features"][None].float(), generator=gen), target)
    return float(metric.compute()["iou@0.5"])


@pytest.fixture(scope="module")
def ranking_run(learnable_cache, tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    run = cli("fit", "--data.cache_dir", str(learnable_cache), *COMMON, "--trainer.max_steps", "150",
              "--trainer.val_check_interval", "50", "--trainer.default_root_dir", str(root))
    return run, root


def test_ranking_reaches_high_iou_and_beats_random(ranking_run, learnable_cache):
    run, root = ranking_run
    best = run.trainer.checkpoint_callback.best_model_path
    assert best and float(run.trainer.checkpoint_callback.best_model_score) >= 0.85
    tested = cli("test", "--data.cache_dir", str(learnable_cache), *COMMON, "--ckpt_path", best,
                 "--trainer.default_root_dir", str(root / "test"), "--trainer.logger", "false")
    test_iou = float(tested.trainer.callback_metrics["test/iou@0.5"])
    baseline = random_baseline(learnable_cache)
    assert test_iou >= 0.85
    assert baseline < 0.5 and test_iou - baseline > 0.4
    assert float(tested.trainer.callback_metrics["test/spearman"]) > 0.9


def test_tensorboard_has_scalars_and_the_mask_image(ranking_run):
    _, root = ranking_run
    events = glob.glob(str(root / "lightning_logs" / "version_0" / "events.out.tfevents.*"))
    acc = EventAccumulator(events[0], size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    scalars = set(acc.Tags()["scalars"])
    expected = {"train/loss", "train/lr", "val/loss", "val/iou_mean", "val/spearman"}
    expected |= {f"val/iou@{p:g}{s}" for p in (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9) for s in ("", "_ci_low", "_ci_high")}
    assert expected <= scalars
    images = acc.Images("val/merge_masks@0.5")
    assert len(images) == 3 and images[-1].width > images[-1].height > 0
    lr = [e.value for e in acc.Scalars("train/lr")]
    assert lr[0] > lr[-1] > 0  # cosine decay


def test_mse_loss_also_trains(learnable_cache, tmp_path):
    run = cli("fit", "--data.cache_dir", str(learnable_cache), *COMMON, "--model.loss", "mse",
              "--trainer.max_steps", "100", "--trainer.val_check_interval", "100",
              "--trainer.default_root_dir", str(tmp_path), "--trainer.logger", "false")
    assert float(run.trainer.callback_metrics["val/iou@0.5"]) >= 0.75


def test_predict_writes_scores_and_masks(ranking_run, learnable_cache, tmp_path):
    run, _ = ranking_run
    out = tmp_path / "pred.h5"
    cli("predict", "--data.cache_dir", str(learnable_cache), *COMMON, "--ckpt_path",
        run.trainer.checkpoint_callback.best_model_path, "--predict_writer.output", str(out),
        "--trainer.logger", "false", "--trainer.default_root_dir", str(tmp_path))
    with h5py.File(out) as f:
        keys = []
        f.visit(lambda name: keys.append(name) if name.endswith("/scores") else None)
        assert len(keys) == 24
        group = f[keys[0].rsplit("/", 1)[0]]
        assert group["scores"].shape == (4, 9, 12) and group["target"].shape == (4, 9, 12)
        assert group["mask@0.5"].dtype == bool and group["mask@0.5"].shape == (4, 3, 4)
        assert int(group["mask@0.5"][()].sum()) == 24  # round(0.5 * 48 groups)


def test_starts_from_the_reference_come_predictor(tmp_path):
    cache = make_cache(tmp_path / "c1024", counts={"train": 2, "val": 2}, dim=1024)
    path = tmp_path / "come-release"  # the reference release's layout: checkpoint.pth + config.json
    path.mkdir()
    shutil.copy(reference_file("come_vggt_predictor_step2000.pth"), path / "checkpoint.pth")
    shutil.copy(reference_file("come_vggt_predictor_config.json"), path / "config.json")
    run = cli("validate", "--data.cache_dir", str(cache), *COMMON[:4], "--model.init_from", str(path),
              "--trainer.accelerator", "cpu", "--trainer.logger", "false", "--trainer.default_root_dir", str(tmp_path))
    assert 0.0 <= float(run.trainer.callback_metrics["val/iou@0.5"]) <= 1.0
    with pytest.raises(ValueError, match="does not fit this predictor"):
        cli("validate", "--data.cache_dir", str(cache), *COMMON, "--model.init_from", str(path),
            "--trainer.logger", "false", "--trainer.default_root_dir", str(tmp_path))


def test_missing_layer_is_a_clear_error(learnable_cache, tmp_path):
    with pytest.raises(ValueError, match=r"no layer 15; it holds layers \[4\]"):
        cli("fit", "--data.cache_dir", str(learnable_cache), "--data.layer", "15", *COMMON,
            "--trainer.default_root_dir", str(tmp_path))


def test_export_of_a_trained_checkpoint_round_trips(ranking_run, tmp_path):
    run, _ = ranking_run
    best = run.trainer.checkpoint_callback.best_model_path
    features = torch.randn(1, 4, 9, 12, 16)
    trained = DistillModule.load_from_checkpoint(best).predictor.eval()
    rounded = copy.deepcopy(trained)  # the Co-Me format stores bfloat16 weights
    with torch.no_grad():
        for p in rounded.parameters():
            p.copy_(p.to(torch.bfloat16).float())
        expected = {"safetensors": trained(features), "come": rounded(features)}
    for fmt, produced in (("come", "checkpoint.pth"), ("safetensors", "predictor.safetensors")):
        assert come_export([best, "--format", fmt, "--out", str(tmp_path / fmt)]) == 0
        predictor, info = load_predictor(tmp_path / fmt / produced)
        assert info["layer"] == 4 and info["loss"] == "ranking"
        with torch.no_grad():
            torch.testing.assert_close(predictor.eval()(features), expected[fmt], rtol=1e-5, atol=1e-6)
    config = json.loads((tmp_path / "come" / "config.json").read_text())
    assert config["inject_block_idx"] == 3 and config["predictor_dims"] == [16, 32, 1]
