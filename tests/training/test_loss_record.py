"""The logger-independent loss record (`train_loss.csv`) that the sweep's loss curves read."""

from __future__ import annotations

import csv

from come_distill.training.cli import DistillCLI
from come_distill.training.datamodule import CacheDataModule
from come_distill.training.loss_record import LOSS_RECORD, read_loss_records
from come_distill.training.module import DistillModule

from synthetic_cache import make_cache

ARGS = [
    "--seed_everything", "0", "--data.num_workers", "0", "--data.batch_size", "2", "--model.latent_dim", "8",
    "--model.num_pairs", "64",
    "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary",
    "false", "--trainer.limit_val_batches", "0", "--trainer.max_steps", "5",
]


def test_every_step_is_recorded_with_the_logged_loss_whatever_the_logger(tmp_path) -> None:
    cache = make_cache(tmp_path / "cache", counts={"train": 12, "val": 2, "test": 2})
    common = [*ARGS, "--data.cache_dir", str(cache)]

    no_logger = tmp_path / "none"
    DistillCLI(DistillModule, CacheDataModule, args=["fit", *common, "--trainer.logger", "false",
                                                      "--trainer.default_root_dir", str(no_logger)])
    recorded = read_loss_records(no_logger)
    assert sorted(recorded) == [0, 1, 2, 3, 4]  # one row per optimiser step, the step it was logged at

    with_csv = tmp_path / "csv"
    DistillCLI(DistillModule, CacheDataModule, args=[
        "fit", *common, "--trainer.default_root_dir", str(with_csv), "--trainer.log_every_n_steps", "1",
        "--trainer.logger", "lightning.pytorch.loggers.CSVLogger", "--trainer.logger.save_dir", str(with_csv)])
    (metrics,) = with_csv.rglob("metrics.csv")
    with metrics.open(newline="") as f:
        logged = {int(row["step"]): float(row["train/loss"]) for row in csv.DictReader(f) if row.get("train/loss")}
    (record,) = with_csv.rglob(LOSS_RECORD)
    assert record.parent == metrics.parent  # beside the logger's own files, in its version folder
    assert read_loss_records(with_csv) == logged  # the same values the logger got, step by step
    assert read_loss_records(with_csv) == recorded  # and the same run as without a logger (same seed)


def test_a_line_cut_short_is_skipped_and_a_later_folder_wins(tmp_path) -> None:
    (tmp_path / "version_0").mkdir()
    (tmp_path / "version_0" / LOSS_RECORD).write_text("step,loss\n0,1.5\n1,1.25\n2,1.")
    (tmp_path / "version_1").mkdir()
    (tmp_path / "version_1" / LOSS_RECORD).write_text("step,loss\n1,0.75\n2,0.5\n3,")
    assert read_loss_records(tmp_path) == {0: 1.5, 1: 0.75, 2: 0.5}
