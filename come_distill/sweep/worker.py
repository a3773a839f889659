"""One sweep run: `come-train fit`, then `come-train test` with its best checkpoint, then result.json.

Usage: ``python -m come_distill.sweep.worker RUN_DIR COME_TRAIN_ARGS...`` (the arguments without a subcommand).
result.json is written last, atomically: its presence marks the run finished; it records the identity of the
cache the checkpoint was trained on (from the checkpoint's record), which a re-run of the sweep compares.
The worker ends itself when the sweep that started it is gone.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from come_distill.common.files import write_atomic
from come_distill.common.paths import inside
from come_distill.common.processes import exit_with_parent
from come_distill.evaluation.metrics import current_names
from come_distill.predictor.io import load_predictor
from come_distill.training.fit import fit_then_test

__all__ = ["CACHE_KEY", "FINGERPRINT_ENV", "RESULT", "main", "read_result", "train_and_test"]

RESULT = "result.json"
FINGERPRINT_ENV = "COME_SWEEP_FINGERPRINT"
"""Where the runner passes the run's config fingerprint, which result.json records."""
CACHE_KEY = "training_cache"
"""result.json's key of the identity of the cache the run trained on (`predictor.record.cache_identity`)."""


def read_result(run_dir: Path, recorded: Path | None = None) -> dict[str, Any] | None:
    """A finished run's result.json, or None when the run has not finished; metrics named the old way (`iou@0.5`)
    in today's spelling (`iou_p50`), so a sweep finished before the rename aggregates with new runs.

    ``recorded``: the run's folder as sweep.json names it, for a sweep read from another working folder than the
    one it ran in (`come-sweep evaluate`): result.json's checkpoint path, written from there, is moved under
    ``run_dir``."""
    path = run_dir / RESULT
    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    if isinstance(result.get("metrics"), dict):
        result["metrics"] = current_names(result["metrics"])
    checkpoint = result.get("best_checkpoint")  # a path read from a file: a run's checkpoint lies in its folder
    if recorded is not None and isinstance(checkpoint, str):  # written from the folder the sweep ran in
        checkpoint = result["best_checkpoint"] = os.path.join(run_dir, os.path.relpath(checkpoint, recorded))
    inside(run_dir, os.path.relpath(checkpoint, run_dir) if isinstance(checkpoint, str) else checkpoint,
           "best_checkpoint", path, nested=True)
    return result


def train_and_test(run_dir: Path, args: list[str]) -> dict[str, Any]:
    """`fit_then_test(args)`, written to result.json with the args, the run's fingerprint and its cache identity."""
    fitted = fit_then_test(args)
    trained_on = load_predictor(fitted.best_checkpoint)[1].provenance.cache
    result = {"args": args, "fingerprint": os.environ.get(FINGERPRINT_ENV), CACHE_KEY: trained_on, **asdict(fitted)}
    write_atomic(run_dir / RESULT, json.dumps(result, indent=1), sync=True)  # its presence marks the run finished
    return result


def main(argv: list[str] | None = None) -> int:
    """Entry point of the worker process."""
    run_dir, *args = sys.argv[1:] if argv is None else argv
    del sys.argv[1:]  # LightningCLI warns when it is given args while sys.argv has some
    exit_with_parent()
    train_and_test(Path(run_dir), args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
