"""One sweep run: `come-train fit`, then `come-train test` with its best checkpoint, then result.json.

Usage: ``python -m come_distill.sweep.worker RUN_DIR COME_TRAIN_ARGS...`` (the arguments without a subcommand).
result.json is written last, atomically: its presence marks the run finished.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from come_distill.training.cli import come_train

__all__ = ["FINGERPRINT_ENV", "RESULT", "main", "read_result", "train_and_test"]

RESULT = "result.json"
FINGERPRINT_ENV = "COME_SWEEP_FINGERPRINT"
"""Where the runner passes the run's config fingerprint, which result.json records."""


def read_result(run_dir: Path) -> dict[str, Any] | None:
    """A finished run's result.json, or None when the run has not finished."""
    path = run_dir / RESULT
    return json.loads(path.read_text()) if path.is_file() else None


def train_and_test(run_dir: Path, args: list[str]) -> dict[str, Any]:
    """Fit, test the best checkpoint (the last one when no validation ran) and write result.json."""
    start = time.perf_counter()
    fit = come_train(["fit", *args])
    callback = fit.trainer.checkpoint_callback
    checkpoint = callback.best_model_path or callback.last_model_path
    if not checkpoint:
        raise RuntimeError("fit wrote no checkpoint")
    fit_time = time.perf_counter() - start
    tested = come_train(["test", *args, "--ckpt_path", checkpoint, "--trainer.logger", "false"])
    metrics = {
        k.removeprefix("test/"): float(v) for k, v in tested.trainer.callback_metrics.items() if k.startswith("test/")
    }
    result = {
        "args": args,
        "fingerprint": os.environ.get(FINGERPRINT_ENV),
        "steps": fit.trainer.global_step,
        "best_checkpoint": checkpoint,
        "best_score": None if callback.best_model_score is None else float(callback.best_model_score),
        "metrics": metrics,
        "fit_time_s": fit_time,
        "wall_time_s": time.perf_counter() - start,
    }
    tmp = run_dir / (RESULT + ".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, run_dir / RESULT)
    return result


def main(argv: list[str] | None = None) -> int:
    """Entry point of the worker process."""
    run_dir, *args = sys.argv[1:] if argv is None else argv
    del sys.argv[1:]  # LightningCLI warns when it is given args while sys.argv has some
    train_and_test(Path(run_dir), args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
