"""Any Lightning logger: come-train's mask-image grid goes through TensorBoard's, MLflow's and W&B's image APIs,
and into the CSV logger's folder as a PNG."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from come_distill.training.cli import come_train

from synthetic_cache import make_cache

COMMON = [
    "--data.num_workers", "0", "--data.batch_size", "4", "--model.latent_dim", "8", "--model.num_pairs", "256",
    "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary",
    "false", "--trainer.check_val_every_n_epoch", "null", "--trainer.max_steps", "4", "--trainer.val_check_interval",
    "2", "--trainer.num_sanity_val_steps", "0", "--checkpoint.monitor", "null", "--checkpoint.save_last", "false",
]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return make_cache(tmp_path_factory.mktemp("cache") / "c", "wds", counts={"train": 8, "val": 2, "test": 2})


def fit(cache, root, logger: dict) -> None:
    come_train(["fit", "--data.cache_dir", str(cache), *COMMON, "--trainer.default_root_dir", str(root),
                "--trainer.logger", json.dumps(logger)])


def decoded(path) -> np.ndarray:
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def test_csv_logger_gets_a_png_per_validation(cache, tmp_path):
    csv_logger = {"class_path": "lightning.pytorch.loggers.CSVLogger", "init_args": {"save_dir": str(tmp_path)}}
    fit(cache, tmp_path, csv_logger)
    images = sorted((tmp_path / "lightning_logs" / "version_0" / "images").glob("*.png"))
    assert [p.name for p in images] == ["val_merge_masks@0.5-step2.png", "val_merge_masks@0.5-step4.png"]
    assert decoded(images[-1]).shape[2] == 3


def test_mlflow_file_store_holds_the_image(cache, tmp_path, monkeypatch):
    pytest.importorskip("mlflow")
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")  # MLflow 3 keeps the local file store behind this
    uri = (tmp_path / "mlruns").as_uri()
    fit(cache, tmp_path, {"class_path": "lightning.pytorch.loggers.MLFlowLogger",
                          "init_args": {"tracking_uri": uri, "experiment_name": "come"}})
    logged = [p for p in (tmp_path / "mlruns").rglob("*.png") if "merge_masks" in str(p)]
    assert logged and decoded(logged[0]).ndim == 3


def test_wandb_offline_run_holds_the_image(cache, tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    fit(cache, tmp_path, {"class_path": "lightning.pytorch.loggers.WandbLogger",
                          "init_args": {"save_dir": str(tmp_path), "offline": True, "project": "come"}})
    import wandb

    wandb.finish()
    logged = list((tmp_path / "wandb").rglob("media/images/**/*.png"))
    assert logged and decoded(logged[0]).ndim == 3
