"""`come-train`: LightningCLI wiring of the cache DataModule and the distillation module."""

from __future__ import annotations

import importlib
import os
import re
import signal
import sys
import traceback
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import yaml
from jsonargparse import Namespace
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import Callback, ProgressBar
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities.exceptions import SIGTERMException

from come_distill.common.configs import resolve_config_args
from come_distill.common.errors import EXPECTED_ERRORS, UsageError, run_command
from come_distill.evaluation.metrics import current_name, iou_key
from come_distill.predictor import check_finite
from come_distill.training.checkpoints import (
    RunCheckpoint,
    check_matches_cache,
    evaluation_log_dir,
    read_checkpoint,
    recorded_dirpath,
    resolve_ckpt_path,
    resumed_dirpath,
    run_version,
)
from come_distill.training.datamodule import CacheDataModule
from come_distill.training.loss_record import LossRecord
from come_distill.training.module import DistillModule
from come_distill.training.prediction_writer import PredictionWriter
from come_distill.training.progress import StepProgressBar
from come_distill.training.run_files import RunConfig

__all__ = ["TERMINATED", "DistillCLI", "come_train", "main"]

MONITOR = f"val/{iou_key(0.5)}"
MISMATCH_FLAG = "allow_cache_mismatch"
DEFAULT_LOGGER = f"{TensorBoardLogger.__module__}.{TensorBoardLogger.__name__}"
"""What `trainer.logger` true (the default) makes, tensorboard being installed."""
TERMINATED = 128 + signal.SIGTERM
"""Exit code of a run ended by SIGTERM (as shells report it), so that no caller takes it for a finished run."""


class DistillCLI(LightningCLI):
    """LightningCLI with what the features are linked from the cache into the model's hyper-parameters.

    The run's length is set once, `trainer.max_steps`, and linked into `model.max_steps` for the checkpoint.

    `--ckpt_path last` and `best` are found in the run's checkpoint folders (under `default_root_dir`)
    in any process; a resumed fit keeps writing into the checkpoint folder it resumes from and logs into
    its version folder, so its checkpoint callback keeps the run's best and last. An evaluation of a checkpoint
    logs into `{its run}/{stage}/{checkpoint name}`, not a new version. A checkpoint from another cache
    (backbone, layer, target, image size, feature dim) is refused unless `--allow_cache_mismatch true`.
    """

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        for source, target in (
            ("feature_dim", "in_dim"),
            ("layer", "layer"),
            ("target", "target"),
            ("image_size", "image_size"),
            ("segment_length", "segment_length"),
            ("backbone", "backbone"),
            ("provenance", "provenance"),
        ):
            parser.link_arguments(f"data.{source}", f"model.{target}", apply_on="instantiate")
        parser.link_arguments("trainer.max_steps", "model.max_steps", apply_on="parse")
        if self.subclass_mode_data:  # a config's plain `data:` keys are CacheDataModule's, as without a class
            parser.set_defaults({"data": {"class_path": f"{CacheDataModule.__module__}.CacheDataModule"}})
        parser.add_lightning_class_args(RunCheckpoint, "checkpoint")
        parser.set_defaults(
            {
                "checkpoint.monitor": MONITOR,
                "checkpoint.mode": "max",
                "checkpoint.save_last": True,
                "checkpoint.filename": "best-{step}",
                "checkpoint.auto_insert_metric_name": False,
            }
        )
        parser.add_lightning_class_args(PredictionWriter, "predict_writer")
        parser.add_lightning_class_args(LossRecord, "loss_record")
        parser.add_argument(
            f"--{MISMATCH_FLAG}",
            type=bool,
            default=False,
            help="evaluate or resume a checkpoint on a cache of another backbone, layer, target or image size",
        )

    def instantiate_classes(self) -> None:
        """As LightningCLI's; a class that fails to start (a data class named by path, a logger: MLflow's refused file
        store) fails with its own error, naming the class, not inside jsonargparse's union message."""
        try:
            super().instantiate_classes()
        except ValueError as err:
            cause: BaseException | None = err.__cause__ or err.__context__
            while cause is not None and (cause.__cause__ or cause.__context__) is not None:
                cause = cause.__cause__ or cause.__context__
            failed = _constructed_class(cause)
            if cause is None or (failed is None and not self.subclass_mode_data):
                raise
            if isinstance(cause, EXPECTED_ERRORS):
                raise cause from None
            raise UsageError(f"{failed.__name__ if failed else 'a class of the config'} could not start: "
                             f"{str(cause).strip() or type(cause).__name__}") from cause

    def _instantiate_trainer(self, config: dict[str, Any], callbacks: list[Callback]) -> Trainer:
        """As LightningCLI's, with come-train's progress bar (`StepProgressBar`) unless the config names one or turns
        it off."""
        given = config.get("callbacks") or []
        given = given if isinstance(given, list) else [given]
        if config.get("enable_progress_bar") is not False and not any(
                isinstance(c, ProgressBar) for c in [*given, *callbacks]):
            callbacks = [*callbacks, StepProgressBar()]
        return super()._instantiate_trainer(config, callbacks)

    def _stage_config(self) -> Any:
        subcommand = self.config.get("subcommand")
        return self.config[subcommand] if subcommand else self.config

    def parse_arguments(self, parser: LightningArgumentParser, args: Any) -> None:
        """Parse, then resolve `--ckpt_path last|best` in this run's folders and check that the file reads.

        Runs before LightningCLI reads the checkpoint's hyper-parameters; then places the run: a resumed fit in
        the folders it resumes from, an evaluation in its checkpoint's run folder.
        """
        super().parse_arguments(parser, args)
        config, stage = self._stage_config(), self.config.get("subcommand")
        _check_trainer(config.trainer)
        _rename_monitor(config.checkpoint)
        if not stage or config.get("ckpt_path") is None:
            return
        root = Path(config.trainer.default_root_dir or os.getcwd())
        config.ckpt_path = resolve_ckpt_path(config.ckpt_path, root, config.checkpoint.dirpath, stage)
        if not config.ckpt_path:
            return
        ckpt = read_checkpoint(config.ckpt_path)
        if config.checkpoint.dirpath is not None:  # the user's own checkpoint folder: theirs to keep
            return
        if stage == "fit":
            _resume_in_place(config, resumed_dirpath(ckpt, config.ckpt_path, root), root)
            return
        # an evaluation saves nothing; its checkpoint callback takes the folder the state records, so that
        # Lightning does not warn that the folder changed
        config.checkpoint.dirpath = recorded_dirpath(ckpt)
        if config.trainer.get("logger") in (None, True):
            save_dir, name, version = evaluation_log_dir(config.ckpt_path, root, stage)
            config.trainer.logger = _logger(DEFAULT_LOGGER, save_dir, name, version)

    def _check_checkpoint(self) -> None:
        """Refuse a checkpoint trained on another cache than `data.cache_dir`, or one with non-finite weights."""
        config = self._stage_config()
        path = config.get("ckpt_path")
        if path:
            ckpt = read_checkpoint(path)
            data = config.data.get("init_args", config.data)  # a data class_path nests its arguments
            check_matches_cache(ckpt, path, self.model.hparams, data.get("cache_dir") or data.get("data"),
                                allow=config.get(MISMATCH_FLAG, False))
            check_finite({k: v for k, v in ckpt["state_dict"].items() if k.startswith("predictor.")},
                         f"checkpoint {path}")

    before_fit = before_validate = before_test = before_predict = _check_checkpoint


