"""One fit-then-test: `come-train fit`, then `come-train test` on the fit's best checkpoint (sweeps and quick start)."""

from __future__ import annotations

import time
from dataclasses import dataclass

from lightning.pytorch import Trainer

from come_distill.common.errors import UsageError
from come_distill.training.cli import come_train

__all__ = ["FitResult", "best_checkpoint", "fit_then_test"]


@dataclass(frozen=True)
class FitResult:
    """What a fit-then-test gives: its test metrics (without the `test/` prefix) and how it got them."""

    steps: int
    best_checkpoint: str
    best_score: float | None
    metrics: dict[str, float]
    fit_time_s: float
    wall_time_s: float


def best_checkpoint(trainer: Trainer) -> tuple[str, float | None]:
    """The fit's best checkpoint and its monitored score; the last checkpoint (no score) when no validation ran."""
    callback = trainer.checkpoint_callback
    path = (callback.best_model_path or callback.last_model_path) if callback is not None else ""
    if not path:
        raise UsageError(
            "come-train fit wrote no checkpoint to test: keep trainer.enable_checkpointing and "
            "checkpoint.save_last true, or let a validation run (trainer.val_check_interval)"
        )
    score = callback.best_model_score
    return path, None if score is None else float(score)


def fit_then_test(args: list[str]) -> FitResult:
    """Run `come-train fit` with `args`, then `come-train test` with the same `args` on its best checkpoint, no logger."""
    start = time.perf_counter()
    fit = come_train(["fit", *args])
    checkpoint, score = best_checkpoint(fit.trainer)
    fit_time = time.perf_counter() - start
    tested = come_train(["test", *args, "--ckpt_path", checkpoint, "--trainer.logger", "false"])
    metrics = {
        k.removeprefix("test/"): float(v) for k, v in tested.trainer.callback_metrics.items() if k.startswith("test/")
    }
    return FitResult(
        steps=fit.trainer.global_step, best_checkpoint=checkpoint, best_score=score, metrics=metrics,
        fit_time_s=fit_time, wall_time_s=time.perf_counter() - start,
    )
