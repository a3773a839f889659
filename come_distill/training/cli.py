"""`come-train`: LightningCLI wiring of the cache DataModule and the distillation module."""

from __future__ import annotations

from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from ..data.datamodule import CacheDataModule
from .module import DistillModule
from .prediction_writer import PredictionWriter

__all__ = ["DistillCLI", "come_train", "main"]

MONITOR = "val/iou@0.5"


class DistillCLI(LightningCLI):
    """LightningCLI with what the features are linked from the cache into the model's hyper-parameters."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        for source, target in (
            ("feature_dim", "in_dim"),
            ("layer", "layer"),
            ("target", "target"),
            ("image_size", "image_size"),
            ("segment_length", "segment_length"),
            ("backbone", "backbone"),
        ):
            parser.link_arguments(f"data.{source}", f"model.{target}", apply_on="instantiate")
        parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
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


def come_train(args: list[str] | None = None, cli_class: type[DistillCLI] = DistillCLI) -> DistillCLI:
    """Parse `args` and run them as `come-train` does; the returned CLI's trainer holds the results."""
    return cli_class(
        DistillModule,
        CacheDataModule,
        seed_everything_default=0,
        save_config_kwargs={"overwrite": True},
        args=args,
    )


def main(args: list[str] | None = None) -> None:
    """Entry point of `come-train` (fit, validate, test, predict)."""
    come_train(args)


if __name__ == "__main__":
    main()