def _constructed_class(error: BaseException | None) -> type | None:
    """The class whose constructor raised `error` (the outermost one, outside jsonargparse), or None."""
    for frame, _ in traceback.walk_tb(error.__traceback__ if error is not None else None):
        owner = frame.f_locals.get("self") if frame.f_code.co_name == "__init__" else None
        if owner is not None and not type(owner).__module__.startswith("jsonargparse"):
            return type(owner)
    return None


def _check_trainer(trainer: Namespace) -> None:
    """Refuse the trainer's counts that Lightning divides by unchecked (0 was a ZeroDivisionError traceback)."""
    counts = {key: trainer.get(key) for key in ("accumulate_grad_batches", "check_val_every_n_epoch",
                                                "val_check_interval")}  # an int interval counts batches
    bad = [f"trainer.{key} must be at least 1, got {value}" for key, value in counts.items()
           if isinstance(value, int) and not isinstance(value, bool) and value < 1]
    if bad:
        raise UsageError("; ".join(bad) + " (check_val_every_n_epoch may be null, val_check_interval a fraction "
                         "of an epoch in (0, 1])")


def _rename_monitor(checkpoint: Namespace) -> None:
    """A monitor named the old way (`val/iou@0.5`, as run configs saved before the rename hold) in today's spelling."""
    monitor = checkpoint.get("monitor")
    if monitor and current_name(monitor) != monitor:
        warnings.warn(f"checkpoint.monitor {monitor} is spelled {current_name(monitor)} now; monitoring that",
                      FutureWarning, stacklevel=2)
        checkpoint.monitor = current_name(monitor)


def _logger(class_path: str, save_dir: str | Path, name: str, version: str | None) -> Namespace:
    """A `trainer.logger` class config."""
    return Namespace(class_path=class_path, init_args=Namespace(save_dir=str(save_dir), name=name, version=version))


def _resume_in_place(config: Namespace, dirpath: str | None, root: Path) -> None:
    """A fit resumed from its own run writes into its checkpoint folder `dirpath` and logs into its version folder.

    The version is set for the default logger and a TensorBoard logger without one, which add event files to it;
    other loggers start a run of their own while the checkpoints still go to `dirpath` (W&B and MLflow runs have
    their own ids; a CSV logger would delete the folder's metrics.csv).
    """
    if dirpath is None:
        return
    config.checkpoint.dirpath = dirpath
    # Lightning's warning about a folder with checkpoints in it is for new runs
    folder = re.escape(os.path.realpath(dirpath))
    warnings.filterwarnings("ignore", f"Checkpoint directory {folder} exists and is not empty")
    logger = config.trainer.get("logger")
    if logger in (None, True):
        logger = _logger(DEFAULT_LOGGER, root, "lightning_logs", None)
    elif not (isinstance(logger, Namespace) and _is_tensorboard(logger.get("class_path"))
              and logger.init_args.get("version") is None):
        return
    version = run_version(dirpath, Path(logger.init_args.save_dir or root) / (logger.init_args.get("name") or ""))
    if version is not None:
        logger.init_args.version = version
        config.trainer.logger = logger


def _is_tensorboard(class_path: str | None) -> bool:
    """Whether a `trainer.logger` class path names TensorBoardLogger (or a subclass)."""
    module, _, name = (class_path or "").rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        return False
    return isinstance(cls, type) and issubclass(cls, TensorBoardLogger)


def names_data_class(args: list[str] | None) -> bool:
    """Whether `args` name the data module's class (`--data CLASS`, `--data.class_path`, a config's data.class_path).

    Only then does come-train parse `data` in subclass mode (e.g. `OnlineDataModule`); otherwise `data.*` are
    `CacheDataModule`'s arguments, as they always were.
    """
    args = list(args or [])
    for i, arg in enumerate(args):
        if arg.startswith(("--data.class_path", "--data=")) or (arg == "--data" and i + 1 < len(args)):
            return True
        config = args[i + 1] if arg == "--config" and i + 1 < len(args) else arg.removeprefix("--config=")
        if arg.startswith("--config") and Path(config).is_file():
            loaded = yaml.safe_load(Path(config).read_text())
            if isinstance(loaded, dict) and isinstance(loaded.get("data"), dict) and "class_path" in loaded["data"]:
                return True
    return False


def come_train(args: list[str] | None = None, cli_class: type[DistillCLI] = DistillCLI) -> DistillCLI:
    """Parse `args` and run them as `come-train` does; the returned CLI's trainer holds the results.

    `data` is a `CacheDataModule` unless the arguments name a data class (`online.OnlineDataModule`).
    """
    args = None if args is None else resolve_config_args(args)  # `--config vggt`: a shipped config by name
    by_class = names_data_class(args)
    try:
        with warnings.catch_warnings():
            # sys.argv stays as it is (DDP starts the other ranks by running it again), so a caller that passes
            # `args` (come-train, come-quickstart, a sweep's worker) gets LightningCLI's warning that both are set
            warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
            # Lightning's own use of torch's deprecated LeafSpec: nothing a user of these commands can act on
            warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")
            return cli_class(
                DistillModule,
                L.LightningDataModule if by_class else CacheDataModule,
                subclass_mode_data=by_class,
                seed_everything_default=0,
                save_config_callback=RunConfig,
                save_config_kwargs={"overwrite": True},
                args=args,
            )
    except SIGTERMException:  # Lightning's, a SystemExit of status 0: a caller would take the run for finished
        print("come-train: ended by SIGTERM; the checkpoint folder's last.ckpt holds the last step saved: resume with "
              "`come-train fit ... --ckpt_path last`", file=sys.stderr)
        raise SystemExit(TERMINATED) from None


def _run(args: list[str]) -> int:
    come_train(args)
    return 0


def main(args: list[str] | None = None) -> int:
    """Entry point of `come-train` (fit, validate, test, predict); bad input ends with a message and exit code 2.

    Besides the shared ones, a KeyError (an unknown registry name such as a loss) and Lightning's
    MisconfigurationException (e.g. `--trainer.accelerator gpu` without a GPU) are bad input here.
    """
    args = sys.argv[1:] if args is None else args
    return run_command("come-train", _run, args, expected=(*EXPECTED_ERRORS, KeyError, MisconfigurationException))


if __name__ == "__main__":
    raise SystemExit(main())
